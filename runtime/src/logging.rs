//! Tracing for every process: `RUST_LOG` is respected (default `info`), one line per event.

/// Installs the global subscriber. Logs go to stderr so that stdout stays for results
/// (`--json` outputs, the progress line).
pub fn init() {
    // Zenoh's router warns "Query not found!" for a reply that arrives after its query's
    // deadline (a learner answering a Ping after a long update): the asker has already
    // handled the missing answer, so only that module's errors are shown.
    let filter = tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| {
        tracing_subscriber::EnvFilter::new(
            "info,zenoh=warn,zenoh_transport=warn,zenoh::net::routing::dispatcher::queries=error",
        )
    });
    let _ =
        tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr).with_target(false).try_init();
}
