//! `learner`: started by the coordinator to train, or on a host of its own with `learner
//! --connect tcp/HOST:7447` (config, incarnation and checkpoint from the coordinator);
//! `learner pretrain` builds the base checkpoint from scripted-expert demonstrations.
//! Parsing only: the work is the library's.

use anyhow::Result;
use clap::{Parser, Subcommand};
use std::path::PathBuf;

#[derive(Parser)]
#[command(name = "learner", about = "crl learner: GRPO updates of LoRA adapters, published over Zenoh")]
struct Cli {
    #[command(flatten)]
    join: runtime::cli::JoinArgs,
    /// Run directory (default: runs/learner; joined with --connect alone: CACHE/runs/RUN).
    #[arg(long)]
    run_dir: Option<PathBuf>,
    /// Learner id.
    #[arg(long, default_value = "learner")]
    id: String,
    /// Resume from a checkpoint directory (runs/X/learner/stage-K or runs/X/learner/last).
    #[arg(long)]
    from_checkpoint: Option<PathBuf>,
    /// The run's incarnation (the coordinator passes it; raised at every start, resume and
    /// learner restart).
    #[arg(long, default_value_t = 1)]
    epoch: u64,
    #[command(subcommand)]
    cmd: Option<Cmd>,
}

#[derive(Subcommand)]
enum Cmd {
    /// Behaviour-clone the base policy on scripted-expert demonstrations (cached: built only when missing).
    Pretrain {
        /// Run config whose suite and policy to pretrain.
        #[arg(long)]
        config: Option<PathBuf>,
        /// Also write `{"base": PATH}` (the checkpoint's path; empty for a policy that brings
        /// its own weights) to this file.
        #[arg(long)]
        manifest: Option<PathBuf>,
    },
}

#[tokio::main]
async fn main() -> Result<()> {
    runtime::logging::init();
    let cli = Cli::parse();
    runtime::cores::set_threads(cli.join.threads);
    match cli.cmd {
        Some(Cmd::Pretrain { config, manifest }) => {
            let cfg = cli.join.config_or_default(config)?;
            runtime::python::init(&runtime::venv::resolve(Some(cfg.actors.python.as_str())))?;
            let path = tokio::task::block_in_place(|| learner::trainer::pretrain(&cfg.to_json()))?;
            if let Some(m) = manifest {
                runtime::files::write_atomic(&m, serde_json::json!({ "base": path }).to_string().as_bytes())?;
            }
            println!("{path}");
            Ok(())
        }
        None => {
            // The coordinator hands its own learner the lease key in the environment.
            let lease_key = std::env::var(proto::msg::LeaseKey::ENV)
                .ok()
                .map(|k| proto::msg::LeaseKey::from_hex(&k))
                .transpose()
                .map_err(anyhow::Error::msg)?;
            let certs = match &cli.join.join {
                Some(token) => match runtime::join::join(token, &cli.join.connect, None).await? {
                    (dir, proto::acl::Identity::Learner) => Some(dir),
                    (_, who) => anyhow::bail!("the token gave a certificate for {}, not the learner", who.cn()),
                },
                None => cli.join.certs.clone(),
            };
            let o = learner::service::LearnerOptions {
                join: cli.join.joining(certs),
                run_dir: cli.run_dir,
                id: cli.id,
                from_checkpoint: cli.from_checkpoint,
                epoch: cli.epoch,
                lease_key,
            };
            learner::service::run(o, runtime::shutdown::Shutdown::on_signals()).await
        }
    }
}
