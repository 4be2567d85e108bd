//! What every crl process stands on: a Zenoh session built from the run config ([`net`]),
//! the certificates of a secured run ([`certs`]) and joining one with a token ([`join`]),
//! liveliness ([`alive`]), signals, shutdown and owned background tasks ([`shutdown`]),
//! tracing ([`logging`]), large frames through shared memory ([`shm`]), the shared command-line flags ([`cli`]), thread and CPU shares
//! ([`cores`]), durable files
//! ([`files`]), where the checkout and its venvs are ([`venv`]) and, for actors and the
//! learner, the embedded Python ([`python`]).

pub mod alive;
pub mod artefact;
pub mod certs;
pub mod cli;
pub mod cores;
pub mod files;
pub mod join;
pub mod logging;
pub mod net;
pub mod procs;
#[cfg(feature = "python")]
pub mod python;
pub mod shm;
pub mod shutdown;
pub mod venv;

/// Milliseconds since the Unix epoch (timestamps in status and metrics).
pub fn now_ms() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_millis() as u64).unwrap_or(0)
}
