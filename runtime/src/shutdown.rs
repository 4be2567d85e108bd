//! Stopping a process cleanly. A [`Shutdown`] is a flag every task can poll or wait on;
//! binaries raise it from SIGINT/SIGTERM ([`Shutdown::on_signals`]) and pass it to their
//! library's entry point, so that a test or an embedding program stops a coordinator, actor
//! or learner the same way a signal does (leases handed back, files flushed, tokens
//! undeclared). [`Tasks`] owns a component's background tasks and awaits them at shutdown.

use std::future::Future;
use tokio::sync::watch;

/// A flag every task of a process can wait on or poll.
#[derive(Clone)]
pub struct Shutdown {
    rx: watch::Receiver<bool>,
    tx: std::sync::Arc<watch::Sender<bool>>,
}

impl Default for Shutdown {
    fn default() -> Self {
        Self::new()
    }
}

impl Shutdown {
    /// A flag that only [`Shutdown::trigger`] raises (what tests and embedding programs pass).
    pub fn new() -> Self {
        let (tx, rx) = watch::channel(false);
        Shutdown { rx, tx: std::sync::Arc::new(tx) }
    }

    /// A flag also raised by SIGINT or SIGTERM: what a binary passes to its entry point.
    /// Must be called inside a tokio runtime.
    pub fn on_signals() -> Self {
        let s = Self::new();
        let t = s.clone();
        tokio::spawn(async move {
            use tokio::signal::unix::{signal, SignalKind};
            let mut term = signal(SignalKind::terminate()).expect("SIGTERM handler");
            let mut int = signal(SignalKind::interrupt()).expect("SIGINT handler");
            let name = tokio::select! { _ = term.recv() => "SIGTERM", _ = int.recv() => "SIGINT" };
            tracing::info!(signal = name, "stopping");
            t.trigger();
        });
        s
    }

    /// Asks for shutdown.
    pub fn trigger(&self) {
        let _ = self.tx.send(true);
    }

    /// Whether shutdown was asked for.
    pub fn requested(&self) -> bool {
        *self.rx.borrow()
    }

    /// Resolves when shutdown is asked for.
    pub async fn wait(&self) {
        let mut rx = self.rx.clone();
        let _ = rx.wait_for(|v| *v).await;
    }
}

/// The background tasks of one component (subscribers, queryables, timers): each runs until
/// its own loop ends or [`Tasks::shutdown`] stops it, and `shutdown` returns once every one
/// has finished, so none outlives the component that started it.
pub struct Tasks {
    stop: Shutdown,
    set: tokio::task::JoinSet<()>,
}

impl Default for Tasks {
    fn default() -> Self {
        Self::new()
    }
}

impl Tasks {
    /// No tasks yet.
    pub fn new() -> Self {
        Tasks { stop: Shutdown::new(), set: tokio::task::JoinSet::new() }
    }

    /// Runs `fut` until it ends or the tasks are shut down (it is then dropped at its next
    /// await point).
    pub fn spawn<F: Future<Output = ()> + Send + 'static>(&mut self, name: &'static str, fut: F) {
        let stop = self.stop.clone();
        self.set.spawn(async move {
            tokio::select! {
                _ = fut => tracing::debug!(task = name, "task ended"),
                _ = stop.wait() => tracing::debug!(task = name, "task stopped"),
            }
        });
    }

    /// Stops every task and waits until all have finished; a task that panicked is logged.
    pub async fn shutdown(&mut self) {
        self.stop.trigger();
        while let Some(r) = self.set.join_next().await {
            if let Err(e) = r {
                if e.is_panic() {
                    tracing::error!(error = %e, "a background task panicked");
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::{AtomicBool, Ordering};
    use std::sync::Arc;

    #[tokio::test]
    async fn shutdown_stops_and_awaits_every_task() {
        let mut tasks = Tasks::new();
        let finished = Arc::new(AtomicBool::new(false));
        let f = finished.clone();
        let (started_tx, started) = tokio::sync::oneshot::channel();
        tasks.spawn("forever", async move {
            // A task that would never end on its own; its guard records that it was dropped.
            struct Guard(Arc<AtomicBool>);
            impl Drop for Guard {
                fn drop(&mut self) {
                    self.0.store(true, Ordering::SeqCst);
                }
            }
            let _g = Guard(f);
            let _ = started_tx.send(());
            std::future::pending::<()>().await;
        });
        tasks.spawn("short", async {});
        started.await.unwrap();
        tasks.shutdown().await;
        assert!(finished.load(Ordering::SeqCst), "the pending task was not stopped before shutdown returned");
    }

    #[tokio::test]
    async fn a_triggered_flag_wakes_its_waiters() {
        let s = Shutdown::new();
        assert!(!s.requested());
        let w = s.clone();
        let waiter = tokio::spawn(async move { w.wait().await });
        s.trigger();
        waiter.await.unwrap();
        assert!(s.requested());
    }
}
