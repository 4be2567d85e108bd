//! The run directory as the coordinator writes it: `config.toml`, `state.json` (what
//! `--resume` needs), `success_matrix.json`, and `metrics.jsonl` (one JSON object per event,
//! written whole, in order, by one writer).

use crate::metrics::SuccessMatrix;
use anyhow::{Context, Result};
use proto::msg::EvalResult;
use serde::{Deserialize, Serialize};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

/// What `--resume` needs: written after the base evaluation and after every stage.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct RunState {
    /// Stages whose row is recorded (0: only the base evaluation).
    pub stages_done: u32,
    /// Whether the base evaluation is recorded.
    pub base_done: bool,
    /// The matrix so far.
    pub matrix: SuccessMatrix,
    /// Next episode id.
    pub next_episode: u64,
    /// Next work id.
    pub next_work: u64,
    /// Episode ids below this may have been handed out (see [`ID_BLOCK`]).
    #[serde(default)]
    pub episodes_reserved: u64,
    /// Work ids below this may have been handed out.
    #[serde(default)]
    pub work_reserved: u64,
    /// The run's incarnation ([`proto::msg::Epoch`]): raised at every start, resume and
    /// learner restart.
    #[serde(default)]
    pub epoch: u64,
    /// The run is complete.
    pub finished: bool,
    /// Seconds the coordinators of this run have spent on it so far, every resume added up
    /// to its last recorded row (what a study reports as a run's wall time).
    #[serde(default)]
    pub wall_s: f64,
}

/// Ids are handed out from blocks reserved in `state.json` before use: a coordinator killed
/// between two saves resumes after the whole block, so no episode or work id is ever used
/// twice (recordings and the learner's accepted set name episodes by id).
pub const ID_BLOCK: u64 = 1 << 16;

impl RunState {
    /// The state recorded in run directory `dir`.
    pub fn load(dir: &Path) -> Result<RunState> {
        let path = dir.join("state.json");
        let text = std::fs::read_to_string(&path).with_context(|| format!("{}: nothing to resume", path.display()))?;
        serde_json::from_str(&text).with_context(|| format!("{} is not a crl run state", path.display()))
    }

    /// A new incarnation: the epoch goes up and ids continue after everything reserved
    /// before. Save the state before handing anything out.
    pub fn new_epoch(&mut self) -> u64 {
        self.epoch += 1;
        self.next_episode = self.next_episode.max(self.episodes_reserved).max(1);
        self.next_work = self.next_work.max(self.work_reserved);
        self.epoch
    }

    /// The next work id and `n` episode ids; true when a new block was reserved, so the state
    /// must be saved before the ids are used.
    pub fn take_ids(&mut self, n: u64) -> (u64, Vec<u64>, bool) {
        let work = self.next_work;
        self.next_work += 1;
        let ids = (self.next_episode..self.next_episode + n).collect();
        self.next_episode += n;
        let mut reserved = false;
        if self.next_episode > self.episodes_reserved {
            self.episodes_reserved = self.next_episode + ID_BLOCK;
            reserved = true;
        }
        if self.next_work > self.work_reserved {
            self.work_reserved = self.next_work + ID_BLOCK;
            reserved = true;
        }
        (work, ids, reserved)
    }

    /// Whether run directory `dir` holds a complete run.
    pub fn is_finished(dir: &Path) -> bool {
        RunState::load(dir).is_ok_and(|s| s.finished)
    }
}

/// A run directory's files.
#[derive(Debug, Clone)]
pub struct RunDir {
    /// `runs/{run}` or `--run-dir`.
    pub path: PathBuf,
}

impl RunDir {
    /// Creates the directory and its `plots/`, `adapters/` and `recordings/`.
    pub fn create(path: &Path) -> Result<RunDir> {
        for sub in ["plots", "adapters", "recordings"] {
            std::fs::create_dir_all(path.join(sub))
                .with_context(|| format!("creating {}", path.join(sub).display()))?;
        }
        Ok(RunDir { path: path.to_path_buf() })
    }

    /// `config.toml`: the resolved config, as the learner and local actors read it.
    pub fn config_path(&self) -> PathBuf {
        self.path.join("config.toml")
    }

    /// Writes the resolved config.
    pub fn write_config(&self, toml: &str) -> Result<()> {
        runtime::files::write_atomic(&self.config_path(), toml.as_bytes())
    }

    /// Writes `state.json`.
    pub fn save_state(&self, state: &RunState) -> Result<()> {
        runtime::files::write_atomic(&self.path.join("state.json"), &serde_json::to_vec_pretty(state)?)
    }

    /// Writes `success_matrix.json`.
    pub fn save_matrix(&self, m: &SuccessMatrix) -> Result<()> {
        runtime::files::write_atomic(&self.path.join("success_matrix.json"), &serde_json::to_vec_pretty(m)?)
    }

    /// Writes `eval/stage-{stage}.json`: the result that counted for each (task, initial
    /// state) of the stage's evaluation, so that a row of the matrix can be traced to its
    /// episodes (and a user sees which initial states fail).
    pub fn save_evaluation(&self, stage: u32, results: &[&EvalResult]) -> Result<()> {
        let dir = self.path.join("eval");
        std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
        runtime::files::write_atomic(&dir.join(format!("stage-{stage}.json")), &serde_json::to_vec_pretty(results)?)
    }

    /// Opens `metrics.jsonl` for appending.
    pub fn metrics_log(&self) -> Result<MetricsLog> {
        let path = self.path.join("metrics.jsonl");
        let f = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)
            .with_context(|| format!("opening {}", path.display()))?;
        Ok(MetricsLog(Arc::new(Mutex::new(f))))
    }
}

/// `metrics.jsonl`: every clone appends through the same file, one whole line per event.
#[derive(Clone)]
pub struct MetricsLog(Arc<Mutex<std::fs::File>>);

impl MetricsLog {
    /// Appends `event` as one line; a failed write is logged, never fatal to the run.
    pub fn append(&self, event: &serde_json::Value) {
        let line = format!("{event}\n");
        if let Err(e) = self.0.lock().unwrap().write_all(line.as_bytes()) {
            tracing::warn!(error = %e, "writing metrics.jsonl");
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_new_epoch_never_reuses_an_id_handed_out_before_the_last_save() {
        let mut s = RunState::default();
        assert_eq!(s.new_epoch(), 1);
        let (w0, ids0, reserved) = s.take_ids(4);
        assert!(reserved, "the first ids reserve a block");
        let saved = s.clone(); // state.json as written then
        let (_, ids1, reserved) = s.take_ids(4);
        assert!(!reserved, "ids inside the block need no save");
        // Killed here: the resumed coordinator starts from `saved`.
        let mut resumed = saved;
        assert_eq!(resumed.new_epoch(), 2);
        let (w2, ids2, _) = resumed.take_ids(4);
        assert!(w2 > w0);
        assert!(ids2.iter().all(|id| !ids0.contains(id) && !ids1.contains(id)), "{ids2:?} reuses {ids0:?} or {ids1:?}");
        assert!(ids0[0] >= 1);
    }

    #[test]
    fn state_round_trips_and_a_missing_one_says_nothing_to_resume() {
        let dir = std::env::temp_dir().join(format!("crl-state-{}", std::process::id()));
        let rd = RunDir::create(&dir).unwrap();
        let e = RunState::load(&dir).unwrap_err().to_string();
        assert!(e.contains("nothing to resume"), "{e}");
        let s = RunState { stages_done: 2, base_done: true, next_episode: 77, finished: true, ..Default::default() };
        rd.save_state(&s).unwrap();
        let back = RunState::load(&dir).unwrap();
        assert_eq!((back.stages_done, back.next_episode, back.finished), (2, 77, true));
        assert!(RunState::is_finished(&dir));
        let log = rd.metrics_log().unwrap();
        log.append(&serde_json::json!({"event": "a"}));
        log.clone().append(&serde_json::json!({"event": "b"}));
        let text = std::fs::read_to_string(dir.join("metrics.jsonl")).unwrap();
        assert_eq!(text, "{\"event\":\"a\"}\n{\"event\":\"b\"}\n");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
