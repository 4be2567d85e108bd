//! `actor rollout` and `actor suites`: try a suite's task locally, no network.

use crate::engine::Engine;
use crate::episodes::{self, RunOptions};
use crate::record::{RecordedEpisode, Recorder};
use anyhow::{bail, Result};
use proto::config::RunConfig;
use proto::msg::EpisodeSpec;
use std::path::PathBuf;
use std::time::Instant;

/// What to roll out.
#[derive(Debug, Clone)]
pub struct RolloutOptions {
    /// Suite name.
    pub suite: String,
    /// Task name.
    pub task: String,
    /// expert, random or model.
    pub policy: String,
    /// Episodes (initial states 0, 1, … in turn).
    pub episodes: u32,
    /// Simulator slots.
    pub envs: u32,
    /// Image side.
    pub image_size: u32,
    /// Optional run config (for `--policy model`: the policy section).
    pub config: Option<PathBuf>,
    /// MCAP file to keep the episodes in.
    pub record: Option<PathBuf>,
    /// Sample instead of greedy (model policy).
    pub sample: bool,
    /// Seed.
    pub seed: u64,
    /// Venv to embed (a suite's own, e.g. `.venv-robosuite`); None = the config's.
    pub python: Option<String>,
}

/// The result line of a rollout.
#[derive(Debug, Clone, serde::Serialize)]
pub struct RolloutReport {
    /// Suite.
    pub suite: String,
    /// Task.
    pub task: String,
    /// Policy kind.
    pub policy: String,
    /// Episodes run.
    pub episodes: u32,
    /// Fraction that succeeded.
    pub success_rate: f64,
    /// Environment steps taken.
    pub steps: u64,
    /// Environment steps per second, policy included.
    pub steps_per_s: f64,
    /// Episodes that ended in a simulator error.
    pub errors: u32,
    /// The share of slot-decisions with a live episode (1: the policy's batch was always full;
    /// below 1 at the run's tail, when slots empty and no episode is pending).
    pub slot_occupancy: f64,
    /// CPU milliseconds per env step while stepping, all threads of the process together
    /// (policy and simulators included): beside `steps_per_s`, whether a slow rollout worked
    /// or waited.
    pub cpu_ms_per_step: f64,
    /// Seconds from the command's start (Python, simulators and policy built) to the first
    /// env step.
    pub first_step_s: f64,
}

/// Runs the episodes and reports.
pub fn rollout(o: &RolloutOptions) -> Result<RolloutReport> {
    let began = Instant::now();
    if !matches!(o.policy.as_str(), "expert" | "random" | "model") {
        bail!("--policy {:?}: use expert, random or model", o.policy);
    }
    let mut cfg = match &o.config {
        Some(p) => RunConfig::load(p, &[])?,
        None => RunConfig::default(),
    };
    cfg.suite.name = o.suite.clone();
    cfg.suite.image_size = o.image_size;
    cfg.run.seed = o.seed;
    if let Some(p) = &o.python {
        cfg.actors.python = p.clone();
    }
    runtime::python::init(&runtime::venv::resolve(Some(cfg.actors.python.as_str())))?;
    let engine = Engine::new(&cfg.to_json(), &o.policy)?;
    let instruction = engine.instruction(&o.task)?;
    let n_init = engine.n_init_states(&o.task)?.max(1);
    let specs: Vec<EpisodeSpec> = (0..o.episodes)
        .map(|i| EpisodeSpec { episode_id: i as u64, init_state: i % n_init, seed: o.seed.wrapping_add(i as u64) })
        .collect();
    let mut recorder = o.record.as_ref().map(|p| Recorder::create(p)).transpose()?;
    let (mut successes, mut steps, mut errors) = (0u32, 0u64, 0u32);
    let opts = RunOptions { greedy: !o.sample, keep_obs: recorder.is_some(), slots: o.envs as usize };
    // Build the simulators before the clock starts: steps per second measures stepping.
    for slot in 0..(o.envs.min(o.episodes.max(1))) as usize {
        engine.reset(slot, &o.task, o.seed, 0)?;
    }
    let start = Instant::now();
    let cpu_start = runtime::cores::process_cpu_s();
    let first_step_s = start.duration_since(began).as_secs_f64();
    tracing::info!(
        slots = opts.slots,
        episodes = o.episodes,
        ready_s = format!("{first_step_s:.2}"),
        "simulators built; stepping"
    );
    let mut publish = |ep: episodes::Episode| {
        successes += ep.success as u32;
        steps += ep.steps as u64;
        errors += ep.error.is_some() as u32;
        if let Some(r) = recorder.as_mut() {
            r.episode(&RecordedEpisode::of(&ep, &o.task, &instruction, 0, 0, "rollout"))?;
        }
        Ok(())
    };
    let stats =
        episodes::run(&engine, &o.task, &specs, opts, &|| false, &mut publish, &mut || Ok(vec![]))?.unwrap_or_default();
    let secs = start.elapsed().as_secs_f64();
    let cpu_s = runtime::cores::process_cpu_s() - cpu_start;
    engine.close();
    if let Some(r) = recorder {
        r.finish()?;
    }
    Ok(RolloutReport {
        suite: o.suite.clone(),
        task: o.task.clone(),
        policy: o.policy.clone(),
        episodes: o.episodes,
        success_rate: successes as f64 / o.episodes.max(1) as f64,
        steps,
        steps_per_s: steps as f64 / secs.max(1e-9),
        errors,
        slot_occupancy: stats.occupancy(),
        cpu_ms_per_step: 1e3 * cpu_s / (steps as f64).max(1.0),
        first_step_s,
    })
}
