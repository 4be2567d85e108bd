//! Child processes: the base policy's pretraining, the learner and the local actors, started
//! from the binaries beside this one, with their output in `runs/{run}/logs/`, and told to
//! stop if the coordinator dies.

use anyhow::{bail, Context, Result};
use proto::config::{ActorsSection, LearnerSection};
use proto::msg::LeaseKey;
use runtime::cores::{self, Share};
use runtime::shutdown::Shutdown;
use std::path::{Path, PathBuf};

/// The directory of crl's binaries: `$CRL_BIN_DIR`, else the one holding this executable.
pub fn bin_dir() -> PathBuf {
    std::env::var_os("CRL_BIN_DIR").map(PathBuf::from).unwrap_or_else(|| {
        std::env::current_exe()
            .ok()
            .and_then(|p| p.parent().map(Path::to_path_buf))
            .unwrap_or_else(|| PathBuf::from("."))
    })
}

/// A started child.
pub struct Child {
    /// Name (learner, actor-0 …).
    pub name: String,
    /// The process.
    pub proc: tokio::process::Child,
    /// Its log file.
    pub log: PathBuf,
    /// How it was started (to start it again).
    bin: String,
    args: Vec<String>,
    /// The CPUs it is pinned to (None: any), again at a restart.
    pin: Option<Vec<usize>>,
    /// Times it was started again after it exited.
    restarts: u32,
    /// When it is due to start again, once it has exited.
    restart_at: Option<std::time::Instant>,
}

pub use runtime::procs::backoff;

/// Starts `bin` with `args`, output appended to `logs/{name}.log`, pinned to the CPUs `pin`
/// when given.
fn start(bin: &str, name: &str, args: &[String], pin: Option<&[usize]>, log_dir: &Path) -> Result<Child> {
    start_with(bin, name, args, &[], pin, log_dir)
}

/// [`start`] with environment variables `env` (secrets, which a command line would show).
fn start_with(
    bin: &str,
    name: &str,
    args: &[String],
    env: &[(&str, String)],
    pin: Option<&[usize]>,
    log_dir: &Path,
) -> Result<Child> {
    let path = bin_dir().join(bin);
    let mut cmd = std::process::Command::new(&path);
    cmd.args(args);
    cmd.envs(env.iter().map(|(k, v)| (k, v)));
    let mut child = spawn(cmd, name, pin, log_dir).with_context(|| match pin {
        Some(c) => format!("starting {} pinned to CPUs {} (build it with `make build`; check actors.cpus / learner.cpus against `nproc`)", path.display(), cores::format_cpus(c)),
        None => format!("starting {} (build it with `make build`)", path.display()),
    })?;
    child.bin = bin.to_string();
    child.args = args.to_vec();
    Ok(child)
}

/// Spawns `cmd` as the child `name`: output appended to `logs/{name}.log`, pinned to `pin`
/// when given, and told to stop when the coordinator dies.
fn spawn(cmd: std::process::Command, name: &str, pin: Option<&[usize]>, log_dir: &Path) -> Result<Child> {
    std::fs::create_dir_all(log_dir)?;
    let log = log_dir.join(format!("{name}.log"));
    let cpus = pin.map(<[usize]>::to_vec);
    let proc = runtime::procs::spawn_pinned(cmd, pin, Some(&log))?;
    let on = cpus.as_deref().map(cores::format_cpus).unwrap_or_else(|| "any".into());
    tracing::info!(name, pid = proc.id(), cpus = %on, log = %log.display(), "started");
    Ok(Child {
        name: name.to_string(),
        proc,
        log,
        bin: String::new(),
        args: vec![],
        pin: cpus,
        restarts: 0,
        restart_at: None,
    })
}

/// The id of the coordinator's `i`-th local actor.
pub fn local_actor_id(i: u32) -> String {
    format!("local-{i}")
}

/// This host's CPUs shared among `n` local actors: `actors.cpus` if set, else disjoint shares
/// of the CPUs the coordinator may run on; `actors.threads` each, else one per CPU of a share.
pub fn actor_shares(a: &ActorsSection, n: u32) -> Result<Vec<Share>> {
    let pinned = a.cpu_lists().map_err(anyhow::Error::msg)?;
    Ok(cores::plan(&cores::available(), n as usize, a.threads as usize, &pinned))
}

/// The local learner's share and whether it is pinned: `learner.cpus` when set (pinned),
/// else every CPU of the coordinator; `learner.threads`, else one per CPU of the share.
pub fn learner_share(l: &LearnerSection) -> Result<(Share, bool)> {
    let pinned = l.cpu_list().map_err(anyhow::Error::msg)?;
    let is_pinned = pinned.is_some();
    let cpus = pinned.unwrap_or_else(cores::available);
    let threads = if l.threads > 0 { l.threads as usize } else { cpus.len() };
    Ok((Share { cpus, threads }, is_pinned))
}

/// Sends SIGTERM to a child.
fn terminate(c: &Child) {
    runtime::procs::terminate(&c.proc);
}

/// Waits up to `secs` for every child to exit, then kills the rest.
async fn reap(children: &mut [Child], secs: u64) {
    let deadline = tokio::time::Instant::now() + std::time::Duration::from_secs(secs);
    for c in children.iter_mut() {
        match tokio::time::timeout_at(deadline, c.proc.wait()).await {
            Ok(Ok(status)) if !status.success() => {
                tracing::warn!(name = %c.name, %status, log = %c.log.display(), "child exited with an error")
            }
            Ok(_) => {}
            Err(_) => {
                tracing::warn!(name = %c.name, "child did not stop in time; killed");
                let _ = c.proc.kill().await;
            }
        }
    }
}

/// The learner died while the run needed it (a local child exited, or a learner of its own
/// host vanished): the stage in flight is run again by a learner started from the last
/// stage's checkpoint.
#[derive(Debug, thiserror::Error)]
#[error("{why}")]
pub struct LearnerExited {
    /// What happened, and where to look.
    pub why: String,
}

/// How the learner and local actors of a run are started.
#[derive(Debug, Clone)]
pub struct Launch {
    /// The router endpoint they connect to.
    pub connect: String,
    /// Where the learner listens for peers (None: its default).
    pub learner_listen: Option<String>,
    /// The run's resolved config file.
    pub config: PathBuf,
    /// The run directory.
    pub run_dir: PathBuf,
    /// A secured run's certificates, which every child presents (`--certs`).
    pub certs: Option<PathBuf>,
    /// A plain run that serves other hosts (`zenoh.insecure`): the learner listens beyond
    /// loopback, and says so (`--insecure`).
    pub insecure: bool,
}

impl Launch {
    fn logs(&self) -> PathBuf {
        self.run_dir.join("logs")
    }

    /// `--connect ROUTER --config FILE` (and `--certs DIR`): how the learner and every local
    /// actor join the run.
    fn join_args(&self) -> Vec<String> {
        let mut args = vec![
            "--connect".into(),
            self.connect.clone(),
            "--config".into(),
            self.config.to_string_lossy().to_string(),
        ];
        if let Some(dir) = &self.certs {
            args.extend(["--certs".into(), dir.to_string_lossy().to_string()]);
        }
        if self.insecure {
            args.push("--insecure".into());
        }
        args
    }
}

/// The run's child processes.
pub struct Children {
    launch: Launch,
    list: Vec<Child>,
    /// `python -m crl.loggers` (when `logging.backends` names any).
    loggers: Option<Child>,
}

impl Children {
    /// No children yet.
    pub fn new(launch: Launch) -> Self {
        Children { launch, list: vec![], loggers: None }
    }

    /// Starts `python -m crl.loggers RUN_DIR` in the project's venv: the run's metrics stream
    /// into TensorBoard and W&B while it runs ([`Children::stop_loggers`] at the end).
    pub fn start_loggers(&mut self) -> Result<()> {
        let venv = runtime::venv::resolve(None);
        let mut cmd = runtime::venv::python_module(&venv, "crl.loggers");
        cmd.arg(&self.launch.run_dir);
        let child = spawn(cmd, "loggers", None, &self.launch.logs()).with_context(|| {
            format!("starting python -m crl.loggers in {} (is the venv built? `make setup`)", venv.display())
        })?;
        self.loggers = Some(child);
        Ok(())
    }

    /// Lets the loggers read the metrics stream to its end and close their files (SIGTERM),
    /// waiting up to `secs`.
    pub async fn stop_loggers(&mut self, secs: u64) {
        if let Some(c) = self.loggers.take() {
            terminate(&c);
            reap(&mut [c], secs).await;
        }
    }

    /// Builds the base policy if it is missing (`learner pretrain`: built once, then cached),
    /// before any actor needs it. Returns the base checkpoint's path, or `None` for a policy
    /// that brings its own weights.
    ///
    /// `key` names what the base depends on (the run's suite and policy sections): a later
    /// run of the same process with the same key (a study's next method) reuses the answer
    /// while the checkpoint is still there, without starting Python again.
    pub async fn pretrain(&self, key: &str, shutdown: &Shutdown) -> Result<Option<PathBuf>> {
        static KNOWN: std::sync::Mutex<std::collections::BTreeMap<String, Option<PathBuf>>> =
            std::sync::Mutex::new(std::collections::BTreeMap::new());
        if let Some(known) = KNOWN.lock().unwrap().get(key).filter(|b| b.as_ref().is_none_or(|p| p.is_file())) {
            tracing::info!(base = ?known, "base policy as built for an earlier run of this process");
            return Ok(known.clone());
        }
        let base = self.build_base(shutdown).await?;
        KNOWN.lock().unwrap().insert(key.to_string(), base.clone());
        Ok(base)
    }

    async fn build_base(&self, shutdown: &Shutdown) -> Result<Option<PathBuf>> {
        let manifest = self.launch.logs().join("base.json");
        let _ = std::fs::remove_file(&manifest);
        let args = [
            "pretrain".to_string(),
            "--config".into(),
            self.launch.config.to_string_lossy().to_string(),
            "--manifest".into(),
            manifest.to_string_lossy().to_string(),
        ];
        let mut child = start("learner", "pretrain", &args, None, &self.launch.logs())?;
        tracing::info!(log = %child.log.display(), "preparing the base policy (built once, then cached in .cache/base)");
        tokio::select! {
            status = child.proc.wait() => {
                let status = status?;
                if !status.success() {
                    bail!("building the base policy failed ({status}); see {}", child.log.display());
                }
            }
            _ = shutdown.wait() => {
                terminate(&child);
                bail!("interrupted while building the base policy");
            }
        }
        let text = std::fs::read_to_string(&manifest)
            .with_context(|| format!("`learner pretrain` wrote no {}", manifest.display()))?;
        let v: serde_json::Value =
            serde_json::from_str(&text).with_context(|| format!("{} is not JSON", manifest.display()))?;
        Ok(v["base"].as_str().filter(|p| !p.is_empty()).map(PathBuf::from))
    }

    /// Starts the learner of incarnation `epoch` with its share of the CPUs, from the
    /// checkpoint of stage `stages_done` when that is not 0, holding `lease_key` (in its
    /// environment); a learner that exited before is replaced.
    pub fn start_learner(
        &mut self,
        stages_done: u32,
        epoch: u64,
        share: &Share,
        pinned: bool,
        lease_key: &LeaseKey,
    ) -> Result<()> {
        let l = &self.launch;
        let mut args = l.join_args();
        args.extend(["--threads".into(), share.threads.to_string()]);
        args.extend([
            "--run-dir".into(),
            l.run_dir.to_string_lossy().to_string(),
            "--epoch".into(),
            epoch.to_string(),
            "--id".into(),
            crate::ledger::learner_id(epoch),
        ]);
        if let Some(l) = &l.learner_listen {
            args.extend(["--listen".into(), l.clone()]);
        }
        if stages_done > 0 {
            args.push("--from-checkpoint".into());
            args.push(l.run_dir.join("learner").join(format!("stage-{stages_done}")).to_string_lossy().to_string());
        }
        let env = [(LeaseKey::ENV, lease_key.to_hex())];
        let mut child =
            start_with("learner", "learner", &args, &env, pinned.then_some(share.cpus.as_slice()), &l.logs())?;
        match self.list.iter().position(|c| c.name == "learner") {
            Some(i) => {
                child.restarts = self.list[i].restarts + 1;
                self.list[i] = child;
            }
            None => self.list.push(child),
        }
        Ok(())
    }

    /// Starts one local actor of `envs` simulators per share, pinned to it and with its
    /// thread count, recording into the run directory.
    pub fn start_actors(&mut self, shares: &[Share], envs: u32) -> Result<()> {
        for (i, share) in shares.iter().enumerate() {
            let l = &self.launch;
            let mut args = l.join_args();
            args.extend([
                "--id".into(),
                local_actor_id(i as u32),
                "--envs".into(),
                envs.to_string(),
                "--threads".into(),
                share.threads.to_string(),
            ]);
            args.extend(["--record-dir".into(), l.run_dir.join("recordings").to_string_lossy().to_string()]);
            let child = start("actor", &format!("actor-{i}"), &args, Some(&share.cpus), &l.logs())?;
            self.list.push(child);
        }
        Ok(())
    }

    /// A [`LearnerExited`] error if the learner has exited (the run starts it again from its
    /// checkpoint); a local actor that exited is started again after its [`backoff`] (its
    /// leases went back to the queue when its liveliness token vanished).
    pub fn check(&mut self) -> Result<()> {
        let logs = self.launch.logs();
        for c in self.list.iter_mut() {
            if let Some(at) = c.restart_at {
                if std::time::Instant::now() >= at {
                    let mut again = start(&c.bin, &c.name, &c.args, c.pin.as_deref(), &logs)?;
                    again.restarts = c.restarts + 1;
                    tracing::info!(name = %c.name, restarts = again.restarts, "local actor started again");
                    *c = again;
                }
                continue;
            }
            if let Ok(Some(status)) = c.proc.try_wait() {
                if c.name == "learner" {
                    return Err(LearnerExited {
                        why: format!("the learner exited ({status}); see {}", c.log.display()),
                    }
                    .into());
                }
                let wait = backoff(c.restarts);
                tracing::warn!(name = %c.name, %status, log = %c.log.display(), "local actor exited; starting it again in {wait:?}");
                c.restart_at = Some(std::time::Instant::now() + wait);
            }
        }
        Ok(())
    }

    /// Restarts of local actors so far (shown in the status).
    pub fn actor_restarts(&self) -> u32 {
        self.list.iter().filter(|c| c.name != "learner").map(|c| c.restarts).sum()
    }

    /// The learner's log file.
    pub fn learner_log(&self) -> PathBuf {
        self.launch.logs().join("learner.log")
    }

    /// Asks every child to stop (SIGTERM) and waits up to `secs` before killing the rest.
    pub async fn stop(&mut self, secs: u64) {
        for c in &self.list {
            terminate(c);
        }
        reap(&mut self.list, secs).await;
    }
}
