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
    /// Endpoint this process listens on for its peers (default: a free port on the interface
    /// that faces the router; `tcp/0.0.0.0:0` lets other hosts reach it directly).
    #[arg(long)]
    pub listen: Option<String>,
    /// Threads for torch, OpenMP and BLAS (default: $OMP_NUM_THREADS, else one per CPU this
    /// process may run on; the coordinator gives its local children their share).
    #[arg(long)]
    pub threads: Option<usize>,
    /// A secured run's certificates (`coordinator gen-certs`): the run's ca.pem and this
    /// process's own pair; the link is mutual TLS to a `tls/` endpoint.
    #[arg(long)]
    pub certs: Option<PathBuf>,
    /// A join token (`coordinator start` prints one, `coordinator token` makes more): this
    /// machine makes its own key, gets its certificate from the run's CA and joins over TLS.
    /// $CRL_JOIN_TOKEN keeps it out of the process list.
    #[arg(long, env = "CRL_JOIN_TOKEN", hide_env_values = true, conflicts_with = "certs")]
    pub join: Option<String>,
    /// Without --certs: connect to, or listen for, other hosts over plain TCP all the same
    /// (on a network only the run's machines reach). Off, a plain process stays on loopback.
    #[arg(long)]
    pub insecure: bool,
    /// Let a run config taken from the network (no --config) choose code this process
    /// imports: a venv (actors.python), a policy.entry outside crl, a suite by entry point.
    /// Off, only the code of this checkout runs.
    #[arg(long)]
    pub trust_run_code: bool,
}

/// What a joining service keeps of [`JoinArgs`] once its flags are read (a join token spent
/// into `certs`, the thread count applied): how it reaches the run and which config it serves.
/// The actor's and the learner's options both hold one.
#[derive(Debug, Clone, Default)]
pub struct Joining {
    /// Router endpoints.
    pub connect: Vec<String>,
    /// Endpoint to listen on for peers (None: [`crate::net::NetOptions::peer`]'s choice).
    pub listen: Option<String>,
    /// Run config file; None: take the coordinator's.
    pub config: Option<PathBuf>,
    /// `--set` overrides applied to that file.
    pub overrides: Vec<String>,
    /// A secured run's certificates.
    pub certs: Option<PathBuf>,
    /// Plain TCP beyond this host allowed (`--insecure`).
    pub insecure: bool,
    /// A config from the network may choose the code this process imports (`--trust-run-code`).
    pub trust_run_code: bool,
}

impl Joining {
    /// The Zenoh session options of `who` joining this way.
    pub fn net_options(&self, scouting: bool, who: &proto::acl::Identity) -> anyhow::Result<crate::net::NetOptions> {
        crate::net::joining(
            self.connect.clone(),
            self.listen.clone(),
            scouting,
            self.certs.as_deref(),
            who,
            self.insecure,
        )
    }
}

impl JoinArgs {
    /// The [`Joining`] of these flags, with `certs` the certificates they came to (the
    /// directory given, or the one a join token was spent into).
    pub fn joining(self, certs: Option<PathBuf>) -> Joining {
        Joining {
            connect: self.connect,
            listen: self.listen,
            config: self.config,
            overrides: self.overrides,
            certs,
            insecure: self.insecure,
            trust_run_code: self.trust_run_code,
        }
    }

    /// The run config of `path` (else `--config`) with the `--set` overrides, or the defaults
    /// when neither names a file (`learner pretrain`).
    pub fn config_or_default(&self, path: Option<PathBuf>) -> anyhow::Result<proto::config::RunConfig> {
        Ok(match path.or_else(|| self.config.clone()) {
            Some(p) => proto::config::RunConfig::load(&p, &self.overrides)?,
            None => proto::config::RunConfig::default(),
        })
    }
}
