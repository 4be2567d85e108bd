//! `coordinator start CONFIG` runs a study stage by stage; `coordinator check CONFIG`
//! validates a config; `coordinator report RUN_DIR...` aggregates runs of several seeds.

use anyhow::Result;
use clap::{Parser, Subcommand};
use std::path::PathBuf;

#[derive(Parser)]
#[command(name = "coordinator", about = "crl coordinator: runs continual-RL studies of VLA policies")]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Run a study: base evaluation, then train and evaluate task by task.
    Start {
        /// Run config (TOML). Not needed with --resume.
        config: Option<PathBuf>,
        /// Local actors to spawn (default: one per core; 0 = only remote actors).
        #[arg(long)]
        actors: Option<u32>,
        /// Simulator instances per local actor.
        #[arg(long)]
        envs_per_actor: Option<u32>,
        /// Router endpoint (tcp/0.0.0.0:7447 serves other machines).
        #[arg(long)]
        listen: Option<String>,
        /// Run directory (default runs/{run.name}).
        #[arg(long)]
        run_dir: Option<PathBuf>,
        /// Seed (run.seed).
        #[arg(long)]
        seed: Option<u64>,
        /// Override a config key: --set section.key=value.
        #[arg(long = "set")]
        overrides: Vec<String>,
        /// Continue the run in this directory from its last completed stage.
        #[arg(long)]
        resume: Option<PathBuf>,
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
    },
    /// The paper's analysis of a finished run: Fisher energy, effective rank and nuclear norm
    /// of ΔW (written to analysis.json and the run's report.md).
    Analyze {
        /// Run directory.
        run: PathBuf,
    },
    /// Validate a config (keys, suite, tasks) without running anything.
    Check {
        config: PathBuf,
        #[arg(long = "set")]
        overrides: Vec<String>,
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
        Cmd::Start { config, actors, envs_per_actor, listen, run_dir, seed, overrides, resume } => {
            coordinator::run::start(coordinator::run::StartOptions { config, overrides, actors, envs_per_actor, listen, run_dir, seed, resume }).await?;
        }
        Cmd::Study { study, actors, listen, out } => {
            coordinator::study::run(&study, actors, listen, out).await?;
        }
        Cmd::Analyze { run } => coordinator::report::python_module("crl.analysis", &[run])?,
        Cmd::Check { config, overrides } => {
            let (cfg, plan) = coordinator::run::check(&config, &overrides)?;
            println!(
                "{}: ok — run {:?}, suite {:?}, method {:?}; train {:?}; held-out {:?}",
                config.display(), cfg.run.name, cfg.suite.name, cfg.run.method, plan.train, plan.held_out
            );
        }
        Cmd::Report { runs, out } => {
            let rows = coordinator::report::aggregate(&runs)?;
            let table = coordinator::report::table(&rows);
            println!("{table}");
            if let Some(out) = out {
                std::fs::create_dir_all(out.join("plots"))?;
                std::fs::write(out.join("report.md"), format!("# crl study\n\nMean ± standard error over seeds (success, %).\n\n{table}\n![success matrices](plots/success_matrix.png)\n\n![retention](plots/retention.png)\n"))?;
                coordinator::report::plots(&runs, Some(&out))?;
                println!("report: {}", out.join("report.md").display());
            }
        }
    }
    Ok(())
}
