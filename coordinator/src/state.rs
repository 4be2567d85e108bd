//! The run directory as the coordinator writes it: `config.toml`, `state.json` (what
//! `--resume` needs), `success_matrix.json`, and `metrics.jsonl` (one JSON object per event,
//! written whole, in order, by one writer).

use crate::metrics::SuccessMatrix;
use anyhow::{Context, Result};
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
    /// The run is complete.
    pub finished: bool,
}

impl RunState {
    /// The state recorded in run directory `dir`.
    pub fn load(dir: &Path) -> Result<RunState> {
        let path = dir.join("state.json");
        let text = std::fs::read_to_string(&path).with_context(|| format!("{}: nothing to resume", path.display()))?;
        serde_json::from_str(&text).with_context(|| format!("{} is not a crl run state", path.display()))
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
            std::fs::create_dir_all(path.join(sub)).with_context(|| format!("creating {}", path.join(sub).display()))?;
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

    /// Opens `metrics.jsonl` for appending.
    pub fn metrics_log(&self) -> Result<MetricsLog> {
        let path = self.path.join("metrics.jsonl");
        let f = std::fs::OpenOptions::new().create(true).append(true).open(&path).with_context(|| format!("opening {}", path.display()))?;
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
