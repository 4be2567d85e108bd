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

/// Whether the `n`-th occurrence of a repeated warning (bad frames, refused messages, waits
/// for room) is logged: the first `first`, each with its own detail, then every hundredth, so
/// that a flood from a peer says so without becoming a line per frame.
pub fn sampled(n: u64, first: u64) -> bool {
    n <= first || n.is_multiple_of(100)
}

#[cfg(test)]
mod tests {
    #[test]
    fn a_repeated_warning_logs_its_first_ones_then_every_hundredth() {
        let logged = |first| (1..=300).filter(|&n| super::sampled(n, first)).collect::<Vec<u64>>();
        assert_eq!(logged(1), [1, 100, 200, 300]);
        assert_eq!(logged(10), [1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 100, 200, 300]);
        assert_eq!(logged(0), [100, 200, 300]);
    }
}
