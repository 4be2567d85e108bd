//! `coordinator start`'s flags and what they resolve to: the run config (from a file, or
//! the run directory's own with `--resume`), the run directory, and the state to continue.

use crate::state::RunState;
use anyhow::{anyhow, bail, Result};
use proto::config::RunConfig;
use std::path::PathBuf;

/// `coordinator start` flags.
#[derive(Debug, Clone, Default)]
pub struct StartOptions {
    /// Run config.
    pub config: Option<PathBuf>,
    /// `--set` overrides.
    pub overrides: Vec<String>,
    /// Local actors (None: the config's, else one per core).
    pub actors: Option<u32>,
    /// Simulators per actor.
    pub envs_per_actor: Option<u32>,
    /// Router endpoint.
    pub listen: Option<String>,
    /// Run directory (default `runs/{run}`).
    pub run_dir: Option<PathBuf>,
    /// Seed.
    pub seed: Option<u64>,
    /// Continue the run in this directory.
    pub resume: Option<PathBuf>,
}

/// A run ready to start: its config, directory and the state it continues from.
pub struct Resolved {
    /// The resolved config, flags applied.
    pub cfg: RunConfig,
    /// The run directory.
    pub dir: PathBuf,
    /// Empty for a fresh run; what `state.json` held for `--resume`.
    pub state: RunState,
}

impl StartOptions {
    /// Loads the config and state. A fresh start in a directory that holds another run moves
    /// that run aside (`DIR.old-{ms}`) rather than mixing the two.
    pub fn resolve(&self) -> Result<Resolved> {
        let (mut cfg, dir, state) = match &self.resume {
            Some(dir) => {
                let cfg = RunConfig::load(&dir.join("config.toml"), &self.overrides)?;
                let state = RunState::load(dir)?;
                if state.finished {
                    bail!("run {} is already complete", dir.display());
                }
                tracing::info!(stages_done = state.stages_done, dir = %dir.display(), "resuming");
                (cfg, dir.clone(), state)
            }
            None => {
                let path = self.config.as_ref().ok_or_else(|| anyhow!("coordinator start CONFIG"))?;
                let mut cfg = RunConfig::load(path, &self.overrides)?;
                if let Some(s) = self.seed {
                    cfg.run.seed = s;
                }
                if let Some(k) = self.envs_per_actor {
                    cfg.actors.envs_per_actor = k;
                }
                let dir = self.run_dir.clone().unwrap_or_else(|| PathBuf::from("runs").join(&cfg.run.name));
                if dir.join("state.json").exists() {
                    let aside = PathBuf::from(format!("{}.old-{}", dir.display(), runtime::now_ms()));
                    std::fs::rename(&dir, &aside)?;
                    tracing::warn!(old = %aside.display(), "the run directory held another run; moved it aside (use --resume to continue it)");
                }
                (cfg, dir, RunState::default())
            }
        };
        if let Some(n) = self.actors {
            cfg.actors.count = Some(n);
        }
        if let Some(l) = &self.listen {
            cfg.zenoh.listen = vec![l.clone()];
        }
        Ok(Resolved { cfg, dir, state })
    }
}
