//! `actor --connect` on a whole host: as many actor processes as its free CPUs hold, each
//! pinned to its share with its own thread count (the layout the coordinator gives its local
//! actors, [`cores::plan`], started by the same code, [`runtime::procs`]), supervised (one
//! that exits with an error starts again after a back-off), all leaving together on Ctrl-C
//! or when the run ends. One simulator loop is one Python interpreter, about one core's
//! worth: a host fills with processes, not with threads.

use anyhow::{bail, Result};
use runtime::cores::{self, Share};
use runtime::procs;
use runtime::shutdown::Shutdown;
use std::ffi::OsString;
use std::path::Path;
use std::time::{Duration, Instant};

/// The flags a member's command line gets from its parent, not from the user's.
const PARENT_FLAGS: &[&str] = &["--id", "--processes", "--cpus", "--threads"];

/// The CPUs of `cpus` that no other actor of this host holds in `dir` (each probed: claimed,
/// then let go, so that the members claim them).
pub fn free_cpus(cpus: &[usize], dir: &Path) -> Vec<usize> {
    cpus.iter().filter(|&&c| cores::claim(&[c], dir).is_some()).copied().collect()
}

/// The members' shares: `processes` of the `cpus` (one per CPU when None), capped by the
/// cgroup's CPU quota `quota` when there is one. Empty when one process is all that fits.
pub fn layout(cpus: &[usize], processes: Option<usize>, quota: Option<usize>) -> Vec<Share> {
    let fit = quota.map_or(cpus.len(), |q| q.min(cpus.len()));
    let n = processes.unwrap_or(fit).max(1);
    if n == 1 {
        return vec![];
    }
    cores::plan(cpus, n, 0, &[])
}

/// Member `k`'s command line: the parent's own arguments without the flags the parent sets
/// (`--id`, `--processes`, `--cpus`, `--threads`, either spelling), then its id, one process,
/// and its share's thread count.
pub fn member_args(parent: &[OsString], id: &str, threads: usize) -> Vec<OsString> {
    let mut out = vec![];
    let mut skip_value = false;
    for a in parent {
        if skip_value {
            skip_value = false;
            continue;
        }
        let s = a.to_string_lossy();
        if PARENT_FLAGS.contains(&s.as_ref()) {
            skip_value = true;
            continue;
        }
        if PARENT_FLAGS.iter().any(|f| s.starts_with(&format!("{f}="))) {
            continue;
        }
        out.push(a.clone());
    }
    for a in ["--id", id, "--processes", "1", "--threads", &threads.to_string()] {
        out.push(a.into());
    }
    out
}

/// One actor process of this host.
struct Member {
    id: String,
    share: Share,
    child: Option<tokio::process::Child>,
    started: Instant,
    restarts: u32,
    /// Exits in a row within [`QUICK`] of a start: a member that cannot start at all.
    quick_failures: u32,
    restart_at: Option<Instant>,
    done: bool,
    /// Ended without a certificate ([`NO_CERTIFICATE`]): done, but it never worked.
    dropped: bool,
}

/// A member's exit status when its join token gave it no certificate (used up, expired,
/// revoked: [`runtime::join::Refused`]): no restart would get one, so the host runs without
/// it.
pub const NO_CERTIFICATE: i32 = 78;

/// An exit this soon after a start is a failure to start, not a crash in a run.
const QUICK: Duration = Duration::from_secs(10);

/// Failures to start in a row after which the host's actor gives up (the reason is in the
/// member's output, which is this process's).
const GIVE_UP_AFTER: u32 = 5;

impl Member {
    fn start(&mut self, parent: &[OsString]) -> Result<()> {
        let mut cmd = std::process::Command::new(std::env::current_exe()?);
        cmd.args(member_args(parent, &self.id, self.share.threads));
        let child = procs::spawn_pinned(cmd, Some(&self.share.cpus), None)?;
        tracing::info!(actor = %self.id, pid = child.id(), cpus = %cores::format_cpus(&self.share.cpus), threads = self.share.threads, "actor process started");
        self.child = Some(child);
        self.started = Instant::now();
        self.restart_at = None;
        Ok(())
    }
}

/// Runs one actor process per share, named `{id}-{k}`, until every one has finished its run
/// (exit 0) or `shutdown` is raised (each is asked to stop, and given 30 s).
pub async fn run(id: &str, shares: Vec<Share>, shutdown: Shutdown) -> Result<()> {
    if shares.is_empty() {
        bail!("no actor processes to start");
    }
    let parent: Vec<OsString> = std::env::args_os().skip(1).collect();
    let mut members: Vec<Member> = shares
        .into_iter()
        .enumerate()
        .map(|(k, share)| Member {
            id: format!("{id}-{k}"),
            share,
            child: None,
            started: Instant::now(),
            restarts: 0,
            quick_failures: 0,
            restart_at: None,
            done: false,
            dropped: false,
        })
        .collect();
    tracing::info!(processes = members.len(), "this host's actor processes, one per share of its CPUs");
    for m in &mut members {
        m.start(&parent)?;
    }
    loop {
        if shutdown.requested() {
            return stop(&mut members).await;
        }
        for m in &mut members {
            if let Some(at) = m.restart_at {
                if Instant::now() >= at {
                    m.start(&parent)?;
                }
                continue;
            }
            let Some(child) = m.child.as_mut() else { continue };
            let Ok(Some(status)) = child.try_wait() else { continue };
            m.child = None;
            if status.success() {
                tracing::info!(actor = %m.id, "actor process finished");
                m.done = true;
                continue;
            }
            if status.code() == Some(NO_CERTIFICATE) {
                tracing::warn!(actor = %m.id, "actor process got no certificate from the join token (its output above says why); this host runs without it: `coordinator token --uses N` makes a token for more");
                (m.done, m.dropped) = (true, true);
                continue;
            }
            // A member that ran a while before it died is not failing to start: its back-off
            // starts over.
            if m.started.elapsed() > Duration::from_secs(60) {
                m.restarts = 0;
            }
            m.quick_failures = if m.started.elapsed() < QUICK { m.quick_failures + 1 } else { 0 };
            if m.quick_failures >= GIVE_UP_AFTER {
                let (id, n) = (m.id.clone(), m.quick_failures);
                stop(&mut members).await?;
                bail!("actor process {id} exited ({status}) {n} times within {QUICK:?} of its start: its output above says why");
            }
            let wait = procs::backoff(m.restarts);
            m.restarts += 1;
            tracing::warn!(actor = %m.id, %status, restarts = m.restarts, "actor process exited; starting it again in {wait:?}");
            m.restart_at = Some(Instant::now() + wait);
        }
        if members.iter().all(|m| m.done) {
            if members.iter().all(|m| m.dropped) {
                bail!("no actor process of this host got a certificate from the join token: its output above says why");
            }
            tracing::info!("every actor process of this host finished");
            return Ok(());
        }
        tokio::select! {
            _ = shutdown.wait() => {}
            _ = tokio::time::sleep(Duration::from_millis(200)) => {}
        }
    }
}

/// Asks every member to stop and waits up to 30 s for each, then kills the rest.
async fn stop(members: &mut [Member]) -> Result<()> {
    for c in members.iter().filter_map(|m| m.child.as_ref()) {
        procs::terminate(c);
    }
    let deadline = tokio::time::Instant::now() + Duration::from_secs(30);
    for m in members.iter_mut() {
        if let Some(c) = m.child.as_mut() {
            if tokio::time::timeout_at(deadline, c.wait()).await.is_err() {
                tracing::warn!(actor = %m.id, "actor process did not stop in time; killed");
                let _ = c.kill().await;
            }
        }
    }
    tracing::info!("this host's actor processes stopped");
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_host_is_cut_into_one_process_per_cpu_unless_told_or_capped() {
        let cpus = [0, 1, 2, 3];
        let one_each: Vec<Vec<usize>> = layout(&cpus, None, None).into_iter().map(|s| s.cpus).collect();
        assert_eq!(one_each, vec![vec![0], vec![1], vec![2], vec![3]]);
        let two = layout(&cpus, Some(2), None);
        assert_eq!(
            two.iter().map(|s| (s.cpus.clone(), s.threads)).collect::<Vec<_>>(),
            vec![(vec![0, 1], 2), (vec![2, 3], 2)]
        );
        assert_eq!(layout(&cpus, None, Some(2)).len(), 2, "a cgroup quota of 2 CPUs: two processes");
        assert!(layout(&cpus, Some(1), None).is_empty(), "one process: no members, the actor itself");
        assert!(layout(&[5], None, None).is_empty());
    }

    #[test]
    fn a_member_gets_the_parents_arguments_with_its_own_id_and_share() {
        let parent: Vec<OsString> = [
            "--connect",
            "tcp/h:7447",
            "--id",
            "gpu-box",
            "--processes=4",
            "--cpus",
            "0-3",
            "--follow",
            "--threads",
            "8",
        ]
        .iter()
        .map(OsString::from)
        .collect();
        let args: Vec<String> =
            member_args(&parent, "gpu-box-2", 1).into_iter().map(|a| a.into_string().unwrap()).collect();
        assert_eq!(
            args,
            ["--connect", "tcp/h:7447", "--follow", "--id", "gpu-box-2", "--processes", "1", "--threads", "1"]
        );
    }

    #[test]
    fn cpus_another_actor_holds_are_not_free() {
        let dir = std::env::temp_dir().join(format!("crl-fleet-{}", std::process::id()));
        let held = cores::claim(&[1], &dir).unwrap();
        assert_eq!(free_cpus(&[0, 1, 2], &dir), vec![0, 2]);
        drop(held);
        assert_eq!(free_cpus(&[0, 1, 2], &dir), vec![0, 1, 2], "probing lets go of what it took");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
