//! What a person watching a run sees: the live progress line (on a terminal; periodic log
//! lines otherwise) and the JSON `status` that notebooks and dashboards subscribe to.

use crate::ledger::Ledger;
use std::io::IsTerminal;
use std::time::{Duration, Instant};

/// Where a run stands: what its `status` message says besides the ledger's counts.
pub struct Standing<'a> {
    /// The run's name.
    pub run: &'a str,
    /// "training", "evaluating", "done" …
    pub phase: &'a str,
    /// The stage (0: the base model's evaluation).
    pub stage: u32,
    /// Stages in the run.
    pub stages: usize,
    /// The stage's task (or "all tasks").
    pub task: &'a str,
    /// Episodes of the phase done.
    pub done: u64,
    /// Episodes of the phase in all.
    pub total: u64,
}

/// The `status` message: phase, stage, episodes, actors, policy version, queue.
pub fn status_json(at: &Standing, ledger: &Ledger) -> serde_json::Value {
    let Standing { run, phase, stage, stages, task, done, total } = *at;
    let mut status = serde_json::json!({
        "run": run, "phase": phase, "stage": stage, "stages": stages,
        "task": task, "episodes_done": done, "episodes_total": total, "recent_success": ledger.recent_success(),
        "policy_version": ledger.version(), "actors_alive": ledger.actors_alive(), "leases_out": ledger.leases_out(),
        "pending": ledger.pending(), "actor_failure": ledger.actor_failure(),
        "time_ms": runtime::now_ms(),
    });
    if let (Some(o), Ok(serde_json::Value::Object(counts))) =
        (status.as_object_mut(), serde_json::to_value(ledger.refusals()))
    {
        o.extend(counts);
    }
    status
}

/// Seconds left at the pace so far: `elapsed / done × (total − done)`.
pub fn eta(elapsed: Duration, done: u64, total: u64) -> f64 {
    elapsed.as_secs_f64() / (done.max(1) as f64) * (total.saturating_sub(done) as f64)
}

/// The live progress line (a terminal) or periodic log lines (otherwise).
pub struct Progress {
    /// Stages in the run (shown as `stage k/N`).
    pub stages: usize,
    tty: bool,
    last: Instant,
}

impl Progress {
    /// A progress line for `stages` stages, on stderr.
    pub fn new(stages: usize) -> Self {
        Progress { stages, tty: std::io::stderr().is_terminal(), last: Instant::now() - Duration::from_secs(60) }
    }

    fn due(&mut self) -> bool {
        let every = if self.tty { Duration::from_millis(250) } else { Duration::from_secs(10) };
        if self.last.elapsed() >= every {
            self.last = Instant::now();
            true
        } else {
            false
        }
    }

    fn emit(&self, line: String) {
        if self.tty {
            eprint!("\r\x1b[2K{line}");
        } else {
            tracing::info!("{line}");
        }
    }

    /// " (no actor: LAST FAILURE)" while no actor is alive, so the line says why nothing moves.
    fn no_actors(ledger: &Ledger) -> String {
        if ledger.actors_alive() > 0 {
            return String::new();
        }
        match ledger.actor_failure() {
            Some(f) => format!("  (no actor alive; last failure: {})", f.lines().next().unwrap_or("")),
            None => "  (no actor alive: waiting for one)".into(),
        }
    }

    /// Training progress of stage `stage`.
    pub fn show(&mut self, stage: u32, task: &str, done: u64, total: u64, ledger: &Ledger, eta: f64) {
        if self.due() {
            let recent = ledger.recent_success().map(|r| format!("{r:.2}")).unwrap_or_else(|| "-".into());
            self.emit(format!(
                "stage {stage}/{} {task}: episodes {done}/{total}  recent success {recent}  policy v{}  actors {}  ETA {:.0}s{}",
                self.stages, ledger.version(), ledger.actors_alive(), eta, Self::no_actors(ledger)
            ));
        }
    }

    /// Evaluation progress after stage `stage`.
    pub fn show_eval(&mut self, stage: u32, got: usize, total: usize, ledger: &Ledger, eta: f64) {
        if self.due() {
            self.emit(format!(
                "stage {stage}/{} evaluating: episodes {got}/{total}  policy v{}  actors {}  ETA {:.0}s{}",
                self.stages,
                ledger.version(),
                ledger.actors_alive(),
                eta,
                Self::no_actors(ledger)
            ));
        }
    }

    /// A recorded row of the success matrix.
    pub fn row(&mut self, stage: u32, row: &[f64], held: &[f64]) {
        if self.tty {
            eprintln!();
        }
        let f = |v: &[f64]| v.iter().map(|x| format!("{x:.2}")).collect::<Vec<_>>().join(" ");
        tracing::info!(stage, "row recorded: train [{}] held-out [{}]", f(row), f(held));
    }

    /// Ends the line.
    pub fn finish(&mut self) {
        if self.tty {
            eprintln!();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn eta_is_the_pace_so_far_times_what_is_left() {
        assert_eq!(eta(Duration::from_secs(10), 5, 15), 20.0);
        assert_eq!(eta(Duration::from_secs(10), 0, 4), 40.0, "nothing done yet: one unit per elapsed time");
        assert_eq!(eta(Duration::from_secs(10), 20, 15), 0.0, "more done than planned: nothing left");
    }
}
