//! A finished run's evidence, small enough for git: `config.toml`, `state.json`,
//! `success_matrix.json`, `analysis.json` and `eval/stage-{k}.json` (compact JSON), without
//! the adapters, checkpoints and recordings. A study run with `--record DIR` saves each run's
//! record into `DIR/{study}/{run}/` as the run finishes, and restores a run from it instead of
//! running it again; `coordinator report` and `coordinator claims` read a record as they read
//! the run. So a study split over machines or sessions that do not share `runs/` resumes from
//! what was committed, and `docs/claims.md` regenerates from a fresh clone.

use crate::state::RunState;
use anyhow::{Context, Result};
use std::path::{Path, PathBuf};

/// The files of a run directory that its metrics, report, claims and analysis table read.
const FILES: &[&str] = &["config.toml", "state.json", "success_matrix.json", "analysis.json"];

/// The per-stage evaluation results' directory (every (task, state) outcome: what the
/// unseen and never-seen splits are computed from).
const EVAL: &str = "eval";

/// Copies the evidence of finished run `run` into `into` (replacing what is there, the
/// directory swapped in whole so that a record is never half written); false, and nothing
/// written, when `run` is not finished.
pub fn save(run: &Path, into: &Path) -> Result<bool> {
    if !RunState::is_finished(run) {
        return Ok(false);
    }
    let parent = into.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    std::fs::create_dir_all(parent).with_context(|| format!("creating {}", parent.display()))?;
    let name = into.file_name().with_context(|| format!("{}: a record needs a directory name", into.display()))?;
    let tmp = parent.join(format!(".{}.tmp{}", name.to_string_lossy(), std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    copy(run, &tmp, true)?;
    let old = parent.join(format!(".{}.old{}", name.to_string_lossy(), std::process::id()));
    if into.exists() {
        std::fs::rename(into, &old).with_context(|| format!("moving {} aside", into.display()))?;
    }
    std::fs::rename(&tmp, into).with_context(|| format!("renaming {} to {}", tmp.display(), into.display()))?;
    let _ = std::fs::remove_dir_all(&old);
    Ok(true)
}

/// Makes run directory `run` from the finished record `record` when `run` holds no run yet;
/// true when it did. A run already begun in `run` is left to resume: it is never overwritten.
pub fn restore(record: &Path, run: &Path) -> Result<bool> {
    if !RunState::is_finished(record) || run.join("state.json").exists() {
        return Ok(false);
    }
    copy(record, run, false)?;
    Ok(true)
}

/// The evidence files of `from` into directory `to` (made); `compact` rewrites the evaluation
/// results without indentation (a third of the bytes, the same JSON).
fn copy(from: &Path, to: &Path, compact: bool) -> Result<()> {
    std::fs::create_dir_all(to.join(EVAL)).with_context(|| format!("creating {}", to.join(EVAL).display()))?;
    for f in FILES {
        let src = from.join(f);
        if src.exists() {
            std::fs::copy(&src, to.join(f)).with_context(|| format!("copying {}", src.display()))?;
        }
    }
    let evals = from.join(EVAL);
    let mut stages: Vec<PathBuf> = std::fs::read_dir(&evals)
        .with_context(|| format!("{}: a finished run has its evaluations", evals.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "json"))
        .collect();
    stages.sort();
    for src in stages {
        let dst = to.join(EVAL).join(src.file_name().unwrap());
        let bytes = std::fs::read(&src).with_context(|| format!("reading {}", src.display()))?;
        let bytes = if compact {
            let v: serde_json::Value =
                serde_json::from_slice(&bytes).with_context(|| format!("{}: not JSON", src.display()))?;
            serde_json::to_vec(&v)?
        } else {
            bytes
        };
        std::fs::write(&dst, bytes).with_context(|| format!("writing {}", dst.display()))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A scratch directory of this test.
    fn scratch(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("crl-record-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    /// A run directory with a state (`finished` or not), a matrix, one stage's evaluation and
    /// the big files a record leaves out.
    fn run(dir: &Path, finished: bool) {
        std::fs::create_dir_all(dir.join("eval")).unwrap();
        std::fs::create_dir_all(dir.join("adapters/stage-1")).unwrap();
        let state = RunState { finished, stages_done: 1, base_done: true, wall_s: 60.0, ..Default::default() };
        std::fs::write(dir.join("state.json"), serde_json::to_vec_pretty(&state).unwrap()).unwrap();
        std::fs::write(dir.join("config.toml"), "[run]\nseed = 1\n").unwrap();
        std::fs::write(dir.join("success_matrix.json"), "{}").unwrap();
        std::fs::write(dir.join("eval/stage-0.json"), "[\n  {\n    \"success\": true\n  }\n]").unwrap();
        std::fs::write(dir.join("adapters/stage-1/adapter_model.safetensors"), [0u8; 64]).unwrap();
        std::fs::write(dir.join("metrics.jsonl"), "{}\n").unwrap();
    }

    #[test]
    fn a_finished_run_is_recorded_without_its_weights_and_an_unfinished_one_not_at_all() {
        let d = scratch("save");
        run(&d.join("run"), true);
        assert!(save(&d.join("run"), &d.join("rec/study/run")).unwrap());
        let rec = d.join("rec/study/run");
        for f in ["config.toml", "state.json", "success_matrix.json"] {
            assert_eq!(std::fs::read(rec.join(f)).unwrap(), std::fs::read(d.join("run").join(f)).unwrap(), "{f}");
        }
        assert_eq!(std::fs::read_to_string(rec.join("eval/stage-0.json")).unwrap(), r#"[{"success":true}]"#);
        assert!(!rec.join("adapters").exists() && !rec.join("metrics.jsonl").exists());
        assert!(RunState::is_finished(&rec));

        run(&d.join("partial"), false);
        assert!(!save(&d.join("partial"), &d.join("rec/study/partial")).unwrap());
        assert!(!d.join("rec/study/partial").exists());
        // Saving again replaces the record whole, with no scratch directory left beside it.
        std::fs::write(d.join("run/analysis.json"), "{}").unwrap();
        assert!(save(&d.join("run"), &rec).unwrap());
        assert!(rec.join("analysis.json").exists());
        let names: Vec<String> = std::fs::read_dir(d.join("rec/study"))
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into())
            .collect();
        assert_eq!(names, vec!["run".to_string()]);
    }

    #[test]
    fn a_record_restores_a_run_not_begun_and_never_overwrites_one_that_was() {
        let d = scratch("restore");
        run(&d.join("run"), true);
        save(&d.join("run"), &d.join("rec")).unwrap();
        assert!(restore(&d.join("rec"), &d.join("fresh")).unwrap());
        assert!(RunState::is_finished(&d.join("fresh")));
        assert!(d.join("fresh/eval/stage-0.json").exists());

        run(&d.join("begun"), false);
        assert!(!restore(&d.join("rec"), &d.join("begun")).unwrap());
        assert!(!RunState::is_finished(&d.join("begun")), "a begun run resumes itself");
        assert!(!restore(&d.join("nothing"), &d.join("other")).unwrap());
        assert!(!d.join("other").exists());
    }
}
