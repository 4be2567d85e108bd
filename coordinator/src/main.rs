//! `coordinator start CONFIG` runs a study stage by stage; `coordinator check CONFIG`
//! validates a config; `coordinator report RUN_DIR...` aggregates runs of several seeds;
//! `coordinator defaults` prints every config key with its default; `coordinator gen-certs
//! DIR` makes a secured run's certificates; `coordinator router`
//! runs a standalone router from a zenohd config. Parsing only: the work is the library's.

use anyhow::Result;
use clap::{Parser, Subcommand};
use proto::acl::Identity;
use runtime::shutdown::Shutdown;
use std::path::PathBuf;

#[derive(Parser)]
#[command(name = "coordinator", about = "crl coordinator: runs continual-RL studies of VLA policies")]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Start (or resume) a run: base evaluation, then train and evaluate task by task.
    Start(coordinator::options::StartOptions),
    /// A standalone Zenoh router from a zenohd config file (deploy/zenohd.json5), for hosts
    /// without zenohd: the coordinator, learner and actors all connect to it.
    Router {
        /// zenohd configuration (JSON5).
        #[arg(long, default_value = "deploy/zenohd.json5")]
        config: PathBuf,
        /// Listen here instead of the file's listen endpoints.
        #[arg(long)]
        listen: Option<String>,
        /// Listen on plain TCP beyond loopback all the same (a network only the run's
        /// machines reach); without it such a router refuses to start.
        #[arg(long)]
        insecure: bool,
    },
    /// Run a study's methods and variants × seeds one after another and write the Table-1 report.
    Study {
        /// Study file (TOML with a [study] section).
        study: PathBuf,
        /// Local actors per run.
        #[arg(long)]
        actors: Option<u32>,
        /// Router endpoint.
        #[arg(long)]
        listen: Option<String>,
        /// Directory of the study's runs and report (default runs/{study.name}).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Run only these rows (methods or variant names, comma-separated); the report has
        /// every row whose runs are complete.
        #[arg(long, value_delimiter = ',')]
        rows: Vec<String>,
        /// Run these seeds instead of the study file's (comma-separated; the report is over
        /// them): more seeds for a row whose claim cannot tell at three, e.g. `--rows seqft
        /// --seeds 0,1,2,3,4,5,6` runs seeds 3 to 6 beside the recorded 0 to 2.
        #[arg(long, value_delimiter = ',')]
        seeds: Vec<u64>,
        /// Every row once, first seed only, at a few episodes and states (the study's
        /// `miniature` overrides on top of the defaults), into runs/{study.name}-miniature:
        /// the check that a study file still runs.
        #[arg(long)]
        miniature: bool,
        /// Resolve every run's config (rows × seeds) and its suite's plan; run nothing.
        #[arg(long)]
        check: bool,
        /// Keep each finished run's record (its matrix, evaluations, config and analysis,
        /// not its weights) in DIR/{study.name}/, and restore a run from there instead of
        /// running it again: how a study resumes on another machine from a git checkout.
        #[arg(long, value_name = "DIR")]
        record: Option<PathBuf>,
    },
    /// The paper's analysis of a finished run: Fisher energy, effective rank and nuclear norm
    /// of ΔW (written to analysis.json and the run's report.md).
    Analyze {
        /// Run directory.
        run: PathBuf,
    },
    /// Render a recorded run's evaluation episodes as MP4 videos (`runs/X/videos/`), linked
    /// from its report.md (the run needs `actors.videos_per_eval` or `actors.record`).
    Videos {
        /// Run directory.
        run: PathBuf,
        /// Episodes per task and stage (initial states 0..N-1).
        #[arg(long, default_value_t = 1)]
        per_task: u32,
    },
    /// Write a run's recorded episodes (`runs/X/recordings/*.mcap`, or MCAP files of
    /// `actor rollout --record`) as a LeRobotDataset v3.0: Parquet frames, an MP4 per camera,
    /// the task instructions; readable by the `lerobot` package, usable as `suite.demos`.
    Export {
        /// Run directory, recordings directory or MCAP file(s).
        #[arg(required = true)]
        recordings: Vec<PathBuf>,
        /// The dataset directory to write (must not exist yet).
        #[arg(long)]
        lerobot: PathBuf,
        /// Only successful episodes (what demonstrations are).
        #[arg(long)]
        successful: bool,
    },
    /// Make a secured run's CA and certificates in DIR (what is there already is kept): the
    /// coordinator's (valid for each --host), the learner's, a watcher's (notebooks) and one per
    /// --actor. Copy ca.pem and actor-ID.pem/.key to the actor's machine.
    GenCerts {
        /// Directory for ca.pem/ca.key and {name}.pem/{name}.key (zenoh.certs).
        dir: PathBuf,
        /// A name or address actors dial to reach the coordinator (repeat for several).
        #[arg(long = "host")]
        hosts: Vec<String>,
        /// An actor id to make a certificate for (repeat for several).
        #[arg(long = "actor")]
        actors: Vec<String>,
    },
    /// A join token for another machine (`actor --connect tls/HOST:7447 --join TOKEN`),
    /// valid at once for a run that is going: it obtains a certificate from the run's CA.
    Token {
        /// The run's certificate directory (zenoh.certs).
        certs: PathBuf,
        /// actor or learner.
        #[arg(long, default_value = "actor")]
        kind: String,
        /// Joins it may make.
        #[arg(long, default_value_t = 1)]
        uses: u32,
        /// Hours it stays valid.
        #[arg(long, default_value_t = 24)]
        ttl_hours: u64,
        /// The endpoint the machine dials, for the printed command.
        #[arg(long, default_value = "tls/HOST:7447")]
        connect: String,
    },
    /// End an actor's access to a running run (`join-3`: its leases and results are refused
    /// from now on, its leases go back to the queue), or a token's (its id: no more joins).
    Revoke {
        /// The run's certificate directory (zenoh.certs).
        certs: PathBuf,
        /// An actor id or a token id.
        who: String,
    },
    /// Validate a config (keys, suite, tasks) without running anything.
    Check {
        config: PathBuf,
        #[arg(long = "set")]
        overrides: Vec<String>,
    },
    /// Print every config key with its default value (TOML; --json for the JSON the Python
    /// side receives).
    Defaults {
        #[arg(long)]
        json: bool,
    },
    /// docs/claims.md: the paper's findings against the runs of configs/study/paper-*.toml
    /// (claim, the paper's figure, crl's with mean ± s.e., holds or cannot tell).
    Claims {
        /// Where the studies' runs are ({study}/{run}/): the records `make paper` keeps in
        /// results/ (committed), or runs/ for runs not recorded.
        #[arg(long, default_value = "results")]
        runs: PathBuf,
        /// The markdown file to write.
        #[arg(long, default_value = "docs/claims.md")]
        out: PathBuf,
    },
    /// Aggregate runs (several seeds, several methods) into one table and plots.
    Report {
        /// Run directories.
        #[arg(required = true)]
        runs: Vec<PathBuf>,
        /// Where to write report.md and plots (default: print the table only).
        #[arg(long)]
        out: Option<PathBuf>,
    },
}

#[tokio::main]
async fn main() -> Result<()> {
    runtime::logging::init();
    match Cli::parse().cmd {
        Cmd::GenCerts { dir, hosts, actors } => {
            for a in &actors {
                proto::keys::validate_chunk("actor id", a).map_err(anyhow::Error::msg)?;
            }
            let mut who = vec![Identity::Coordinator, Identity::Learner, Identity::Watcher];
            who.extend(actors.into_iter().map(Identity::Actor));
            let made = runtime::certs::ensure(&dir, &who, &hosts)?;
            let kept: Vec<String> = who.iter().filter(|w| !made.contains(w)).map(Identity::cn).collect();
            println!(
                "{}: made {}{}",
                dir.display(),
                if made.is_empty() {
                    "nothing".into()
                } else {
                    made.iter().map(Identity::cn).collect::<Vec<_>>().join(", ")
                },
                if kept.is_empty() { String::new() } else { format!("; kept {}", kept.join(", ")) }
            );
        }
        Cmd::Token { certs, kind, uses, ttl_hours, connect } => {
            let kind = match kind.as_str() {
                "actor" => proto::join::TokenKind::Actor,
                "learner" => proto::join::TokenKind::Learner,
                k => anyhow::bail!("--kind {k}: a token is for an actor or a learner"),
            };
            let ttl = std::time::Duration::from_secs(ttl_hours * 3600);
            println!("{}", coordinator::tokens::mint_command(&certs, kind, uses, ttl, &connect)?);
        }
        Cmd::Revoke { certs, who } => {
            coordinator::tokens::JoinBook::update(&certs, |book| {
                if !book.revoke(&who) {
                    anyhow::bail!(
                        "{}: no actor or token {who:?} (actors that joined: {:?})",
                        certs.display(),
                        book.issued.keys().collect::<Vec<_>>()
                    );
                }
                Ok(())
            })?;
            println!("revoked {who}");
        }
        Cmd::Router { config, listen, insecure } => {
            runtime::net::router(&config, listen, insecure, &Shutdown::on_signals()).await?
        }
        Cmd::Start(o) => {
            coordinator::run::start(o, Shutdown::on_signals()).await?;
        }
        Cmd::Study { study, actors, listen, out, rows, seeds, miniature, check, record } => {
            let o = coordinator::study::StudyOptions { rows, actors, listen, out, miniature, check, record, seeds };
            coordinator::study::run(&study, o, Shutdown::on_signals()).await?;
        }
        Cmd::Analyze { run } => coordinator::report::python_module("crl.analysis", &[run])?,
        Cmd::Videos { run, per_task } => coordinator::report::videos(&run, per_task)?,
        Cmd::Export { recordings, lerobot, successful } => {
            let mut args: Vec<PathBuf> = vec!["export".into(), "--out".into(), lerobot];
            if successful {
                args.push("--successful".into());
            }
            args.extend(recordings);
            coordinator::report::python_module("crl.lerobot", &args)?
        }
        Cmd::Check { config, overrides } => println!("{}", coordinator::run::check_summary(&config, &overrides)?),
        Cmd::Defaults { json } => {
            let d = proto::config::RunConfig::default();
            println!("{}", if json { d.to_json() } else { d.to_toml() });
        }
        Cmd::Claims { runs, out } => {
            std::fs::write(&out, coordinator::claims::markdown(&runs)?)?;
            println!("wrote {}", out.display());
        }
        Cmd::Report { runs, out } => println!("{}", coordinator::report::aggregate_report(&runs, out.as_deref())?),
    }
    Ok(())
}
