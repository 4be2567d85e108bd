//! Signals: SIGINT and SIGTERM ask a process to stop cleanly (leases handed back, files
//! flushed, tokens undeclared).

use tokio::sync::watch;

/// A flag every task of a process can wait on or poll.
#[derive(Clone)]
pub struct Shutdown {
    rx: watch::Receiver<bool>,
    tx: std::sync::Arc<watch::Sender<bool>>,
}

impl Shutdown {
    /// Installs the signal handlers.
    pub fn install() -> Self {
        let (tx, rx) = watch::channel(false);
        let tx = std::sync::Arc::new(tx);
        let t = tx.clone();
        tokio::spawn(async move {
            use tokio::signal::unix::{signal, SignalKind};
            let mut term = signal(SignalKind::terminate()).expect("SIGTERM handler");
            let mut int = signal(SignalKind::interrupt()).expect("SIGINT handler");
            let name = tokio::select! { _ = term.recv() => "SIGTERM", _ = int.recv() => "SIGINT" };
            tracing::info!(signal = name, "stopping");
            let _ = t.send(true);
        });
        Shutdown { rx, tx }
    }

    /// Asks for shutdown from inside the process.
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
