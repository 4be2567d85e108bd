//! What every crl process stands on: a Zenoh session built from the run config
//! ([`net`]), liveliness ([`alive`]), signals and shutdown ([`shutdown`]), tracing
//! ([`logging`]), the shared command-line flags ([`cli`]) and, for actors and the learner, the embedded Python ([`python`]).

pub mod alive;
pub mod cli;
pub mod logging;
pub mod net;
#[cfg(feature = "python")]
pub mod python;
pub mod shutdown;

/// Milliseconds since the Unix epoch (timestamps in status and metrics).
pub fn now_ms() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_millis() as u64)
        .unwrap_or(0)
}
