//! The actor's life on the fabric: find the run, lease work, run it, publish, complete.
//!
//! Work is pulled: an actor asks for one item at a time, so fast actors take more. Before an
//! item it makes sure it acts with at least the item's adapter version (`max_policy_lag`),
//! swapping newer adapters in between episodes. Stopped mid-item (its `Shutdown` raised, by
//! SIGINT/SIGTERM in the binary), it hands the lease back so that nothing is lost.

use crate::adapters::Adapters;
use crate::episodes::{self, Episode, RunOptions};
use crate::host::Host;
use crate::record::{RecordScope, RecordedEpisode, Recorder};
use anyhow::{anyhow, bail, Context, Result};
use proto::config::RunConfig;
use proto::keys::{Keys, ROLE_ACTOR};
use proto::msg::*;
use proto::{decode, encode};
use runtime::shutdown::{Shutdown, Tasks};
use runtime::{alive, net};
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::Duration;
use tokio::sync::Notify;
use zenoh::Wait;

/// How an actor was started.
#[derive(Debug, Clone)]
pub struct WorkerOptions {
    /// Router endpoints.
    pub connect: Vec<String>,
    /// Endpoint to listen on for peers (None: [`net::NetOptions::peer`]'s choice).
    pub listen: Option<String>,
    /// Run config file; None = ask the coordinator for it.
    pub config: Option<PathBuf>,
    /// `--set` overrides applied to that file.
    pub overrides: Vec<String>,
    /// Actor id (unique among the run's actors).
    pub id: String,
    /// Simulator instances (K); None = the config's.
    pub envs: Option<u32>,
    /// Venv to embed; None = the config's, else the project's.
    pub python: Option<String>,
    /// Directory for MCAP recordings when the config asks for them.
    pub record_dir: Option<PathBuf>,
    /// Serve run after run (a study) until stopped, rather than exit when a run finishes.
    pub follow: bool,
    /// A secured run's certificates (the actor's own is `actor-{id}`).
    pub certs: Option<PathBuf>,
    /// Plain TCP beyond this host allowed (`--insecure`).
    pub insecure: bool,
    /// A config from the network may choose the code this actor imports (`--trust-run-code`).
    pub trust_run_code: bool,
}

/// Runs an actor until the run finishes (with `follow`: until `shutdown`, joining each next
/// run the coordinator starts) or `shutdown` is raised.
pub async fn run(opts: WorkerOptions, shutdown: Shutdown) -> Result<()> {
    if opts.follow && opts.config.is_some() {
        bail!("actor --follow takes each run's config from the coordinator: drop --config");
    }
    let who = proto::acl::Identity::Actor(opts.id.clone());
    let net_opts =
        net::joining(opts.connect.clone(), opts.listen.clone(), false, opts.certs.as_deref(), &who, opts.insecure)?;
    let session = tokio::select! {
        s = net::open(&net_opts) => s?,
        _ = shutdown.wait() => return Ok(()),
    };
    let mut done: Vec<String> = vec![];
    let mut python: Option<PathBuf> = None;
    loop {
        let cfg = match &opts.config {
            Some(path) => RunConfig::load(path, &opts.overrides)?,
            None => match net::fetch_config(&session, &shutdown, &done).await? {
                Some(c) => {
                    net::admit_code(&c, "actor", opts.trust_run_code, opts.python.is_some())?;
                    c
                }
                None => return Ok(()),
            },
        };
        cfg.zenoh.apply_frame_limit();
        // The embedded interpreter starts once per process: a later run must use the same venv.
        let venv = runtime::venv::resolve(opts.python.as_deref().or(Some(cfg.actors.python.as_str())));
        match &python {
            None => {
                runtime::python::init(&venv)?;
                python = Some(venv);
            }
            Some(v) if *v != venv => bail!(
                "run {} wants the venv {} but this actor embeds {}; start another actor with --python {}",
                cfg.run.name,
                venv.display(),
                v.display(),
                venv.display()
            ),
            Some(_) => {}
        }
        serve_run(&session, &opts, &cfg, &shutdown).await?;
        done.push(cfg.run.name.clone());
        if !opts.follow || shutdown.requested() {
            return Ok(());
        }
        tracing::info!(actor = %opts.id, "waiting for the coordinator's next run (--follow)");
    }
}

/// One run: the actor's liveliness token, simulators and policy, the lease loop.
async fn serve_run(session: &zenoh::Session, opts: &WorkerOptions, cfg: &RunConfig, shutdown: &Shutdown) -> Result<()> {
    let keys = Keys::new(&cfg.run.name);
    let id = opts.id.clone();
    let _token = alive::declare(session, &keys, ROLE_ACTOR, &id).await?;
    tracing::info!(actor = %id, run = %cfg.run.name, suite = %cfg.suite.name, "actor joined");

    let built = async {
        let mut cfg = cfg.clone();
        runtime::artefact::localise_base(session, &keys, &mut cfg).await?;
        tokio::task::block_in_place(|| Host::new(&cfg.to_json(), "model"))
            .context("building the simulators and the policy")
    };
    let host = match built.await {
        Ok(h) => h,
        Err(e) => {
            // Tell the coordinator why before exiting, so that its status and log say it.
            let event = serde_json::json!({"event": "actor_failed", "actor": id, "error": format!("{e:#}"), "time_ms": runtime::now_ms()});
            let _ = session.put(keys.actor_metrics(&id), event.to_string()).wait();
            return Err(e);
        }
    };
    let slots = opts.envs.unwrap_or(cfg.actors.envs_per_actor) as usize;
    tracing::info!(actor = %id, envs = slots, torch_threads = host.torch_threads()?, cpus = %runtime::cores::format_cpus(&runtime::cores::available()), "simulators and policy ready");

    // The newest adapters seen on the topic; swapped in between episodes.
    let latest: Arc<Mutex<Adapters>> = Arc::default();
    // Wakes an idle actor: work entered the coordinator's queue, or a new adapter arrived.
    let wake = Arc::new(Notify::new());
    let sub = session.declare_subscriber(keys.adapter()).await.map_err(|e| anyhow!("{e}"))?;
    let mut tasks = Tasks::new();
    let (l, w) = (latest.clone(), wake.clone());
    tasks.spawn("adapter", async move {
        while let Ok(sample) = sub.recv_async().await {
            // a view of the frame (on this host, of the learner's shared memory), not a copy
            match proto::decode_adapter(net::shared_bytes(sample.payload())) {
                Ok(a) => {
                    l.lock().unwrap().offer(a);
                    w.notify_one();
                }
                Err(e) => tracing::warn!(error = %e, "dropped an undecodable adapter frame"),
            }
        }
    });
    let ready = session.declare_subscriber(keys.work_ready()).await.map_err(|e| anyhow!("{e}"))?;
    let w = wake.clone();
    tasks.spawn("work ready", async move {
        while let Ok(sample) = ready.recv_async().await {
            match decode::<WorkReady>(&sample.payload().to_bytes()) {
                Ok(_) => w.notify_one(),
                Err(e) => tracing::warn!(error = %e, "dropped an undecodable work-ready frame"),
            }
        }
    });
    let mut recorder = match (&opts.record_dir, RecordScope::of(&cfg.actors)) {
        // Following a study, one directory holds every run's recordings: name them by run.
        (Some(dir), Some(scope)) => {
            let stem = if opts.follow { format!("{}-{id}", cfg.run.name) } else { id.clone() };
            let (mut r, path) = Recorder::create_segment(dir, &stem)?;
            r.scope = scope;
            tracing::info!(recording = %path.display(), ?scope, "recording episodes");
            Some(r)
        }
        _ => None,
    };

    let result = serve(session, &keys, cfg, &id, &host, slots, &latest, &wake, &mut recorder, shutdown).await;
    tasks.shutdown().await; // this run's adapters only
    tokio::task::block_in_place(|| host.close());
    if let Some(r) = recorder {
        r.finish()?;
    }
    tracing::info!(actor = %id, "actor stopped");
    result
}

#[allow(clippy::too_many_arguments)]
async fn serve(
    session: &zenoh::Session,
    keys: &Keys,
    cfg: &RunConfig,
    id: &str,
    host: &Host,
    slots: usize,
    latest: &Arc<Mutex<Adapters>>,
    wake: &Notify,
    recorder: &mut Option<Recorder>,
    shutdown: &Shutdown,
) -> Result<()> {
    let timeout = Duration::from_secs(5);
    // Leases this actor completed and the coordinator acknowledged: its share of the run's
    // work, in the log line that ends it.
    let mut completed = 0u64;
    while !shutdown.requested() {
        let ask = encode(&WorkRequest::Lease { actor: id.to_string() });
        let reply = match net::request(session, &keys.work(id), ask, timeout).await? {
            None => {
                tokio::time::sleep(Duration::from_millis(500)).await;
                continue;
            }
            Some(bytes) => decode::<WorkReply>(&bytes)?,
        };
        let lease = match reply {
            WorkReply::Lease(l) => l,
            WorkReply::Idle { retry_ms } => {
                // Idle: swap in a newer adapter now rather than at the next lease.
                if latest.lock().unwrap().newer() {
                    swap_in(session, keys, id, host, latest).await?;
                }
                // Until work is announced (or an adapter arrives); the retry bounds a lost notice.
                tokio::select! {
                    _ = wake.notified() => {}
                    _ = tokio::time::sleep(Duration::from_millis(retry_ms.clamp(10, 2000))) => {}
                    _ = shutdown.wait() => {}
                }
                continue;
            }
            WorkReply::Finished => {
                tracing::info!(actor = %id, leases_completed = completed, "run finished");
                return Ok(());
            }
            WorkReply::Rejected { reason } => {
                // Not this actor's to have (revoked, or the request was malformed): ask again
                // later rather than hammer the coordinator.
                tracing::warn!(reason, "the coordinator refused a lease; asking again in 2 s");
                tokio::time::sleep(Duration::from_secs(2)).await;
                continue;
            }
            other => {
                tracing::warn!(?other, "unexpected answer to a lease request");
                continue;
            }
        };
        let item = &lease.item;
        tracing::debug!(actor = %id, lease = lease.lease_id, work = item.work_id, task = %item.task, kind = ?item.kind, "leased");
        // The coordinator's lease names the versions the learner told it: adapters up to
        // them may act, and any beyond wait until a lease names them.
        latest.lock().unwrap().vouch(item.epoch, item.min_policy_version.max(item.trains_version));
        if !ensure_version(session, keys, id, host, latest, item.epoch, item.min_policy_version, shutdown).await? {
            release(session, keys, id, &lease).await;
            break;
        }
        let (acting, slot) = {
            let a = latest.lock().unwrap();
            (a.version(item.epoch).unwrap_or(0), item.adapter_slot.clone().unwrap_or_else(|| a.current_slot()))
        };
        tokio::task::block_in_place(|| host.use_slot(&slot))?;
        let instruction = host.instruction(&item.task)?;
        // Evaluation episodes keep their frames only when they are recorded (for videos).
        let recorded =
            |e: &proto::msg::EpisodeSpec| recorder.as_ref().is_some_and(|r| r.scope.takes(true, e.init_state));
        let keep_obs = item.kind == WorkKind::Train || item.episodes.iter().any(recorded);
        let opts = RunOptions { greedy: item.kind == WorkKind::Eval, keep_obs, slots };
        let mut publish = |ep: Episode| -> Result<()> {
            publish_episode(session, keys, id, &lease, &instruction, acting, cfg.grpo.group_size, ep, recorder)
        };
        let mut renewals = renew_while_working(session, keys, id, &lease);
        let done = tokio::task::block_in_place(|| {
            episodes::run(host, &item.task, &item.episodes, opts, &|| shutdown.requested(), &mut publish)
        });
        renewals.shutdown().await;
        match done {
            Ok(Some(_)) => {
                let msg = encode(&WorkRequest::Complete {
                    actor: id.to_string(),
                    lease_id: lease.lease_id,
                    epoch: item.epoch,
                });
                match net::request(session, &keys.work(id), msg, timeout).await?.map(|b| decode::<WorkReply>(&b)) {
                    Some(Ok(WorkReply::Ack)) => completed += 1,
                    other => tracing::warn!(
                        lease = lease.lease_id,
                        ?other,
                        "completion not acknowledged: the lease expired, or belongs to an older incarnation of the run"
                    ),
                }
            }
            Ok(None) => {
                release(session, keys, id, &lease).await;
                break;
            }
            Err(e) => {
                tracing::error!(lease = lease.lease_id, error = %e, "work item failed; handing it back");
                release(session, keys, id, &lease).await;
                tokio::time::sleep(Duration::from_secs(1)).await;
            }
        }
    }
    tracing::info!(actor = %id, leases_completed = completed, "stopped serving");
    Ok(())
}

/// Renews `lease` every third of its timeout until the returned tasks are shut down, so
/// that work longer than the lease is not taken back and run again.
fn renew_while_working(session: &zenoh::Session, keys: &Keys, id: &str, lease: &Lease) -> Tasks {
    let mut tasks = Tasks::new();
    let (session, key, id, lease_id, epoch) =
        (session.clone(), keys.work(id), id.to_string(), lease.lease_id, lease.item.epoch);
    let every = Duration::from_millis((lease.deadline_ms / 3).max(100));
    tasks.spawn("renew lease", async move {
        loop {
            tokio::time::sleep(every).await;
            let msg = encode(&WorkRequest::Renew { actor: id.clone(), lease_id, epoch });
            match net::request(&session, &key, msg, Duration::from_secs(5)).await {
                Ok(Some(b)) if matches!(decode::<WorkReply>(&b), Ok(WorkReply::Ack)) => {
                    tracing::debug!(lease = lease_id, "lease renewed")
                }
                other => tracing::warn!(lease = lease_id, ?other, "lease not renewed"),
            }
        }
    });
    tasks
}

/// Loads every newer adapter into the policy (between episodes) until the policy holds at
/// least version `min` of incarnation `epoch`, asking the learner's `adapter/latest` when
/// the topic has not brought one. False when told to stop while waiting.
#[allow(clippy::too_many_arguments)]
async fn ensure_version(
    session: &zenoh::Session,
    keys: &Keys,
    id: &str,
    host: &Host,
    adapters: &Arc<Mutex<Adapters>>,
    epoch: Epoch,
    min: u64,
    shutdown: &Shutdown,
) -> Result<bool> {
    loop {
        let known = adapters.lock().unwrap().known(epoch);
        if known.is_none_or(|v| v < min) {
            for bytes in net::request_all(session, &keys.adapter_latest(), vec![], Duration::from_secs(2)).await? {
                match decode::<AdapterVersion>(&bytes) {
                    Ok(a) => adapters.lock().unwrap().offer(a),
                    Err(e) => tracing::warn!(error = %e, "undecodable adapter from adapter/latest"),
                }
            }
        }
        swap_in(session, keys, id, host, adapters).await?;
        if adapters.lock().unwrap().version(epoch).is_some_and(|v| v >= min) {
            return Ok(true);
        }
        if shutdown.requested() {
            return Ok(false);
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

/// Loads every adapter newer than its slot holds into the policy (between episodes).
async fn swap_in(
    session: &zenoh::Session,
    keys: &Keys,
    id: &str,
    host: &Host,
    adapters: &Arc<Mutex<Adapters>>,
) -> Result<()> {
    let pending = adapters.lock().unwrap().pending();
    for a in pending {
        if let Err(e) =
            tokio::task::block_in_place(|| host.set_adapter(&a.safetensors, &a.config_json, &a.slot, &a.base_delta))
        {
            // Not the learner's (a forged or corrupted frame): the policy keeps what it has,
            // and the learner's own adapter is asked for again.
            let refused = adapters.lock().unwrap().refuse(&a);
            tracing::warn!(epoch = a.epoch, version = a.version, slot = %a.slot, refused, error = %format!("{e:#}"), "refused an adapter that does not load; the policy keeps the one it has");
            continue;
        }
        adapters.lock().unwrap().loaded.insert(a.slot.clone(), (a.epoch, a.version));
        tracing::debug!(epoch = a.epoch, version = a.version, slot = %a.slot, "adapter swapped in");
        let event = serde_json::json!({"event": "adapter_applied", "actor": id, "epoch": a.epoch, "version": a.version, "slot": a.slot, "time_ms": runtime::now_ms()});
        if let Err(e) = session.put(keys.actor_metrics(id), event.to_string()).await {
            tracing::warn!(error = %e, "publishing adapter_applied");
        }
    }
    Ok(())
}

async fn release(session: &zenoh::Session, keys: &Keys, id: &str, lease: &Lease) {
    let lease_id = lease.lease_id;
    let msg = encode(&WorkRequest::Release { actor: id.to_string(), lease_id, epoch: lease.item.epoch });
    if let Err(e) = net::request(session, &keys.work(id), msg, Duration::from_secs(2)).await {
        tracing::warn!(lease = lease_id, error = %e, "could not hand the lease back; it will expire");
    } else {
        tracing::info!(lease = lease_id, "lease handed back");
    }
}

#[allow(clippy::too_many_arguments)]
fn publish_episode(
    session: &zenoh::Session,
    keys: &Keys,
    id: &str,
    lease: &Lease,
    instruction: &str,
    policy_version: u64,
    group_size: u32,
    ep: Episode,
    recorder: &mut Option<Recorder>,
) -> Result<()> {
    let item = &lease.item;
    let eval = item.kind == WorkKind::Eval;
    if let Some(r) = recorder.as_mut().filter(|r| r.scope.takes(eval, ep.spec.init_state)) {
        r.episode(&RecordedEpisode::of(
            &ep,
            &item.task,
            instruction,
            policy_version,
            item.stage,
            if eval { "eval" } else { "train" },
        ))?;
    }
    let (key, bytes) = match item.kind {
        WorkKind::Train => {
            let rewards = Tensor::from_f32(vec![ep.rewards.len() as u32], &ep.rewards);
            let t = Trajectory {
                episode_id: ep.spec.episode_id,
                epoch: item.epoch,
                work_id: item.work_id,
                group_size: group_size.min(item.episodes.len() as u32),
                stage: item.stage,
                task: item.task.clone(),
                instruction: instruction.to_string(),
                init_state: ep.spec.init_state,
                seed: ep.spec.seed,
                policy_version,
                trains_version: item.trains_version,
                actor: id.to_string(),
                obs: crate::episodes::decision_obs(ep.obs, &ep.decision_steps),
                tokens: ep.tokens,
                logp: ep.logp,
                decision_steps: ep.decision_steps,
                rewards,
                success: ep.success,
                error: ep.error,
                lease_tag: lease.tag.clone(),
            };
            (keys.traj(id), encode(&t))
        }
        WorkKind::Eval => {
            let r = EvalResult {
                episode_id: ep.spec.episode_id,
                epoch: item.epoch,
                work_id: item.work_id,
                stage: item.stage,
                task: item.task.clone(),
                init_state: ep.spec.init_state,
                policy_version,
                actor: id.to_string(),
                success: ep.success,
                steps: ep.steps,
                error: ep.error,
            };
            (keys.eval(id), encode(&r))
        }
    };
    session
        .put(key, bytes)
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .wait()
        .map_err(|e| anyhow!("publishing episode: {e}"))
}
