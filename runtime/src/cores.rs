//! Cores: how many threads a process's compute pools get, and which CPUs it runs on.
//!
//! Torch, OpenMP and BLAS each start one thread per core of the machine. Two such processes
//! on one host fight over the cores (their OpenMP threads spin while waiting): two actors with
//! default threads on 2 cores ran 2.7× slower than one (docs/measurements.md). So every actor
//! and learner sizes its pools from the cores it is given (`--threads`, default: the CPUs it
//! may run on), and the coordinator gives its local actors disjoint CPU sets ([`plan`]),
//! pinned when they start ([`pin`]).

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
/// `OMP_NUM_THREADS` from the environment, else one per CPU it may run on. Call it first in
/// `main`, before the embedded Python starts.
pub fn set_threads(n: Option<usize>) -> usize {
    *THREADS.get_or_init(|| {
        n.filter(|&n| n > 0)
            .or_else(|| {
                std::env::var("OMP_NUM_THREADS").ok().and_then(|v| v.trim().parse().ok()).filter(|&n: &usize| n > 0)
            })
            .unwrap_or_else(|| available().len())
    })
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
    fn this_process_may_run_on_some_cpus() {
        let cpus = available();
        assert!(!cpus.is_empty());
        assert!(cpus.windows(2).all(|w| w[0] < w[1]));
    }
}
