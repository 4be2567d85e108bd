//! Child processes a crl process supervises (the coordinator's learner and local actors, the
//! actor processes that fill a host): started pinned to their CPUs, told to stop when their
//! parent dies, and started again with back-off when they exit.

use std::path::Path;
use std::process::Stdio;
use std::time::Duration;

/// How long a child that exited waits before it starts again: 1 s, doubling per restart,
/// at most a minute (a child that cannot start does not spin).
pub fn backoff(restarts: u32) -> Duration {
    Duration::from_secs(1u64 << restarts.min(6)).min(Duration::from_secs(60))
}

/// Spawns `cmd` pinned to `pin` (any CPU when None), its output appended to `log` (else this
/// process's own), its stdin closed. The child gets SIGTERM when this process dies, so a
/// killed parent leaves no orphans; dropping the handle kills it.
pub fn spawn_pinned(
    cmd: std::process::Command,
    pin: Option<&[usize]>,
    log: Option<&Path>,
) -> std::io::Result<tokio::process::Child> {
    let mut cmd = tokio::process::Command::from(cmd);
    cmd.stdin(Stdio::null()).kill_on_drop(true);
    if let Some(log) = log {
        let out = std::fs::OpenOptions::new().create(true).append(true).open(log)?;
        cmd.stdout(out.try_clone()?).stderr(out);
    }
    let pinned = pin.map(<[usize]>::to_vec);
    // SAFETY: prctl and sched_setaffinity are async-signal-safe; prctl only asks the kernel to
    // send SIGTERM to the child when this process dies, and the affinity set here is
    // inherited by every thread the child starts.
    unsafe {
        cmd.pre_exec(move || {
            libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
            match &pinned {
                Some(c) => crate::cores::pin(c),
                None => Ok(()),
            }
        });
    }
    cmd.spawn()
}

/// Asks `child` to stop (SIGTERM), as Ctrl-C would: it hands its work back and exits.
pub fn terminate(child: &tokio::process::Child) {
    if let Some(pid) = child.id() {
        // SAFETY: plain kill(2) on our own child's pid.
        unsafe {
            libc::kill(pid as i32, libc::SIGTERM);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn restarts_back_off_from_one_second_to_a_minute() {
        let secs: Vec<u64> = (0..9).map(|k| backoff(k).as_secs()).collect();
        assert_eq!(secs, vec![1, 2, 4, 8, 16, 32, 60, 60, 60]);
    }

    #[tokio::test]
    async fn a_child_runs_on_the_cpus_it_is_pinned_to() {
        let cpu = crate::cores::available()[0];
        let mut cmd = std::process::Command::new("grep");
        cmd.args(["Cpus_allowed_list", "/proc/self/status"]);
        let dir = std::env::temp_dir().join(format!("crl-procs-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let log = dir.join("child.log");
        let status = spawn_pinned(cmd, Some(&[cpu]), Some(&log)).unwrap().wait().await.unwrap();
        assert!(status.success());
        let out = std::fs::read_to_string(&log).unwrap();
        assert_eq!(out.split(':').nth(1).map(str::trim), Some(cpu.to_string().as_str()), "{out}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
