//! The learner process on the fabric.
//!
//! One thread owns the Python trainer and does everything in order: it takes trajectories
//! (from the subscriber) and commands (from `learner/control/{epoch}`) off one queue, so that
//! a stage never ends in the middle of an update. Adapters go out on `adapter`; the newest is
//! also served on `adapter/latest` for actors that join late. A stage's adapter and
//! checkpoint files are served as artefacts, so that a coordinator on another host fetches
//! them; a learner of its own host joins through [`crate::join`].

use crate::groups::{Counts, Groups, Offer};
use crate::inbox;
use crate::trainer::{Batch, Trainer};
use anyhow::{anyhow, bail, Context, Result};
use proto::config::RunConfig;
use proto::keys::{Keys, ROLE_LEARNER};
use proto::msg::*;
use proto::{decode, encode, FrameError};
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
    /// Router endpoints.
    pub connect: Vec<String>,
    /// Endpoint to listen on for peers (None: loopback for a local router).
    pub listen: Option<String>,
    /// Run config; None: a learner of its own host, which takes the coordinator's config and
    /// is assigned its incarnation and checkpoint ([`crate::join`]).
    pub config: Option<PathBuf>,
    /// `--set` overrides.
    pub overrides: Vec<String>,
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
    /// A secured run's certificates (the learner's own is `learner`).
    pub certs: Option<PathBuf>,
    /// Plain TCP beyond this host allowed (`--insecure`).
    pub insecure: bool,
    /// A config from the network may choose the code this learner imports (`--trust-run-code`).
    pub trust_run_code: bool,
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
    let local = o.config.as_ref().map(|p| RunConfig::load(p, &o.overrides)).transpose()?;
    if let Some(c) = &local {
        c.zenoh.apply_frame_limit();
    }
    let scouting = local.as_ref().is_some_and(|c| c.zenoh.multicast_scouting);
    let net_opts = runtime::net::joining(
        o.connect.clone(),
        o.listen.clone(),
        scouting,
        o.certs.as_deref(),
        &proto::acl::Identity::Learner,
        o.insecure,
    )?;
    let session = tokio::select! {
        s = runtime::net::open(&net_opts) => s?,
        _ = shutdown.wait() => return Ok(()),
    };
    let remote = local.is_none();
    let mut cfg = match local {
        Some(cfg) => cfg,
        None => {
            if !o.overrides.is_empty() {
                bail!("--set needs --config: a learner that joins with --connect alone takes the coordinator's config as it is");
            }
            match runtime::net::fetch_config(&session, &shutdown, &[]).await? {
                Some(cfg) => {
                    runtime::net::admit_code(&cfg, "learner", o.trust_run_code, false)?;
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
    let (tx, rx) =
        inbox::bounded::<Inbound>(inbox::capacity(cfg.grpo.group_size, cfg.grpo.groups_per_update), inbox::MAX_BYTES);
    let mut tasks = Tasks::new();

    let sub = session.declare_subscriber(keys.traj_all()).await.map_err(|e| anyhow!("{e}"))?;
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
        let revoked = session.declare_subscriber(keys.revoked()).await.map_err(|e| anyhow!("{e}"))?;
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
    let control = session.declare_queryable(keys.learner_control(o.epoch)).await.map_err(|e| anyhow!("{e}"))?;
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
    let latest_q = session.declare_queryable(keys.adapter_latest()).await.map_err(|e| anyhow!("{e}"))?;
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

    let worker_session = session.clone();
    let worker = std::thread::Builder::new()
        .name("trainer".into())
        .spawn(move || {
            Service::start(cfg, o, run_dir, worker_session, keys, latest, blobs).and_then(|mut w| w.serve(rx))
        })
        .context("starting the trainer thread")?;
    let result = tokio::task::spawn_blocking(move || worker.join()).await?;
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

    /// Takes the coordinator's list of revoked actors (each id checked as a name).
    fn on_revoked(&mut self, bytes: &[u8]) {
        let Ok(ids) = serde_json::from_slice::<Vec<String>>(bytes) else {
            tracing::warn!("dropped a revocation list that is not a JSON list of actor ids");
            return;
        };
        let ids: std::collections::BTreeSet<String> =
            ids.into_iter().filter(|id| proto::names::name("actor id", id).is_ok()).collect();
        if !ids.is_subset(&self.revoked) {
            tracing::warn!(actors = ?ids, "actors revoked: their episodes are refused from now on");
        }
        self.revoked.extend(ids);
    }

    /// Takes one frame that actor `sender` put on its `traj/{sender}` key.
    fn on_frame(&mut self, sender: &str, bytes: &[u8]) -> Result<()> {
        let t = match decode::<Trajectory>(bytes) {
            Ok(t) => t,
            Err(e) => {
                self.bad_frames += 1;
                let detail = match &e {
                    FrameError::Version { .. } => "another crl version publishes here",
                    _ => "not a trajectory frame",
                };
                tracing::warn!(error = %e, bad_frames = self.bad_frames, "dropped a frame on traj/*: {detail}");
                return Ok(());
            }
        };
        let mut t = t;
        let gate = crate::admission::Gate {
            epoch: self.epoch,
            stage: self.state.stage,
            tasks: &self.stage_tasks,
            lease_key: self.lease_key.as_ref(),
            revoked: &self.revoked,
            group_size: self.cfg.grpo.group_size,
        };
        if let Err(why) = crate::admission::admit(&t, sender, &gate) {
            self.groups.counts.refused += 1;
            tracing::warn!(episode = t.episode_id, work = t.work_id, key_actor = sender, actor = %t.actor, stage = t.stage, task = %t.task, training_stage = self.state.stage, refused = self.groups.counts.refused, "{}", why.message());
            match why {
                // The episode is dropped, not its group: it stays a member that is not trained on.
                crate::admission::Refusal::Malformed { why, kept: true } => {
                    t.error = Some(format!("refused by the learner: {why}"));
                    t.obs.clear();
                }
                _ => return Ok(()),
            }
        }
        let (id, work, actor, epoch) = (t.episode_id, t.work_id, t.actor.clone(), t.epoch);
        match self.groups.offer(t, self.state.version, self.cfg.grpo.max_policy_lag) {
            Offer::Accepted => {
                writeln!(self.episodes_log, "{id}")?;
                tracing::debug!(episode = id, work, actor = %actor, "episode accepted");
            }
            Offer::Duplicate => tracing::info!(episode = id, work, actor = %actor, "duplicate episode dropped"),
            Offer::Stale => {
                tracing::warn!(episode = id, work, actor = %actor, "stale episode dropped (max_policy_lag)")
            }
            Offer::Ahead => {
                tracing::warn!(episode = id, work, actor = %actor, version = self.state.version, refused = self.groups.counts.refused, "refused an episode for an update no round has been leased for")
            }
            Offer::OtherIncarnation => {
                tracing::info!(episode = id, work, actor = %actor, epoch, current = self.epoch, "episode of another incarnation of the run dropped")
            }
        }
        while let Some(groups) = self.groups.take(self.cfg.grpo.groups_per_update as usize, self.state.version) {
            self.update(&groups)?;
        }
        Ok(())
    }

    fn update(&mut self, groups: &[crate::groups::Group]) -> Result<()> {
        let batch = Batch::from_groups(groups);
        let degenerate = groups.iter().filter(|g| g.is_degenerate()).count();
        let n_episodes = groups.iter().map(|g| g.episodes.len()).sum::<usize>().max(1);
        let mean_return =
            groups.iter().flat_map(|g| g.episodes.iter().map(|(t, _)| t.ret())).sum::<f32>() / n_episodes as f32;
        let success_rate =
            groups.iter().flat_map(|g| g.episodes.iter()).filter(|(t, _)| t.success).count() as f64 / n_episodes as f64;
        // Per task (a multitask stage trains several at once): episodes' mean return and success.
        let mut per_task: BTreeMap<&str, (f64, f64, f64)> = BTreeMap::new();
        for (t, _) in groups.iter().flat_map(|g| g.episodes.iter()) {
            let e = per_task.entry(t.task.as_str()).or_default();
            *e = (e.0 + 1.0, e.1 + t.ret() as f64, e.2 + f64::from(u8::from(t.success)));
        }
        let tasks: serde_json::Map<String, serde_json::Value> = per_task
            .iter()
            .map(|(task, (n, ret, ok))| {
                (task.to_string(), serde_json::json!({"mean_return": ret / n, "success_rate": ok / n}))
            })
            .collect();
        // Versions between the adapter an episode acted with and the one this update trains
        // (at most grpo.max_policy_lag; 0 throughout for on-policy rounds).
        let policy_lag = groups
            .iter()
            .flat_map(|g| g.episodes.iter())
            .map(|(t, _)| self.state.version.saturating_sub(t.policy_version))
            .max()
            .unwrap_or(0);
        let start = std::time::Instant::now();
        // The `sft` ablation learns from demonstrations, not from these rewards: every round updates.
        let stats = if batch.is_empty() && self.cfg.run.method != proto::config::Method::Sft {
            serde_json::json!({"skipped": true, "reason": "every group had equal rewards (no gradient)"})
        } else {
            self.trainer.update(&batch)?
        };
        let skipped = stats.get("skipped").and_then(|v| v.as_bool()).unwrap_or(false);
        if skipped {
            let reason = stats.get("reason").and_then(|v| v.as_str()).unwrap_or("");
            if reason.to_lowercase().contains("nan") || reason.to_lowercase().contains("inf") {
                tracing::error!(
                    reason,
                    version = self.state.version,
                    "update skipped: non-finite loss; the adapter is unchanged"
                );
            } else {
                tracing::info!(reason, "update skipped");
            }
        }
        // The round advances either way so that the coordinator's next round can start; a
        // skipped update republishes the unchanged adapter.
        self.state.version += 1;
        self.publish_adapter()?;
        let line = serde_json::json!({
            "event": "update", "version": self.state.version, "stage": self.state.stage,
            "groups": groups.len(), "degenerate_groups": degenerate, "decisions": batch.len(), "steps": batch.env_steps,
            "mean_return": mean_return, "success_rate": success_rate, "policy_lag": policy_lag, "seconds": start.elapsed().as_secs_f64(),
            "samples_per_s": batch.len() as f64 / start.elapsed().as_secs_f64().max(1e-9),
            "episodes": self.groups.counts.accepted, "tasks": tasks, "stats": stats, "time_ms": runtime::now_ms(),
        });
        writeln!(self.metrics_log, "{line}")?;
        self.session
            .put(self.keys.metrics(proto::keys::METRICS_LEARNER), line.to_string())
            .wait()
            .map_err(|e| anyhow!("{e}"))?;
        tracing::info!(
            version = self.state.version,
            decisions = batch.len(),
            steps = batch.env_steps,
            groups = groups.len(),
            degenerate,
            mean_return,
            "update"
        );
        Ok(())
    }

    fn publish_adapter(&mut self) -> Result<()> {
        let (safetensors, config_json) = self.trainer.adapter_state()?;
        let (slot, base_delta) = self.trainer.adapter_meta()?;
        let a = AdapterVersion {
            epoch: self.epoch,
            version: self.state.version,
            stage: self.state.stage,
            slot: slot.clone(),
            safetensors,
            config_json,
            base_delta,
        };
        // Late joiners get the same payload on adapter/latest: kept, not copied.
        let (route, payload) =
            self.shm.put_frame(&self.session, &self.keys.adapter(), &a).context("publishing adapter")?;
        self.latest.lock().unwrap().insert(slot, payload);
        tracing::debug!(version = self.state.version, ?route, "adapter published");
        Ok(())
    }

    /// Carries out `cmd`; the files it wrote (relative to the run directory), now served.
    fn on_command(&mut self, cmd: LearnerCommand) -> Result<Vec<FileHash>> {
        match cmd {
            LearnerCommand::BeginStage { stage, tasks } => {
                // A task name becomes an adapter's name and directory (DWE): checked here,
                // where it arrives.
                for t in &tasks {
                    proto::names::name("a task of BeginStage", t).map_err(anyhow::Error::msg)?;
                }
                self.state.stage = stage;
                self.stage_tasks = tasks.clone();
                let dropped = self.groups.clear_pending();
                if dropped > 0 {
                    tracing::warn!(dropped, "partial groups of the previous stage dropped");
                }
                self.trainer.begin_stage(stage, &tasks)?;
                // A method may start a new adapter slot here (DWE): actors learn of it now.
                self.publish_adapter()?;
                tracing::info!(stage, ?tasks, "stage begins");
            }
            LearnerCommand::EndStage { stage } => {
                let adapter = format!("adapters/stage-{stage}");
                self.trainer.end_stage(stage, &self.run_dir.join(&adapter).to_string_lossy())?;
                self.checkpoint(&format!("stage-{stage}"))?;
                let mut files = artefact::manifest(&self.run_dir, &adapter)?;
                files.extend(artefact::manifest(&self.run_dir, &format!("learner/stage-{stage}"))?);
                artefact::offer(&self.blobs, &self.run_dir, &files)?;
                tracing::info!(stage, dir = %self.run_dir.join(&adapter).display(), files = files.len(), version = self.state.version, "stage adapter and checkpoint saved");
                return Ok(files);
            }
            LearnerCommand::Shutdown | LearnerCommand::Ping => {}
        }
        Ok(vec![])
    }

    /// Saves the trainer (adapter, optimiser) and this state under `learner/{name}/`.
    fn checkpoint(&mut self, name: &str) -> Result<()> {
        let dir = self.run_dir.join("learner").join(name);
        std::fs::create_dir_all(&dir)?;
        self.trainer.save_checkpoint(&dir.join("trainer").to_string_lossy())?;
        self.state.counts = self.groups.counts.clone();
        self.state.accepted = self.groups.seen().clone();
        runtime::files::write_atomic(&dir.join("state.json"), &serde_json::to_vec(&self.state)?)
    }

    fn write_summary(&mut self) -> Result<()> {
        let c = &self.groups.counts;
        let s = serde_json::json!({
            "version": self.state.version, "episodes_accepted": c.accepted, "duplicates": c.duplicates,
            "stale": c.stale, "other_incarnation": c.other_incarnation, "episode_errors": c.errors, "refused": c.refused, "groups": c.groups, "degenerate_groups": c.degenerate_groups,
            "bad_frames": self.bad_frames,
        });
        runtime::files::write_atomic(
            &self.run_dir.join("learner").join("summary.json"),
            &serde_json::to_vec_pretty(&s)?,
        )
    }
}
