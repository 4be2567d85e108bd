//! `actor`: join a run (`actor --connect tcp/HOST:7447`), or try a suite locally
//! (`actor rollout`, `actor suites`). Parsing only: the work is the library's.

use anyhow::Result;
use clap::{Parser, Subcommand};
use std::path::PathBuf;

#[derive(Parser)]
#[command(name = "actor", about = "crl actor: runs simulators and the policy, publishes trajectories")]
struct Cli {
    #[command(flatten)]
    join: runtime::cli::JoinArgs,
    /// Actor id (default: hostname-pid).
    #[arg(long)]
    id: Option<String>,
    /// Simulator instances in this actor (K).
    #[arg(long)]
    envs: Option<u32>,
    /// Venv whose interpreter to embed (default: the config's, else the project's .venv).
    #[arg(long)]
    python: Option<String>,
    /// Directory for MCAP recordings (when the config has actors.record = true).
    #[arg(long)]
    record_dir: Option<PathBuf>,
    /// After a run finishes, wait for the coordinator's next run (a study's runs) instead of
    /// exiting; stop with Ctrl-C. Needs the coordinator's config (no --config).
    #[arg(long)]
    follow: bool,
    #[command(subcommand)]
    cmd: Option<Cmd>,
}

#[derive(Subcommand)]
enum Cmd {
    /// Run episodes of one task locally and print the success rate and steps per second.
    Rollout {
        #[arg(long, default_value = "tabletop")]
        suite: String,
        #[arg(long)]
        task: String,
        /// expert, random or model (the base policy of --config).
        #[arg(long, default_value = "expert")]
        policy: String,
        #[arg(long, default_value_t = 10)]
        episodes: u32,
        #[arg(long, default_value_t = 8)]
        envs: u32,
        #[arg(long, default_value_t = 64)]
        image_size: u32,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Sample actions (model policy) instead of acting greedily.
        #[arg(long)]
        sample: bool,
        /// Keep the episodes in this MCAP file.
        #[arg(long)]
        record: Option<PathBuf>,
        /// Print one JSON object.
        #[arg(long)]
        json: bool,
    },
    /// List the suites with their training and held-out tasks.
    Suites {
        #[arg(long)]
        json: bool,
        /// With --json: include each task's instruction, initial states and horizon.
        #[arg(long)]
        full: bool,
        /// Also describe this suite, named by entry point (module:function).
        #[arg(long)]
        include: Vec<String>,
    },
}

fn hostname() -> String {
    runtime::net::hostname().unwrap_or_else(|| "host".into())
}

#[tokio::main]
async fn main() -> Result<()> {
    runtime::logging::init();
    let cli = Cli::parse();
    // Held until the process exits: the CPU of this host that is this actor's.
    let _cpu = runtime::cores::share_host(cli.join.threads);
    match cli.cmd {
        Some(Cmd::Rollout { suite, task, policy, episodes, envs, image_size, seed, sample, record, json }) => {
            let o = actor::rollout::RolloutOptions {
                suite,
                task,
                policy,
                episodes,
                envs,
                image_size,
                config: cli.join.config,
                record,
                sample,
                seed,
                python: cli.python,
            };
            let r = tokio::task::block_in_place(|| actor::rollout::rollout(&o))?;
            if json {
                println!("{}", serde_json::to_string(&r)?);
            } else {
                println!(
                    "{}/{} policy={} episodes={} success_rate={:.3} steps_per_s={:.1} errors={}",
                    r.suite, r.task, r.policy, r.episodes, r.success_rate, r.steps_per_s, r.errors
                );
            }
            Ok(())
        }
        Some(Cmd::Suites { json, full, include }) => {
            runtime::python::init(&runtime::venv::resolve(cli.python.as_deref()))?;
            let catalogue = tokio::task::block_in_place(|| actor::host::suites_json(&include))?;
            println!("{}", actor::host::describe_suites(&catalogue, json, full));
            Ok(())
        }
        None => {
            // A secured run's actor is who its certificate says (a token's: the id it was given).
            let (certs, id) = match (&cli.join.join, &cli.join.certs) {
                (Some(token), _) => match runtime::join::join(token, &cli.join.connect).await? {
                    (dir, proto::acl::Identity::Actor(id)) => (Some(dir), id),
                    (_, who) => anyhow::bail!("the token gave a certificate for {}, not an actor", who.cn()),
                },
                (None, Some(dir)) => (Some(dir.clone()), runtime::certs::actor_of(dir, cli.id.as_deref())?),
                (None, None) => (None, cli.id.unwrap_or_else(|| format!("{}-{}", hostname(), std::process::id()))),
            };
            proto::keys::validate_chunk("actor id", &id).map_err(anyhow::Error::msg)?;
            let opts = actor::worker::WorkerOptions {
                join: cli.join.joining(certs),
                id,
                envs: cli.envs,
                python: cli.python,
                record_dir: cli.record_dir,
                follow: cli.follow,
            };
            actor::worker::run(opts, runtime::shutdown::Shutdown::on_signals()).await
        }
    }
}
