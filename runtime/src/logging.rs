//! Tracing for every process: `RUST_LOG` is respected (default `info`), one line per event.

/// Installs the global subscriber. Logs go to stderr so that stdout stays for results
/// (`--json` outputs, the progress line).
pub fn init() {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info,zenoh=warn,zenoh_transport=warn"));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_target(false)
        .try_init();
}
