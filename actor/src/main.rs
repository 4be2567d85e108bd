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
    /// Actor processes on this host (default: one per CPU this actor may run on that no
    /// other actor of the host holds, at most the cgroup's CPU quota; each pinned to its own
    /// share and supervised). A secured actor is one process: its certificate names one actor.
    #[arg(long)]
    processes: Option<usize>,
    /// The CPUs the actor processes share (default: every CPU this process may run on).
    #[arg(long, value_parser = parse_cpus)]
    cpus: Option<CpuList>,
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

/// A `--cpus` list ("0-3,6"): one value of its own, so that clap does not read it as many.
#[derive(Debug, Clone)]
struct CpuList(Vec<usize>);

fn parse_cpus(s: &str) -> Result<CpuList, String> {
    runtime::cores::parse_cpus(s).map(CpuList)
}

/// The shares of this host that `actor --connect` fills with actor processes (empty: this
/// process is the one actor). With `--join`, each process gets a certificate of its own from
/// the token (one use each); with `--certs`, the directory's certificate names one actor.
fn host_layout(cli: &Cli) -> Result<Vec<runtime::cores::Share>> {
    if cli.join.certs.is_some() && cli.join.join.is_none() {
        if cli.processes.is_some_and(|n| n > 1) {
            anyhow::bail!("--processes {} with --certs: a certificate names one actor; join with a token (`--join TOKEN`, `coordinator token --uses N` makes one for N processes) to fill the host", cli.processes.unwrap_or(0));
        }
        return Ok(vec![]);
    }
    let available = runtime::cores::available();
    let cpus = match cli.cpus.as_ref().map(|c| &c.0) {
        Some(c) => {
            if let Some(bad) = c.iter().find(|c| !available.contains(c)) {
                anyhow::bail!(
                    "--cpus: CPU {bad} is not one this process may run on ({})",
                    runtime::cores::format_cpus(&available)
                );
            }
            c.clone()
        }
        None => {
            let free = actor::fleet::free_cpus(&available, &runtime::cores::claims_dir());
            if free.is_empty() {
                available
            } else {
                free
            }
        }
    };
    let quota = std::fs::read_to_string("/sys/fs/cgroup/cpu.max").ok().and_then(|t| runtime::cores::quota_cpus(&t));
    // --threads or OMP_NUM_THREADS without --processes: the user sized this one process.
    let told = cli.join.threads.is_some() || std::env::var("OMP_NUM_THREADS").is_ok_and(|v| !v.trim().is_empty());
    if cli.processes.is_none() && told {
        return Ok(vec![]);
    }
    Ok(actor::fleet::layout(&cpus, cli.processes, quota))
}

fn hostname() -> String {
    runtime::net::hostname().unwrap_or_else(|| "host".into())
}

#[tokio::main]
async fn main() -> Result<()> {
    runtime::logging::init();
    let cli = Cli::parse();
    if cli.cmd.is_none() {
        let shares = host_layout(&cli)?;
        if !shares.is_empty() {
            runtime::cores::set_threads(Some(1));
            // What would stop every member at its start stops here, once, with its reason.
            let id = if let Some(token) = &cli.join.join {
                proto::join::JoinToken::parse(token).map_err(anyhow::Error::msg)?;
                runtime::join::bootstrap_address(cli.join.connect.first().map_or("", |c| c.as_str()))?;
                // Each member's certificate slot on this machine (its id is its certificate's),
                // the same across restarts, so that a restarted member spends no new use.
                "member".to_string()
            } else {
                let id = cli.id.clone().unwrap_or_else(|| format!("{}-{}", hostname(), std::process::id()));
                proto::keys::validate_chunk("actor id", &id).map_err(anyhow::Error::msg)?;
                let who = proto::acl::Identity::Actor(id.clone());
                runtime::net::joining(
                    cli.join.connect.clone(),
                    cli.join.listen.clone(),
                    false,
                    None,
                    &who,
                    cli.join.insecure,
                )?;
                id
            };
            return actor::fleet::run(&id, shares, runtime::shutdown::Shutdown::on_signals()).await;
        }
        if let Some(CpuList(cpus)) = &cli.cpus {
            runtime::cores::pin(cpus)?;
        }
    }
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
            let catalogue = tokio::task::block_in_place(|| actor::engine::suites_json(&include))?;
            println!("{}", actor::engine::describe_suites(&catalogue, json, full));
            Ok(())
        }
        None => {
            // A secured run's actor is who its certificate says (a token's: the id it was given).
            let (certs, id) = match (&cli.join.join, &cli.join.certs) {
                (Some(token), _) => match runtime::join::join(token, &cli.join.connect, cli.id.as_deref()).await {
                    Ok((dir, proto::acl::Identity::Actor(id))) => (Some(dir), id),
                    Ok((_, who)) => anyhow::bail!("the token gave a certificate for {}, not an actor", who.cn()),
                    Err(e) if e.is::<runtime::join::Refused>() => {
                        tracing::error!("{e:#}");
                        std::process::exit(actor::fleet::NO_CERTIFICATE);
                    }
                    Err(e) => return Err(e),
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_command_line_takes_a_cpu_list_and_a_process_count() {
        let cli =
            Cli::try_parse_from(["actor", "--connect", "tcp/127.0.0.1:7447", "--cpus", "0-2,5", "--processes", "2"])
                .expect("a valid command line");
        assert_eq!(cli.cpus.map(|c| c.0), Some(vec![0, 1, 2, 5]));
        assert_eq!(cli.processes, Some(2));
        let bad = Cli::try_parse_from(["actor", "--cpus", "2-1"]).err().expect("a reversed range is refused");
        assert!(bad.to_string().contains("--cpus"), "{bad}");
    }
}
