//! `coordinator start`'s flags and what they resolve to: the run config (from a file, or
//! the run directory's own with `--resume`), the run directory, and the state to continue.

use crate::state::RunState;
use anyhow::{anyhow, bail, Result};
use proto::config::{RunConfig, Security};
use std::path::PathBuf;

/// `coordinator start`'s flags, parsed by clap in the binary and built by hand by a study.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct StartOptions {
    /// Run config (TOML). Not needed with --resume.
    pub config: Option<PathBuf>,
    /// Local actors to spawn (default: one per core; 0 = only remote actors).
    #[arg(long)]
    pub actors: Option<u32>,
    /// Simulator instances per local actor.
    #[arg(long)]
    pub envs_per_actor: Option<u32>,
    /// Router endpoint (tcp/0.0.0.0:7447 serves other machines).
    #[arg(long)]
    pub listen: Option<String>,
    /// Join a standalone router (zenohd, `coordinator router`) instead of running one
    /// (zenoh.connect).
    #[arg(long)]
    pub connect: Option<String>,
    /// Run directory (default runs/{run.name}).
    #[arg(long)]
    pub run_dir: Option<PathBuf>,
    /// Seed (run.seed).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Override a config key: --set section.key=value.
    #[arg(long = "set")]
    pub overrides: Vec<String>,
    /// Continue the run in this directory from its last completed stage.
    #[arg(long)]
    pub resume: Option<PathBuf>,
    /// Resume the run directory's run if it is unfinished, else start it (for a service
    /// manager that restarts the coordinator: systemd, Slurm requeues, Kubernetes).
    #[arg(long = "continue")]
    pub continue_run: bool,
    /// Serve other hosts over plain TCP (zenoh.insecure): anyone who reaches the port can
    /// read, forge and steer the run. Without it a plain run stays on loopback; `--listen
    /// tls/0.0.0.0:7447` serves other hosts securely.
    #[arg(long)]
    pub insecure: bool,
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
    /// With `continue_run`, the run directory (`--run-dir`, else the config's `runs/{name}`)
    /// when it holds a run that has not finished.
    fn unfinished_run(&self) -> Option<PathBuf> {
        if !self.continue_run {
            return None;
        }
        let dir = match (&self.run_dir, &self.config) {
            (Some(d), _) => d.clone(),
            (None, Some(c)) => PathBuf::from("runs").join(RunConfig::load(c, &self.overrides).ok()?.run.name),
            (None, None) => return None,
        };
        (dir.join("state.json").exists() && !RunState::is_finished(&dir)).then_some(dir)
    }

    /// Loads the config and state. A fresh start in a directory that holds another run moves
    /// that run aside (`DIR.old-{ms}`) rather than mixing the two.
    pub fn resolve(&self) -> Result<Resolved> {
        let resume = self.resume.clone().or_else(|| self.unfinished_run());
        let (mut cfg, dir, state) = match &resume {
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
            // A tls/ endpoint asks for a secured run: its certificates are made when missing.
            if l.starts_with("tls/") {
                cfg.zenoh.security = Security::Tls;
            }
        }
        if self.insecure {
            cfg.zenoh.insecure = true;
        }
        if let Some(c) = &self.connect {
            cfg.zenoh.connect = vec![c.clone()];
        }
        cfg.zenoh.check_security().map_err(anyhow::Error::msg)?;
        if cfg.zenoh.security == Security::Tls {
            // The resolved config names the directory wherever the run is resumed from.
            cfg.zenoh.certs = std::path::absolute(&cfg.zenoh.certs)?.to_string_lossy().to_string();
        }
        Ok(Resolved { cfg, dir, state })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::state::RunDir;

    #[test]
    fn continue_resumes_an_unfinished_run_and_starts_a_missing_one() {
        let dir = std::env::temp_dir().join(format!("crl-continue-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let o = StartOptions { run_dir: Some(dir.clone()), continue_run: true, ..Default::default() };
        assert_eq!(o.unfinished_run(), None, "nothing there: start it");
        let rd = RunDir::create(&dir).unwrap();
        rd.save_state(&RunState { stages_done: 1, base_done: true, ..Default::default() }).unwrap();
        assert_eq!(o.unfinished_run(), Some(dir.clone()));
        assert_eq!(StartOptions { continue_run: false, ..o.clone() }.unfinished_run(), None, "only with --continue");
        rd.save_state(&RunState { finished: true, ..Default::default() }).unwrap();
        assert_eq!(o.unfinished_run(), None, "a finished run is not resumed");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
