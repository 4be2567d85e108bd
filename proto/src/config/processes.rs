//! `[actors]` and `[learner]`: how many processes, where they run, on which CPUs (and the CPU lists they take).

use serde::{Deserialize, Serialize};

/// `[actors]`
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ActorsSection {
    /// Local actors the coordinator spawns; None = one per core.
    pub count: Option<u32>,
    /// Simulator instances per actor (K).
    pub envs_per_actor: u32,
    /// The venv whose interpreter actors embed; empty = the project's `.venv`.
    pub python: String,
    /// Seconds a lease lasts before its work goes back to the queue.
    pub lease_timeout_s: u64,
    /// Leases one actor may hold at once: the item it runs and one that fills its envs'
    /// tail. An actor asking for more is told to wait, so that no actor can take the queue.
    pub max_leases_per_actor: u32,
    /// An actor whose envs go idle at the end of a work item leases the next one (up to
    /// `max_leases_per_actor` held) and runs its episodes in those envs. Each episode samples
    /// from its own stream in a batch of fixed size, so a seeded run gives the same episodes
    /// however the tails were filled; an actor whose policy rounds a row by its place in the
    /// batch says so and leaves its tails empty.
    pub fill_tail: bool,
    /// Record trajectories to `runs/{run}/recordings/*.mcap`.
    pub record: bool,
    /// Evaluation episodes per task and stage that local actors record with their frames
    /// (those of initial states 0..N-1) and the coordinator renders as MP4 under
    /// `runs/{run}/videos/`, linked from `report.md`; 0 = none.
    pub videos_per_eval: u32,
    /// Seconds a run with work to do and no actor alive waits before it fails; 0 = wait
    /// for actors to join however long it takes (the status says it is waiting).
    pub wait_timeout_s: u64,
    /// Torch/OpenMP threads of each local actor; 0 = one per CPU of its share.
    pub threads: u32,
    /// CPU lists ("0-1") that local actor k is pinned to, taken in turn; empty = disjoint
    /// shares of the coordinator's CPUs, as many whole CPUs each as fit.
    pub cpus: Vec<String>,
}

impl Default for ActorsSection {
    fn default() -> Self {
        ActorsSection {
            count: None,
            envs_per_actor: 8,
            python: String::new(),
            lease_timeout_s: 300,
            max_leases_per_actor: 2,
            fill_tail: true,
            record: false,
            videos_per_eval: 0,
            wait_timeout_s: 0,
            threads: 0,
            cpus: vec![],
        }
    }
}

impl ActorsSection {
    /// `cpus` read: one CPU list per pinned local actor (empty: none pinned by hand).
    pub fn cpu_lists(&self) -> Result<Vec<Vec<usize>>, String> {
        self.cpus.iter().enumerate().map(|(i, c)| parse_cpus(c).map_err(|e| format!("actors.cpus[{i}]: {e}"))).collect()
    }
}

/// `[learner]`
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LearnerSection {
    /// The learner runs on a host of its own (`learner --connect tcp/HOST:7447` there, kept
    /// alive by that host's supervisor): the coordinator starts none, waits for one to join,
    /// and treats its vanished liveliness token as its death. Default: a local child.
    pub remote: bool,
    /// Torch/OpenMP threads of the local learner; 0 = one per CPU it is pinned to, else one
    /// per CPU of the coordinator (at `grpo.max_policy_lag` 0 the learner's updates and the
    /// actors' rollouts take turns, so it shares the actors' CPUs without fighting them).
    pub threads: u32,
    /// A CPU list ("2-3") the local learner is pinned to; empty = not pinned.
    pub cpus: String,
    /// MiB of trajectory frames the learner holds unread at most (while an update keeps it
    /// busy); beyond it, senders wait. Two updates of the quickstart's frames are about 40.
    pub inbox_mb: u32,
}

impl Default for LearnerSection {
    fn default() -> Self {
        LearnerSection { remote: false, threads: 0, cpus: String::new(), inbox_mb: 512 }
    }
}

impl LearnerSection {
    /// `cpus` read: the CPUs the local learner is pinned to (None: not pinned).
    pub fn cpu_list(&self) -> Result<Option<Vec<usize>>, String> {
        if self.cpus.is_empty() {
            return Ok(None);
        }
        parse_cpus(&self.cpus).map(Some).map_err(|e| format!("learner.cpus: {e}"))
    }
}

/// CPUs a CPU list may name (the kernel's `CPU_SETSIZE`).
pub const MAX_CPUS: usize = 1024;

/// Parses a CPU list as `taskset -c` and /proc write them: `"0-3,6"`.
pub fn parse_cpus(s: &str) -> Result<Vec<usize>, String> {
    let bad = || format!("CPU list {s:?}: expected numbers and ranges such as \"0-3,6\"");
    let mut out = vec![];
    for part in s.split(',').map(str::trim).filter(|p| !p.is_empty()) {
        let (a, b) = match part.split_once('-') {
            Some((a, b)) => {
                (a.trim().parse::<usize>().map_err(|_| bad())?, b.trim().parse::<usize>().map_err(|_| bad())?)
            }
            None => {
                let a = part.parse::<usize>().map_err(|_| bad())?;
                (a, a)
            }
        };
        if a > b || b >= MAX_CPUS {
            return Err(bad());
        }
        out.extend(a..=b);
    }
    out.sort_unstable();
    out.dedup();
    if out.is_empty() {
        return Err(bad());
    }
    Ok(out)
}

/// A CPU list in the form [`parse_cpus`] reads (`[0, 1, 2, 5]` → `"0-2,5"`).
pub fn format_cpus(cpus: &[usize]) -> String {
    let mut parts: Vec<String> = vec![];
    let mut i = 0;
    while i < cpus.len() {
        let mut j = i;
        while j + 1 < cpus.len() && cpus[j + 1] == cpus[j] + 1 {
            j += 1;
        }
        parts.push(if i == j { cpus[i].to_string() } else { format!("{}-{}", cpus[i], cpus[j]) });
        i = j + 1;
    }
    parts.join(",")
}
