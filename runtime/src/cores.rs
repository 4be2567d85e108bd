//! Cores: how many threads a process's compute pools get, and which CPUs it runs on.
//!
//! Torch, OpenMP and BLAS each start one thread per core of the machine. Two such processes
//! on one host fight over the cores (their OpenMP threads spin while waiting): two actors with
//! default threads on 2 cores roll out slower together than one alone (docs/measurements.md).
//! So every actor and learner sizes its pools from the cores it is given (`--threads`,
//! default: the CPUs it may run on, no more than its cgroup's CPU quota), and the coordinator
//! gives its local actors disjoint CPU sets ([`plan`]), pinned when they start ([`pin`]).
//! Actors started apart on one host (by hand, as systemd instances, in containers) divide it
//! among themselves: each claims a CPU no other holds ([`share_host`]).

use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

pub use proto::config::{format_cpus, parse_cpus};

/// The thread count this process's Python pools get, set once from `--threads`.
static THREADS: OnceLock<usize> = OnceLock::new();

/// The CPUs this process may run on (its affinity mask; `taskset` and cgroups narrow it).
pub fn available() -> Vec<usize> {
    // SAFETY: sched_getaffinity writes at most size_of::<cpu_set_t>() bytes into `set`.
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        if libc::sched_getaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &mut set) == 0 {
            let cpus: Vec<usize> = (0..libc::CPU_SETSIZE as usize).filter(|&c| libc::CPU_ISSET(c, &set)).collect();
            if !cpus.is_empty() {
                return cpus;
            }
        }
    }
    (0..std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1)).collect()
}

/// CPU seconds this process has used so far, all its threads together (user and system;
/// `CLOCK_PROCESS_CPUTIME_ID`, what Python's `time.process_time()` reads): beside wall time it
/// tells work from waiting (a process that waits uses less CPU than wall).
pub fn process_cpu_s() -> f64 {
    let mut t = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: clock_gettime writes one timespec into `t`.
    if unsafe { libc::clock_gettime(libc::CLOCK_PROCESS_CPUTIME_ID, &mut t) } != 0 {
        return f64::NAN;
    }
    t.tv_sec as f64 + t.tv_nsec as f64 * 1e-9
}

/// One local child's share of the host: the CPUs it is pinned to and its pools' threads.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Share {
    /// CPUs it may run on.
    pub cpus: Vec<usize>,
    /// Threads for torch's intra-op pool, OpenMP and BLAS.
    pub threads: usize,
}

/// Disjoint shares of `cpus` for `n` local actors: as many whole CPUs each as fit (at least
/// one; more actors than CPUs take them in turn, one each), `threads` each when that is not 0,
/// else one per CPU of its share. `pinned[k]`, when given, is actor k's own CPU list (taken
/// in turn when there are fewer lists than actors).
pub fn plan(cpus: &[usize], n: usize, threads: usize, pinned: &[Vec<usize>]) -> Vec<Share> {
    let cpus = if cpus.is_empty() { vec![0] } else { cpus.to_vec() };
    let each = (cpus.len() / n.max(1)).max(1);
    (0..n)
        .map(|k| {
            let set = if pinned.is_empty() {
                (0..each).map(|i| cpus[(k * each + i) % cpus.len()]).collect()
            } else {
                pinned[k % pinned.len()].clone()
            };
            let threads = if threads > 0 { threads } else { set.len() };
            Share { cpus: set, threads }
        })
        .collect()
}

/// Pins the calling thread (in a child between fork and exec: the whole process to be) to
/// `cpus`. Returns the OS error when the kernel refuses (a CPU that is offline or outside the
/// cgroup).
pub fn pin(cpus: &[usize]) -> std::io::Result<()> {
    // SAFETY: `set` is a plain bit set; sched_setaffinity reads size_of::<cpu_set_t>() bytes.
    // Async-signal-safe, so it may run in a pre_exec hook.
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        for &c in cpus {
            libc::CPU_SET(c, &mut set);
        }
        if libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set) != 0 {
            return Err(std::io::Error::last_os_error());
        }
    }
    Ok(())
}

/// Sets this process's thread count and returns it: `n` (`--threads`), else
/// `OMP_NUM_THREADS` from the environment, else one per CPU it may run on, at most its
/// cgroup's CPU quota. Call it first in `main`, before the embedded Python starts.
pub fn set_threads(n: Option<usize>) -> usize {
    *THREADS.get_or_init(|| n.filter(|&n| n > 0).or_else(env_threads).unwrap_or_else(default_threads))
}

/// `OMP_NUM_THREADS`, when the environment sets it.
fn env_threads() -> Option<usize> {
    std::env::var("OMP_NUM_THREADS").ok().and_then(|v| v.trim().parse().ok()).filter(|&n: &usize| n > 0)
}

/// One thread per CPU this process may run on, no more than its cgroup lets it use.
fn default_threads() -> usize {
    let cpus = available().len();
    let quota = std::fs::read_to_string("/sys/fs/cgroup/cpu.max").ok().and_then(|t| quota_cpus(&t));
    quota.map_or(cpus, |q| q.min(cpus)).max(1)
}

/// The CPUs a cgroup v2 `cpu.max` ("QUOTA PERIOD", or "max PERIOD": no limit) allows, rounded
/// up: a container given 1.5 CPUs runs 2 threads, not one per CPU of the machine.
pub fn quota_cpus(cpu_max: &str) -> Option<usize> {
    let mut it = cpu_max.split_whitespace();
    let (quota, period) = (it.next()?, it.next()?);
    let (q, p): (f64, f64) = (quota.parse().ok()?, period.parse().ok()?);
    (q > 0.0 && p > 0.0).then(|| (q / p).ceil() as usize)
}

/// A CPU this process holds while it lives: an advisory lock (`flock`) on
/// `{dir}/cpu-{cpu}.lock`, which the kernel drops when the process exits, however it ends.
#[derive(Debug)]
pub struct CpuClaim {
    /// The CPU held.
    pub cpu: usize,
    _lock: File,
}

/// Where the actors of one host record the CPUs they hold: `$CRL_CPU_CLAIMS`, else
/// `/dev/shm/crl-cpus` (the host's memory, shared by every process and container that
/// shares /dev/shm), else the temp directory's `crl-cpus`.
pub fn claims_dir() -> PathBuf {
    if let Some(d) = std::env::var_os("CRL_CPU_CLAIMS") {
        return PathBuf::from(d);
    }
    let shm = Path::new("/dev/shm");
    if shm.is_dir() {
        shm.join("crl-cpus")
    } else {
        std::env::temp_dir().join("crl-cpus")
    }
}

/// Claims the first of `cpus` that no other process holds in `dir`; None when all are held.
pub fn claim(cpus: &[usize], dir: &Path) -> Option<CpuClaim> {
    std::fs::create_dir_all(dir).ok()?;
    cpus.iter().find_map(|&cpu| {
        let f = std::fs::OpenOptions::new()
            .create(true)
            .truncate(false)
            .write(true)
            .open(dir.join(format!("cpu-{cpu}.lock")))
            .ok()?;
        // SAFETY: flock on a file descriptor this function owns; it takes no pointers.
        let held = unsafe { libc::flock(std::os::fd::AsRawFd::as_raw_fd(&f), libc::LOCK_EX | libc::LOCK_NB) } == 0;
        held.then_some(CpuClaim { cpu, _lock: f })
    })
}

/// How an actor shares its host with the others on it, however they were started. With
/// `--threads` (or `OMP_NUM_THREADS`) and several CPUs, or `CRL_CPU_CLAIMS=off`, it does as
/// told. Otherwise it claims a CPU no other actor holds, pins itself to it and runs one
/// thread per pool: two actors started by hand take a core each instead of both sizing
/// their pools from every core. When every CPU is held, it runs unpinned on one thread. The
/// claim must be kept alive for as long as the process runs.
pub fn share_host(threads: Option<usize>) -> Option<CpuClaim> {
    if std::env::var("CRL_CPU_CLAIMS").is_ok_and(|v| v == "off") {
        set_threads(threads);
        return None;
    }
    let cpus = available();
    let told = threads.filter(|&n| n > 0).or_else(env_threads);
    if told.is_some() && cpus.len() > 1 {
        set_threads(told);
        return None;
    }
    let held = claim(&cpus, &claims_dir());
    match &held {
        Some(c) if cpus.len() > 1 => match pin(&[c.cpu]) {
            Ok(()) => tracing::info!(
                cpu = c.cpu,
                "this actor holds CPU {} of this host (others started here take others)",
                c.cpu
            ),
            Err(e) => tracing::warn!(cpu = c.cpu, error = %e, "could not pin to the CPU claimed"),
        },
        Some(_) => {}
        None => {
            tracing::info!(cpus = %format_cpus(&cpus), "every CPU this actor may use is held by another: it runs unpinned, one thread per pool")
        }
    }
    set_threads(Some(told.unwrap_or(1)));
    held
}

/// This process's thread count ([`set_threads`]; one per available CPU if it was not called).
pub fn threads() -> usize {
    set_threads(None)
}

/// The environment that sizes OpenMP, MKL, OpenBLAS and torch's intra-op pool (torch reads
/// `OMP_NUM_THREADS` when it starts) to `threads`.
pub fn thread_env(threads: usize) -> [(&'static str, String); 3] {
    let n = threads.to_string();
    [("OMP_NUM_THREADS", n.clone()), ("MKL_NUM_THREADS", n.clone()), ("OPENBLAS_NUM_THREADS", n)]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn local_actors_get_disjoint_shares_of_the_cpus() {
        let two = plan(&[0, 1], 2, 0, &[]);
        assert_eq!(two, vec![Share { cpus: vec![0], threads: 1 }, Share { cpus: vec![1], threads: 1 }]);
        let one = plan(&[0, 1], 1, 0, &[]);
        assert_eq!(one, vec![Share { cpus: vec![0, 1], threads: 2 }]);
        let eight = plan(&(0..8).collect::<Vec<_>>(), 3, 0, &[]);
        assert_eq!(eight.iter().map(|s| s.cpus.clone()).collect::<Vec<_>>(), vec![vec![0, 1], vec![2, 3], vec![4, 5]]);
        // More actors than CPUs: one CPU each, in turn; an explicit thread count wins.
        let many = plan(&[4, 5], 3, 0, &[]);
        assert_eq!(many.iter().map(|s| s.cpus.clone()).collect::<Vec<_>>(), vec![vec![4], vec![5], vec![4]]);
        assert!(plan(&[0, 1], 2, 3, &[]).iter().all(|s| s.threads == 3));
        // Pinned by the user: their lists, in turn.
        let pinned = plan(&[0, 1, 2, 3], 3, 0, &[vec![3], vec![0, 1]]);
        assert_eq!(
            pinned,
            vec![
                Share { cpus: vec![3], threads: 1 },
                Share { cpus: vec![0, 1], threads: 2 },
                Share { cpus: vec![3], threads: 1 }
            ]
        );
    }

    #[test]
    fn cpu_time_counts_this_process_s_work() {
        let before = process_cpu_s();
        let mut x = 0u64;
        for i in 0..20_000_000u64 {
            x = std::hint::black_box(x.wrapping_mul(31).wrapping_add(i));
        }
        std::hint::black_box(x);
        let used = process_cpu_s() - before;
        assert!(used > 0.0 && used < 60.0, "{used}");
    }

    #[test]
    fn a_cgroup_quota_caps_the_threads_rounded_up() {
        assert_eq!(quota_cpus("max 100000\n"), None);
        assert_eq!(quota_cpus("150000 100000\n"), Some(2));
        assert_eq!(quota_cpus("100000 100000"), Some(1));
        assert_eq!(quota_cpus("400000 100000"), Some(4));
        assert_eq!(quota_cpus("garbage"), None);
    }

    #[test]
    fn each_process_claims_a_cpu_no_other_holds() {
        let dir = std::env::temp_dir().join(format!("crl-claims-test-{}", std::process::id()));
        let a = claim(&[3, 5], &dir).expect("a free CPU");
        let b = claim(&[3, 5], &dir).expect("the other CPU");
        assert_eq!((a.cpu, b.cpu), (3, 5), "a lock held (by this process's other file) is not taken twice");
        assert!(claim(&[3, 5], &dir).is_none(), "both held");
        drop(a);
        assert_eq!(claim(&[3, 5], &dir).map(|c| c.cpu), Some(3), "a released CPU is free again");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn this_process_may_run_on_some_cpus() {
        let cpus = available();
        assert!(!cpus.is_empty());
        assert!(cpus.windows(2).all(|w| w[0] < w[1]));
    }
}
