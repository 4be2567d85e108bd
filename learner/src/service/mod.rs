//! The learner process on the fabric.
//!
//! One thread owns the Python trainer and does everything in order: it takes trajectories
//! (from the subscriber) and commands (from `learner/control/{epoch}`) off one queue, so that
//! a stage never ends in the middle of an update. Adapters go out on `adapter`; the newest is
//! also served on `adapter/latest` for actors that join late. A stage's adapter and
//! checkpoint files are served as artefacts, so that a coordinator on another host fetches
//! them; a learner of its own host joins through [`crate::join`].

mod commands;
mod intake;
mod updates;

use crate::groups::{Counts, Groups, Offer};
use crate::inbox;
use crate::trainer::{Batch, Trainer};
use anyhow::{anyhow, bail, Context, Result};
use proto::config::RunConfig;
use proto::keys::{Keys, ROLE_LEARNER};
use proto::msg::*;
use proto::{decode, encode, FrameError};
use runtime::net::IntoAnyhow;
use runtime::shutdown::{Shutdown, Tasks};
use runtime::{alive, artefact};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::io::Write;
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use zenoh::bytes::ZBytes;
use zenoh::Wait;

/// How the learner was started.
#[derive(Debug, Clone)]
pub struct LearnerOptions {
    /// How it reaches the run and which config it serves (None: a learner of its own host,
    /// which takes the coordinator's config and is assigned its incarnation and checkpoint,
    /// [`crate::join`]).
    pub join: runtime::cli::Joining,
    /// The run directory (adapters, checkpoints, logs); None: `runs/learner`, or for a
    /// learner of its own host `{cache}/runs/{run}`.
    pub run_dir: Option<PathBuf>,
    /// Learner id.
    pub id: String,
    /// Resume from this checkpoint (`learner/stage-{k}` or `learner/last`).
    pub from_checkpoint: Option<PathBuf>,
    /// The run's incarnation, from the coordinator: adapters carry it, and trajectories of
    /// another are refused.
    pub epoch: Epoch,
    /// The coordinator's lease key (a local learner's comes in [`LeaseKey::ENV`], a learner
    /// of its own host's with its assignment): a trajectory must carry the tag of a lease of
    /// its work item to its sender. None: not checked (said at start).
    pub lease_key: Option<LeaseKey>,
}

/// What survives a restart, beside the Python checkpoint.
#[derive(Debug, Default, Serialize, Deserialize)]
struct LearnerState {
    version: u64,
    stage: u32,
    counts: Counts,
    /// Episode ids accepted so far.
    #[serde(default)]
    accepted: crate::groups::IdRanges,
}

/// What arrives at the trainer thread, in order: a trajectory frame from an actor's key, a
/// coordinator's command with its reply channel, or the revoked actors.
enum Inbound {
    /// A frame put on `traj/{sender}`.
    Frame {
        sender: String,
        bytes: Vec<u8>,
    },
    /// The actors whose access the coordinator revoked (a secured run's `revoked` key).
    Revoked(Vec<u8>),
    Command(LearnerCommand, tokio::sync::oneshot::Sender<LearnerReply>),
}

/// Runs the learner until the coordinator says Shutdown or `shutdown` is raised.
pub async fn run(mut o: LearnerOptions, shutdown: Shutdown) -> Result<()> {
    let local = o.join.config.as_ref().map(|p| RunConfig::load(p, &o.join.overrides)).transpose()?;
    if let Some(c) = &local {
        c.zenoh.apply_frame_limit();
    }
    let scouting = local.as_ref().is_some_and(|c| c.zenoh.multicast_scouting);
    let net_opts = o.join.net_options(scouting, &proto::acl::Identity::Learner)?;
    let session = tokio::select! {
        s = runtime::net::open(&net_opts) => s?,
        _ = shutdown.wait() => return Ok(()),
    };
    let remote = local.is_none();
    let mut cfg = match local {
        Some(cfg) => cfg,
        None => {
            if !o.join.overrides.is_empty() {
                bail!("--set needs --config: a learner that joins with --connect alone takes the coordinator's config as it is");
            }
            match runtime::net::fetch_config(&session, &shutdown, &[]).await? {
                Some(cfg) => {
                    runtime::net::admit_code(&cfg, "learner", o.join.trust_run_code, false)?;
                    cfg
                }
                None => return Ok(()),
            }
        }
    };
    let keys = Keys::new(&cfg.run.name);
    if remote {
        // A config from the coordinator arrives after the session opened: its limit applies now.
        cfg.zenoh.apply_frame_limit();
    }
    let run_dir = o.run_dir.clone().unwrap_or_else(|| {
        if remote {
            artefact::cache_dir().join("runs").join(&cfg.run.name)
        } else {
            PathBuf::from("runs").join("learner")
        }
    });
    // The base first (it may be large): the turn taken next is watched for a sign of life.
    artefact::localise_base(&session, &keys, &mut cfg).await?;
    if remote {
        match crate::join::join(&session, &keys, &run_dir, &shutdown).await? {
            Some(a) => {
                (o.epoch, o.id, o.from_checkpoint, o.lease_key) = (a.epoch, a.id, a.from_checkpoint, Some(a.lease_key))
            }
            None => return Ok(()),
        }
    }
    let (tx, rx) = inbox::bounded::<Inbound>(
        inbox::capacity(cfg.grpo.group_size, cfg.grpo.groups_per_update),
        (cfg.learner.inbox_mb as usize) << 20,
    );
    let mut tasks = Tasks::new();

    // Zenoh's queue ahead of the inbox is kept short: its bytes are not counted.
    let sub = session
        .declare_subscriber(keys.traj_all())
        .with(zenoh::handlers::FifoChannel::new(inbox::ZENOH_QUEUE))
        .await
        .anyhow()?;
    let t = tx.clone();
    tasks.spawn("traj", async move {
        while let Ok(s) = sub.recv_async().await {
            let bytes = s.payload().to_bytes().into_owned();
            let n = bytes.len();
            if !t.put(Inbound::Frame { sender: Keys::last_chunk(s.key_expr().as_str()).to_string(), bytes }, n) {
                break;
            }
        }
    });
    if cfg.zenoh.security == proto::config::Security::Tls {
        // Only the coordinator may put here (the router's access control grants no one else).
        let revoked = session.declare_subscriber(keys.revoked()).await.anyhow()?;
        let t = tx.clone();
        tasks.spawn("revoked", async move {
            while let Ok(s) = revoked.recv_async().await {
                let bytes = s.payload().to_bytes().into_owned();
                let n = bytes.len();
                if !t.put(Inbound::Revoked(bytes), n) {
                    break;
                }
            }
        });
    }
    let control = session.declare_queryable(keys.learner_control(o.epoch)).await.anyhow()?;
    let t = tx.clone();
    tasks.spawn("learner/control", async move {
        while let Ok(q) = control.recv_async().await {
            let reply = match q.payload().map(|p| decode::<LearnerCommand>(&p.to_bytes())) {
                Some(Ok(cmd)) => {
                    let (rtx, rrx) = tokio::sync::oneshot::channel();
                    if !t.put(Inbound::Command(cmd, rtx), 0) {
                        break;
                    }
                    rrx.await.unwrap_or(LearnerReply::Stopping)
                }
                Some(Err(e)) => LearnerReply::Error { reason: format!("bad command frame: {e}") },
                None => LearnerReply::Error { reason: "empty command".into() },
            };
            let _ = q.reply(q.key_expr().clone(), encode(&reply)).await;
        }
    });
    let latest: Arc<Mutex<BTreeMap<String, ZBytes>>> = Arc::default();
    let latest_q = session.declare_queryable(keys.adapter_latest()).await.anyhow()?;
    let l = latest.clone();
    tasks.spawn("adapter/latest", async move {
        while let Ok(q) = latest_q.recv_async().await {
            // One reply per adapter slot (DWE has one per task), the current slot last.
            let all: Vec<ZBytes> = l.lock().unwrap().values().cloned().collect();
            for b in all {
                let _ = q.reply(q.key_expr().clone(), b).await;
            }
        }
    });
    let token = alive::declare(&session, &keys, ROLE_LEARNER, &o.id).await?;
    // A stage's adapter and checkpoint, for a coordinator that lacks them.
    let blobs = artefact::Blobs::default();
    tasks.spawn("blob", artefact::serve(&session, &keys, blobs.clone()).await?);
    let superseded = Arc::new(AtomicU64::new(0));
    if remote {
        tasks.spawn(
            "learner/join",
            crate::join::watch(session.clone(), keys.clone(), o.epoch, superseded.clone(), shutdown.clone()),
        );
    }

    // A raised `shutdown` becomes a Shutdown command on the same queue.
    let t = tx.clone();
    let s = shutdown.clone();
    tasks.spawn("shutdown", async move {
        s.wait().await;
        let (rtx, _rrx) = tokio::sync::oneshot::channel();
        let _ = t.put(Inbound::Command(LearnerCommand::Shutdown, rtx), 0);
    });
    let inbox_full = tx.full_counter();
    drop(tx);

    let trainer_session = session.clone();
    let trainer = std::thread::Builder::new()
        .name("trainer".into())
        .spawn(move || {
            Service::start(cfg, o, run_dir, trainer_session, keys, latest, blobs).and_then(|mut s| s.serve(rx))
        })
        .context("starting the trainer thread")?;
    let result = tokio::task::spawn_blocking(move || trainer.join()).await?;
    let waited = inbox_full.load(Ordering::Relaxed);
    if waited > 0 {
        tracing::info!(times = waited, "trajectories waited for a full inbox (back-pressure on the actors)");
    }
    tasks.shutdown().await;
    drop(token);
    let _ = session.close().await;
    result.map_err(|_| anyhow!("the trainer thread panicked"))??;
    match superseded.load(Ordering::SeqCst) {
        0 => Ok(()),
        now => {
            bail!("the run moved on to incarnation {now} without this learner; start it again to join that incarnation")
        }
    }
}

/// The learner on its trainer thread: the embedded trainer, the groups forming, what it has
/// accepted, and the files it writes; it takes [`Inbound`]s one at a time.
struct Service {
    cfg: RunConfig,
    run_dir: PathBuf,
    session: zenoh::Session,
    keys: Keys,
    trainer: Trainer,
    groups: Groups,
    state: LearnerState,
    latest: Arc<Mutex<BTreeMap<String, ZBytes>>>,
    /// Adapter frames go to this host's actors through shared memory (one copy for all).
    shm: runtime::shm::ShmPut,
    epoch: Epoch,
    blobs: artefact::Blobs,
    episodes_log: std::fs::File,
    metrics_log: std::fs::File,
    bad_frames: u64,
    /// The tasks of the stage being trained (from `BeginStage`): an episode of another task
    /// or stage is not this round's.
    stage_tasks: Vec<String>,
    /// Checks that each trajectory ran under a lease of its work item to its sender.
    lease_key: Option<LeaseKey>,
    /// Actors whose access was revoked: their episodes are refused.
    revoked: std::collections::BTreeSet<String>,
}

impl Service {
    fn start(
        cfg: RunConfig,
        o: LearnerOptions,
        run_dir: PathBuf,
        session: zenoh::Session,
        keys: Keys,
        latest: Arc<Mutex<BTreeMap<String, ZBytes>>>,
        blobs: artefact::Blobs,
    ) -> Result<Self> {
        let dir = run_dir.join("learner");
        std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
        let venv = runtime::venv::resolve(Some(cfg.actors.python.as_str()));
        runtime::python::init(&venv)?;
        let trainer =
            Trainer::new(&cfg.to_json(), &run_dir.to_string_lossy()).context("starting the Python trainer")?;
        let mut state = LearnerState::default();
        if let Some(ck) = &o.from_checkpoint {
            if !trainer.load_checkpoint(&ck.join("trainer").to_string_lossy())? {
                anyhow::bail!("no trainer checkpoint in {}", ck.display());
            }
            let path = ck.join("state.json");
            state = serde_json::from_str(
                &std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?,
            )?;
            tracing::info!(version = state.version, stage = state.stage, episodes = state.accepted.len(), checkpoint = %ck.display(), "learner resumed");
        }
        let groups = Groups::with_seen(o.epoch, state.accepted.clone());
        let open = |name: &str| std::fs::OpenOptions::new().create(true).append(true).open(dir.join(name));
        if o.lease_key.is_none() {
            tracing::warn!(
                "no lease key ({}): trajectories are not checked against the coordinator's leases",
                LeaseKey::ENV
            );
        }
        let shm = runtime::shm::ShmPut::new((cfg.zenoh.shm_min_kb as usize) << 10);
        let mut w = Service {
            lease_key: o.lease_key.clone(),
            epoch: o.epoch,
            blobs,
            episodes_log: open("episodes.log")?,
            metrics_log: open("metrics.jsonl")?,
            cfg,
            run_dir,
            session,
            keys,
            trainer,
            groups,
            state,
            latest,
            shm,
            bad_frames: 0,
            stage_tasks: vec![],
            revoked: Default::default(),
        };
        w.groups.counts = w.state.counts.clone();
        w.publish_adapter()?;
        tracing::info!(version = w.state.version, epoch = w.epoch, "learner ready");
        Ok(w)
    }

    fn serve(&mut self, rx: inbox::Outlet<Inbound>) -> Result<()> {
        while let Ok(job) = rx.recv() {
            match job {
                Inbound::Frame { sender, bytes } => self.on_frame(&sender, &bytes)?,
                Inbound::Revoked(bytes) => self.on_revoked(&bytes),
                Inbound::Command(cmd, reply) => {
                    let stop = cmd == LearnerCommand::Shutdown;
                    let r = match self.on_command(cmd) {
                        Ok(files) => LearnerReply::Ok {
                            epoch: self.epoch,
                            version: self.state.version,
                            episodes: self.groups.counts.accepted,
                            files,
                            closed: self.groups.closed().to_vec(),
                        },
                        Err(e) => {
                            tracing::error!(error = %e, "learner command failed");
                            LearnerReply::Error { reason: format!("{e:#}") }
                        }
                    };
                    let _ = reply.send(r);
                    if stop {
                        break;
                    }
                }
            }
        }
        self.checkpoint("last")?;
        self.write_summary()?;
        tracing::info!(
            version = self.state.version,
            episodes = self.groups.counts.accepted,
            duplicates = self.groups.counts.duplicates,
            bad_frames = self.bad_frames,
            "learner stopped"
        );
        Ok(())
    }
}
