//! Child processes: the learner and the local actors, started from the binaries beside this
//! one, with their output in `runs/{run}/logs/`, and told to stop if the coordinator dies.

use anyhow::{Context, Result};
use std::path::{Path, PathBuf};
use std::process::Stdio;

/// The directory of crl's binaries: `$CRL_BIN_DIR`, else the one holding this executable.
pub fn bin_dir() -> PathBuf {
    std::env::var_os("CRL_BIN_DIR").map(PathBuf::from).unwrap_or_else(|| {
        std::env::current_exe().ok().and_then(|p| p.parent().map(Path::to_path_buf)).unwrap_or_else(|| PathBuf::from("."))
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
}

/// Starts `bin` with `args`, output appended to `logs/{name}.log`.
pub fn start(bin: &str, name: &str, args: &[String], log_dir: &Path) -> Result<Child> {
    std::fs::create_dir_all(log_dir)?;
    let log = log_dir.join(format!("{name}.log"));
    let out = std::fs::OpenOptions::new().create(true).append(true).open(&log)?;
    let path = bin_dir().join(bin);
    let mut cmd = tokio::process::Command::new(&path);
    cmd.args(args).stdin(Stdio::null()).stdout(out.try_clone()?).stderr(out).kill_on_drop(true);
    // SAFETY: prctl is async-signal-safe; it only asks the kernel to send SIGTERM to the
    // child when this process dies, so that a killed coordinator leaves no orphans.
    unsafe {
        cmd.pre_exec(|| {
            libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
            Ok(())
        });
    }
    let proc = cmd.spawn().with_context(|| format!("starting {} (build it with `make build`)", path.display()))?;
    tracing::info!(name, pid = proc.id(), log = %log.display(), "started");
    Ok(Child { name: name.to_string(), proc, log })
}

/// Sends SIGTERM to a child.
pub fn terminate(c: &Child) {
    if let Some(pid) = c.proc.id() {
        // SAFETY: plain kill(2) on our own child's pid.
        unsafe {
            libc::kill(pid as i32, libc::SIGTERM);
        }
    }
}

/// Waits up to `secs` for every child to exit, then kills the rest.
pub async fn reap(children: &mut [Child], secs: u64) {
    let deadline = tokio::time::Instant::now() + std::time::Duration::from_secs(secs);
    for c in children.iter_mut() {
        match tokio::time::timeout_at(deadline, c.proc.wait()).await {
            Ok(Ok(status)) if !status.success() => tracing::warn!(name = %c.name, %status, log = %c.log.display(), "child exited with an error"),
            Ok(_) => {}
            Err(_) => {
                tracing::warn!(name = %c.name, "child did not stop in time; killed");
                let _ = c.proc.kill().await;
            }
        }
    }
}
