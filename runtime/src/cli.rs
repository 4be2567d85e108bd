//! The command-line flags every process that joins a run shares (actor and learner), so that
//! `--connect`, `--config` and `--set` mean the same everywhere.

use std::path::PathBuf;

/// How a process finds the run: the router to connect to and, optionally, a config file.
#[derive(Debug, Clone, clap::Args)]
pub struct JoinArgs {
    /// Router endpoint(s) of the coordinator.
    #[arg(long, default_value = "tcp/127.0.0.1:7447")]
    pub connect: Vec<String>,
    /// Run config (an actor without one takes the coordinator's).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Override a config key: --set section.key=value.
    #[arg(long = "set")]
    pub overrides: Vec<String>,
}
