//! A finished run's matrix again, on the evaluated initial states that nothing before the
//! evaluation started from: neither GRPO (its groups start from the first
//! `stage.train_init_states`) nor the base's behaviour cloning (its scripted demonstrations
//! start from the first `demos_per_task` states of each task, as the base's sidecar
//! `.cache/base/*.pt.json` records). The run's own "unseen" split stops at the first;
//! forgetting measured here is forgetting of what neither kind of training showed.
//!
//! Recomputed from `eval/stage-{k}.json` (the result that counted per task and state), so
//! that runs made before this split existed answer it too.

use crate::metrics::{Metrics, Outcomes, Row, SuccessMatrix};
use anyhow::{Context, Result};
use proto::config::{Method, RunConfig};
use proto::msg::EvalResult;
use std::path::Path;

/// How many initial states of each task the base's demonstrations started from: its
/// sidecar's `args.demos_per_task`. None when the base was built from demonstration files
/// (`suite.demos`: their states are not the suite's numbered ones) or its sidecar is gone.
pub fn demo_states(cfg: &RunConfig) -> Option<u32> {
    if !cfg.suite.demos.is_empty() || cfg.policy.base.is_empty() {
        return None;
    }
    let text = std::fs::read_to_string(format!("{}.json", cfg.policy.base)).ok()?;
    let sidecar: serde_json::Value = serde_json::from_str(&text).ok()?;
    sidecar["args"]["demos_per_task"].as_u64().and_then(|n| u32::try_from(n).ok())
}

/// The metrics of run `dir` (matrix `m`, config `cfg`) on its training tasks' states from
/// `from` on, and how many such states each training task has; None when a task has none,
/// or none below `from` (then there is nothing to set apart).
pub fn metrics_from(dir: &Path, m: &SuccessMatrix, cfg: &RunConfig, from: u32) -> Result<Option<(Metrics, u32)>> {
    let mut rows = vec![];
    for stage in 0..=m.s.len() {
        let path = dir.join("eval").join(format!("stage-{stage}.json"));
        let results: Vec<EvalResult> = serde_json::from_str(
            &std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?,
        )
        .with_context(|| format!("{}: not a list of evaluation results", path.display()))?;
        let mut outcomes = Outcomes::new();
        for r in results {
            outcomes.entry(r.task).or_default().push((r.init_state, r.success));
        }
        rows.push(Row::new(&m.tasks, &m.held_out, &outcomes, &|_| from));
    }
    let mut rows = rows.into_iter();
    let Some(base) = rows.next() else { return Ok(None) };
    let mut part = SuccessMatrix::from_base(m.tasks.clone(), m.held_out.clone(), m.stage_labels.clone(), base);
    for row in rows {
        part.push(row);
    }
    part.update_metrics(cfg.run.method != Method::Multitask);
    Ok(part.states.map(|st| (st.unseen.metrics, st.unseen_states.into_iter().min().unwrap_or(0))))
}

/// The metrics of run `dir` on the states neither GRPO nor the base's demonstrations
/// started from ([`demo_states`] and on); None where that cannot be told.
pub fn metrics(dir: &Path, m: &SuccessMatrix, cfg: &RunConfig) -> Result<Option<(Metrics, u32)>> {
    // Every state a training state (train_init_states = 0): none is unseen, let alone never seen.
    let Some(demos) = demo_states(cfg).filter(|_| cfg.stage.train_init_states > 0) else { return Ok(None) };
    metrics_from(dir, m, cfg, demos.max(cfg.stage.train_init_states))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A run directory with `eval/stage-{k}.json` for a base and two stages of tasks a, b
    /// (held out: h) on 8 states: `ok(stage, task, state)` says which succeed.
    fn run(ok: impl Fn(u32, &str, u32) -> bool) -> (std::path::PathBuf, SuccessMatrix) {
        let dir = std::env::temp_dir().join(format!(
            "crl-never-seen-{}-{:?}",
            std::process::id(),
            std::thread::current().id()
        ));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(dir.join("eval")).unwrap();
        let (train, held) = (vec!["a".to_string(), "b".to_string()], vec!["h".to_string()]);
        let mut m = SuccessMatrix { tasks: train.clone(), held_out: held.clone(), ..Default::default() };
        for stage in 0..3u32 {
            let results: Vec<EvalResult> = ["a", "b", "h"]
                .iter()
                .flat_map(|t| (0..8).map(move |st| (*t, st)))
                .enumerate()
                .map(|(i, (t, st))| EvalResult {
                    episode_id: i as u64,
                    epoch: 1,
                    work_id: 0,
                    stage,
                    task: t.into(),
                    init_state: st,
                    policy_version: 0,
                    actor: "x".into(),
                    success: ok(stage, t, st),
                    steps: 1,
                    error: None,
                })
                .collect();
            std::fs::write(dir.join(format!("eval/stage-{stage}.json")), serde_json::to_vec(&results).unwrap())
                .unwrap();
            if stage > 0 {
                m.s.push(vec![0.0, 0.0]);
                m.h.push(vec![0.0]);
            }
        }
        (dir, m)
    }

    #[test]
    fn forgetting_on_states_from_the_bound_on_is_counted_there_only() {
        // Task a is learnt in stage 1 on every state, then forgotten in stage 2 on states 6
        // and 7 only; b is learnt in stage 2.
        let (dir, m) = run(|stage, t, st| match t {
            "a" => stage == 1 || (stage == 2 && st < 6),
            "b" => stage == 2,
            _ => false,
        });
        let cfg = RunConfig::default();
        let (beyond, n) = metrics_from(&dir, &m, &cfg, 6).unwrap().unwrap();
        assert_eq!(n, 2);
        // NBT = S_{1,a} − S_{2,a} on states 6, 7: 1 − 0, over T − 1 = 1 task.
        assert_eq!(beyond.nbt, Some(1.0));
        assert_eq!(beyond.avg, Some(0.5));
        let (below, _) = metrics_from(&dir, &m, &cfg, 4).unwrap().unwrap();
        assert_eq!(below.nbt, Some(0.5), "states 4–7: two of four forgotten");
        assert!(metrics_from(&dir, &m, &cfg, 8).unwrap().is_none(), "no state from 8 on: nothing to tell");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_base_without_its_sidecar_or_from_demonstration_files_tells_no_bound() {
        let mut cfg = RunConfig::default();
        cfg.policy.base = "/nonexistent/base.pt".into();
        assert_eq!(demo_states(&cfg), None);
        let dir = std::env::temp_dir().join(format!("crl-never-seen-sidecar-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let base = dir.join("b.pt");
        std::fs::write(dir.join("b.pt.json"), r#"{"args": {"demos_per_task": 40}}"#).unwrap();
        cfg.policy.base = base.to_string_lossy().into();
        assert_eq!(demo_states(&cfg), Some(40));
        cfg.suite.demos = "/data/libero".into();
        assert_eq!(demo_states(&cfg), None, "demonstration files do not start from numbered states");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
