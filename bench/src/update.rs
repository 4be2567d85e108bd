//! `crl-bench update`: GRPO update throughput of the learner's path (Rust batch
//! assembly from trajectories + the embedded trainer) against a plain PyTorch loop over the
//! same model and batch, in one process, interleaved.

use anyhow::Result;
use learner::groups::Groups;
use learner::trainer::{self, batch_dict, Batch, Trainer};
use proto::config::RunConfig;
use proto::msg::{DType, Tensor, Trajectory};
use pyo3::prelude::*;
use runtime::python::{json_loads, py_err};

/// Synthetic trajectories shaped like the suite's (random frames, tokens, rewards 0/1 so that
/// every group has signal), grouped as the learner groups them.
pub fn synthetic_groups(cfg: &RunConfig, proprio: usize, groups: u32, steps: u32) -> Vec<learner::groups::Group> {
    let g = cfg.grpo.group_size;
    let s = cfg.suite.image_size;
    let mut x: u64 = 0x2545F4914F6CDD1D;
    let mut next = move || {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        x
    };
    let mut pool = Groups::default();
    for w in 0..groups as u64 {
        for e in 0..g as u64 {
            let t = steps as usize;
            let rgb: Vec<u8> = (0..t * (s * s * 3) as usize).map(|_| next() as u8).collect();
            let proprio_v: Vec<f32> = (0..t * proprio).map(|_| (next() % 1000) as f32 / 1000.0).collect();
            let tokens: Vec<u8> = (0..t * 7).flat_map(|_| ((next() % 256) as i64).to_le_bytes()).collect();
            let mut rewards = vec![0.0f32; t];
            rewards[t - 1] = (e % 2) as f32;
            pool.offer(
                Trajectory {
                    episode_id: w * g as u64 + e,
                    epoch: 0,
                    work_id: w,
                    group_size: g,
                    stage: 1,
                    task: "bench".into(),
                    instruction: "pick up the red cube and place it in the bowl".into(),
                    init_state: 0,
                    seed: e,
                    policy_version: 0,
                    trains_version: 1,
                    actor: "bench".into(),
                    obs: vec![
                        ("proprio".into(), Tensor::from_f32(vec![steps, proprio as u32], &proprio_v)),
                        ("rgb".into(), Tensor { dtype: DType::U8, shape: vec![steps, s, s, 3], data: rgb }),
                    ],
                    tokens: Tensor { dtype: DType::I64, shape: vec![steps, 7], data: tokens },
                    logp: Tensor::from_f32(vec![steps, 7], &vec![-(256f32.ln()); t * 7]),
                    decision_steps: vec![1; t],
                    rewards: Tensor::from_f32(vec![steps], &rewards),
                    success: e % 2 == 1,
                    error: None,
                    lease_tag: vec![],
                },
                0,
                0,
            );
        }
    }
    pool.take(groups as usize, 0).unwrap_or_default()
}

/// `crl.bench.plain_grpo_update`: the plain PyTorch loop over the same batch (samples/s).
pub fn plain_update_rate(config_json: &str, b: &Batch, repeats: u32) -> Result<f64> {
    Python::attach(|py| -> Result<f64> {
        let cfg = json_loads(py, config_json)?;
        let d = batch_dict(py, b)?;
        py.import("crl.bench")
            .and_then(|m| m.getattr("plain_grpo_update")?.call1((cfg, d, repeats))?.extract())
            .map_err(py_err)
    })
}

/// The suite's proprioception size, from one real reset.
pub fn proprio_dim(config_json: &str) -> Result<usize> {
    Python::attach(|py| {
        let cfg = json_loads(py, config_json)?;
        py.import("crl.bench").and_then(|m| m.getattr("proprio_dim")?.call1((cfg,))?.extract()).map_err(py_err)
    })
}

/// Runs the comparison and prints one line per repeat and a JSON summary.
pub fn run(cfg: &RunConfig, run_dir: &str, groups: u32, steps: u32, repeats: u32) -> Result<()> {
    let json = cfg.to_json();
    trainer::pretrain(&json)?;
    let proprio = proprio_dim(&json)?;
    let gs = synthetic_groups(cfg, proprio, groups, steps);
    let t = Trainer::new(&json, run_dir)?;
    let mut ours = vec![];
    let mut plain = vec![];
    for r in 0..repeats {
        let start = std::time::Instant::now();
        let batch = Batch::from_groups(&gs);
        t.update(&batch)?;
        let rate = batch.len() as f64 / start.elapsed().as_secs_f64();
        let base = plain_update_rate(&json, &batch, 1)?;
        println!(
            "repeat {}: learner {rate:8.1} samples/s   plain torch loop {base:8.1} samples/s   ratio {:.3}",
            r + 1,
            rate / base
        );
        ours.push(rate);
        plain.push(base);
    }
    let med = |v: &mut Vec<f64>| {
        v.sort_by(|a, b| a.partial_cmp(b).unwrap());
        v[v.len() / 2]
    };
    let (o, p) = (med(&mut ours), med(&mut plain));
    println!(
        "{}",
        serde_json::json!({"bench": "learner_update", "groups": groups, "steps_per_episode": steps,
        "batch_steps": groups * cfg.grpo.group_size * steps, "learner_samples_per_s": o, "plain_samples_per_s": p, "ratio": o / p})
    );
    Ok(())
}
