//! `crl-bench`: benchmarks of crl's own paths against a baseline run in the same command,
//! kept out of the production binaries and libraries: `crl-bench leases` (the coordinator's
//! lease path), `crl-bench update` (the learner's GRPO update), `crl-bench broadcast` (an
//! adapter version to N actors). Each prints one JSON object; `make bench` gathers them into
//! benches/RESULTS.md.

mod broadcast;
mod leases;
mod update;

use anyhow::Result;
use clap::{Parser, Subcommand};
use std::path::PathBuf;

#[derive(Parser)]
#[command(name = "crl-bench", about = "crl's benchmarks: each against a baseline in the same command")]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// The coordinator's leases/s with many simulated actors against a bare queryable.
    Leases {
        /// Simulated actors.
        #[arg(long, default_value_t = 1000)]
        actors: usize,
        /// Work items to lease and complete.
        #[arg(long, default_value_t = 20000)]
        items: u64,
        /// Client sessions the actors share.
        #[arg(long, default_value_t = 10)]
        sessions: usize,
    },
    /// GRPO update samples/s of the learner's path against a plain PyTorch loop.
    Update {
        /// Run config (its policy and GRPO settings; default: the defaults).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Override a config key: --set section.key=value.
        #[arg(long = "set")]
        overrides: Vec<String>,
        /// Groups per update.
        #[arg(long, default_value_t = 4)]
        groups: u32,
        /// Steps per synthetic episode.
        #[arg(long, default_value_t = 30)]
        steps: u32,
        #[arg(long, default_value_t = 5)]
        repeats: u32,
        /// Threads for torch, OpenMP and BLAS (default: one per CPU this process may run on).
        #[arg(long)]
        threads: Option<usize>,
    },
    /// An adapter version to N actor sessions on one host against a bare Zenoh put of the
    /// same bytes (p50/p99 per size).
    Broadcast {
        /// Actor sessions receiving every version.
        #[arg(long, default_value_t = 8)]
        receivers: usize,
        /// Adapter sizes in MB.
        #[arg(long, value_delimiter = ',', default_value = "0.1,10,200")]
        sizes_mb: Vec<f64>,
        /// Repeats per size and path (a third of them, at least 5, from 100 MB up).
        #[arg(long, default_value_t = 30)]
        repeats: usize,
        /// The router's port on loopback.
        #[arg(long, default_value_t = 7461)]
        port: u16,
    },
}

#[tokio::main]
async fn main() -> Result<()> {
    runtime::logging::init();
    match Cli::parse().cmd {
        Cmd::Leases { actors, items, sessions } => println!("{}", leases::run(actors, items, sessions).await?),
        Cmd::Update { config, overrides, groups, steps, repeats, threads } => {
            runtime::cores::set_threads(threads);
            let cfg = match config {
                Some(p) => proto::config::RunConfig::load(&p, &overrides)?,
                None => proto::config::RunConfig::default(),
            };
            runtime::python::init(&runtime::venv::resolve(Some(cfg.actors.python.as_str())))?;
            let dir = std::env::temp_dir().join(format!("crl-bench-{}", std::process::id()));
            tokio::task::block_in_place(|| update::run(&cfg, &dir.to_string_lossy(), groups, steps, repeats))?;
        }
        Cmd::Broadcast { receivers, sizes_mb, repeats, port } => {
            println!("{}", broadcast::run(receivers, &sizes_mb, repeats, port).await?)
        }
    }
    Ok(())
}
