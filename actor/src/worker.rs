//! The actor's life on the fabric: find the run, lease work, run it, publish, complete.
//!
//! Work is pulled: an actor asks for one item at a time (two with `actors.fill_tail`, the
//! second filling the first's idle envs), so fast actors take more. Before an
//! item it makes sure it acts with at least the item's adapter version (`max_policy_lag`),
//! swapping newer adapters in between episodes. Stopped mid-item (its `Shutdown` raised, by
//! SIGINT/SIGTERM in the binary), it hands the lease back so that nothing is lost.

use crate::adapters::Adapters;
use crate::engine::Engine;
use crate::episodes::{self, Episode, RunOptions};
use crate::leases::LeaseClient;
use crate::publish::Publisher;
use crate::record::{RecordScope, Recorder};
use crate::tail::{self, Held, Holding};
use anyhow::{anyhow, bail, Context, Result};
use proto::config::RunConfig;
use proto::decode;
use proto::keys::{Keys, ROLE_ACTOR};
use proto::msg::*;
use runtime::net::IntoAnyhow;
use runtime::shutdown::{Shutdown, Tasks};
use runtime::{alive, net};
use std::cell::RefCell;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio::sync::Notify;
use zenoh::Wait;

/// How often a run whose envs go idle asks for a lease to fill them (`actors.fill_tail`): an
/// idle queue is not asked at every ended episode.
const REFILL_EVERY: Duration = Duration::from_millis(250);

/// How an actor was started.
#[derive(Debug, Clone)]
pub struct WorkerOptions {
    /// How it reaches the run and which config it serves.
    pub join: runtime::cli::Joining,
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
}

/// Runs an actor until the run finishes (with `follow`: until `shutdown`, joining each next
/// run the coordinator starts) or `shutdown` is raised.
pub async fn run(opts: WorkerOptions, shutdown: Shutdown) -> Result<()> {
    if opts.follow && opts.join.config.is_some() {
        bail!("actor --follow takes each run's config from the coordinator: drop --config");
    }
    let who = proto::acl::Identity::Actor(opts.id.clone());
    let net_opts = opts.join.net_options(false, &who)?;
    let session = tokio::select! {
        s = net::open(&net_opts) => s?,
        _ = shutdown.wait() => return Ok(()),
    };
    let mut done: Vec<String> = vec![];
    let mut python: Option<PathBuf> = None;
    loop {
        let cfg = match &opts.join.config {
            Some(path) => RunConfig::load(path, &opts.join.overrides)?,
            None => match net::fetch_config(&session, &shutdown, &done).await? {
                Some(c) => {
                    net::admit_code(&c, "actor", opts.join.trust_run_code, opts.python.is_some())?;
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
        tokio::task::block_in_place(|| Engine::new(&cfg.to_json(), "model"))
            .context("building the simulators and the policy")
    };
    let engine = match built.await {
        Ok(h) => h,
        Err(e) => {
            // Tell the coordinator why before exiting, so that its status and log say it.
            let event = serde_json::json!({"event": "actor_failed", "actor": id, "error": format!("{e:#}"), "time_ms": runtime::now_ms()});
            let _ = session.put(keys.actor_metrics(&id), event.to_string()).wait();
            return Err(e);
        }
    };
    let slots = opts.envs.unwrap_or(cfg.actors.envs_per_actor) as usize;
    tracing::info!(actor = %id, envs = slots, torch_threads = engine.torch_threads()?, cpus = %runtime::cores::format_cpus(&runtime::cores::available()), "simulators and policy ready");

    // The newest adapters seen on the topic; swapped in between episodes.
    let latest: Arc<Mutex<Adapters>> = Arc::default();
    // Wakes an idle actor: work entered the coordinator's queue, or a new adapter arrived.
    let wake = Arc::new(Notify::new());
    let sub = session.declare_subscriber(keys.adapter()).await.anyhow()?;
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
    let ready = session.declare_subscriber(keys.work_ready()).await.anyhow()?;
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

    let serving = Serving {
        session,
        keys: &keys,
        cfg,
        id: &id,
        engine: &engine,
        slots,
        adapters: &latest,
        wake: &wake,
        leases: LeaseClient::new(session, &keys, &id),
        shutdown,
    };
    let result = serving.serve(&mut recorder).await;
    tasks.shutdown().await; // this run's adapters only
    tokio::task::block_in_place(|| engine.close());
    if let Some(r) = recorder {
        r.finish()?;
    }
    tracing::info!(actor = %id, "actor stopped");
    result
}

/// One run as this actor serves it: what every step of the lease loop needs.
struct Serving<'a> {
    session: &'a zenoh::Session,
    keys: &'a Keys,
    cfg: &'a RunConfig,
    id: &'a str,
    engine: &'a Engine,
    /// Simulator slots (K).
    slots: usize,
    /// The newest adapters seen, and which the policy holds.
    adapters: &'a Arc<Mutex<Adapters>>,
    /// Wakes an idle actor: work entered the queue, or an adapter arrived.
    wake: &'a Notify,
    leases: LeaseClient,
    shutdown: &'a Shutdown,
}

impl Serving<'_> {
    /// Whether this actor's policy lets a tail be filled (`Engine::rows_independent`); where
    /// it does not, says so once (in `said`) and the run goes on with its tails empty.
    fn rows_independent(&self, said: &mut bool) -> Result<bool> {
        let independent = self.engine.rows_independent()?;
        if independent == Some(false) && !*said {
            *said = true;
            tracing::warn!(
                actor = %self.id,
                "actors.fill_tail: not filling tails. This policy's batch rows come out different at another \
                 place in the batch (the CPU's kernels round a row by its alignment), so an episode sharing a \
                 filled tail would depend on timing and a seeded run would not repeat; each work item runs alone"
            );
        }
        Ok(independent == Some(true))
    }

    /// Leases work until the run finishes or `shutdown` is raised: each item after the
    /// policy holds the adapter version it names, its episodes published as they end, its
    /// lease renewed while it runs and completed with its last episode (handed back when
    /// stopped or failed). With `actors.fill_tail`, envs the item leaves idle run the next
    /// lease's episodes when that item runs the same way ([`tail`]).
    async fn serve(&self, recorder: &mut Option<Recorder>) -> Result<()> {
        let (id, engine, latest, shutdown) = (self.id, self.engine, self.adapters, self.shutdown);
        // Leases this actor completed and the coordinator acknowledged: its share of the run's
        // work, in the log line that ends it.
        let mut completed = 0u64;
        // Tails filled from a second lease, for the log line that ends the run.
        let mut filled = 0u64;
        // A lease taken at a tail that could not join that run: the next item to run.
        let mut next: Option<Held> = None;
        // Said once: this policy's rows depend on their place in the batch, so tails stay empty.
        let mut said_rows = false;
        let max_held = self.cfg.actors.max_leases_per_actor as usize;
        while !shutdown.requested() {
            let first = match next.take() {
                Some(h) => h,
                None => {
                    let Some(reply) = self.leases.lease().await? else {
                        tokio::time::sleep(Duration::from_millis(500)).await;
                        continue;
                    };
                    match reply {
                        WorkReply::Lease(l) => {
                            latest
                                .lock()
                                .unwrap()
                                .vouch(l.item.epoch, l.item.min_policy_version.max(l.item.trains_version));
                            Held::new(l, None)
                        }
                        WorkReply::Idle { retry_ms } => {
                            // Idle: swap in a newer adapter now rather than at the next lease.
                            if latest.lock().unwrap().newer() {
                                self.swap_in().await?;
                            }
                            // Until work is announced (or an adapter arrives); the retry bounds a lost notice.
                            tokio::select! {
                                _ = self.wake.notified() => {}
                                _ = tokio::time::sleep(Duration::from_millis(retry_ms.clamp(10, 2000))) => {}
                                _ = shutdown.wait() => {}
                            }
                            continue;
                        }
                        WorkReply::Finished => {
                            tracing::info!(actor = %id, leases_completed = completed, tails_filled = filled, "run finished");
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
                    }
                }
            };
            let item = first.lease.item.clone();
            tracing::debug!(actor = %id, lease = first.lease.lease_id, work = item.work_id, task = %item.task, kind = ?item.kind, "leased");
            // The coordinator's lease names the versions the learner told it: adapters up to
            // them may act, and any beyond wait until a lease names them.
            if !self.ensure_version(item.epoch, item.min_policy_version).await? {
                self.leases.release(&first.close().await).await;
                break;
            }
            let (acting, slot) = {
                let a = latest.lock().unwrap();
                (a.version(item.epoch).unwrap_or(0), item.adapter_slot.clone().unwrap_or_else(|| a.current_slot()))
            };
            tokio::task::block_in_place(|| engine.use_slot(&slot))?;
            let instruction = engine.instruction(&item.task)?;
            // Evaluation episodes keep their frames only when they are recorded (for videos).
            let scope = recorder.as_ref().map(|r| r.scope);
            let recorded = |e: &proto::msg::EpisodeSpec| scope.is_some_and(|s| s.takes(true, e.init_state));
            let keeps_obs = |i: &WorkItem| i.kind == WorkKind::Train || i.episodes.iter().any(recorded);
            let keep_obs = keeps_obs(&item);
            let opts = RunOptions { greedy: item.kind == WorkKind::Eval, keep_obs, slots: self.slots };
            let publisher =
                Publisher { session: self.session, keys: self.keys, id, group_size: self.cfg.grpo.group_size };
            let rt = tokio::runtime::Handle::current();
            let first = first.renewed(|l| self.leases.renew_while_working(l));
            let holding = RefCell::new(Holding::new(max_held));
            holding.borrow_mut().hold(first);
            let next_cell: RefCell<Option<Held>> = RefCell::new(None);
            let mut publish = |ep: Episode| -> Result<()> {
                let episode = ep.spec.episode_id;
                {
                    let h = holding.borrow();
                    let lease = h.lease_of(episode).ok_or_else(|| anyhow!("episode {episode} is of no lease held"))?;
                    publisher.episode(lease, &instruction, acting, ep, recorder)?;
                }
                if let Some(done) = holding.borrow_mut().published(episode) {
                    let lease = rt.block_on(done.close());
                    completed += rt.block_on(self.leases.complete(&lease))? as u64;
                }
                Ok(())
            };
            let mut asked: Option<Instant> = None;
            let mut refill = || -> Result<Vec<EpisodeSpec>> {
                let fill = self.cfg.actors.fill_tail && holding.borrow().room() && next_cell.borrow().is_none();
                if !fill
                    || asked.is_some_and(|t| t.elapsed() < REFILL_EVERY)
                    || !self.rows_independent(&mut said_rows)?
                {
                    return Ok(vec![]);
                }
                asked = Some(Instant::now());
                let Ok(Some(WorkReply::Lease(l))) = rt.block_on(self.leases.lease()) else {
                    return Ok(vec![]);
                };
                latest.lock().unwrap().vouch(l.item.epoch, l.item.min_policy_version.max(l.item.trains_version));
                let renewals = Some(self.leases.renew_while_working(&l));
                let joined = tail::joins(&item, acting, &l.item, keep_obs || !keeps_obs(&l.item));
                tracing::debug!(lease = l.lease_id, work = l.item.work_id, joined, "leased at a tail");
                if !joined {
                    *next_cell.borrow_mut() = Some(Held::new(l, renewals));
                    return Ok(vec![]);
                }
                filled += 1;
                let specs = l.item.episodes.clone();
                holding.borrow_mut().hold(Held::new(l, renewals));
                Ok(specs)
            };
            let done = tokio::task::block_in_place(|| {
                episodes::run(
                    engine,
                    &item.task,
                    &item.episodes,
                    opts,
                    &|| shutdown.requested(),
                    &mut publish,
                    &mut refill,
                )
            });
            next = next_cell.into_inner();
            let rest = holding.into_inner().rest();
            if let Err(e) = &done {
                tracing::error!(work = item.work_id, error = %e, "work item failed; handing its leases back");
            }
            for h in rest {
                // Every episode of a finished run was published: a lease left is a failed or stopped one's.
                self.leases.release(&h.close().await).await;
            }
            match done {
                Ok(Some(_)) => {}
                Ok(None) => break,
                Err(_) => tokio::time::sleep(Duration::from_secs(1)).await,
            }
        }
        if let Some(h) = next.take() {
            self.leases.release(&h.close().await).await;
        }
        tracing::info!(actor = %id, leases_completed = completed, tails_filled = filled, "stopped serving");
        Ok(())
    }

    /// Loads every newer adapter into the policy (between episodes) until the policy holds at
    /// least version `min` of incarnation `epoch`, asking the learner's `adapter/latest` when
    /// the topic has not brought one. False when told to stop while waiting.
    async fn ensure_version(&self, epoch: Epoch, min: u64) -> Result<bool> {
        let adapters = self.adapters;
        loop {
            let known = adapters.lock().unwrap().known(epoch);
            if known.is_none_or(|v| v < min) {
                for bytes in
                    net::request_all(self.session, &self.keys.adapter_latest(), vec![], Duration::from_secs(2)).await?
                {
                    match decode::<AdapterVersion>(&bytes) {
                        Ok(a) => adapters.lock().unwrap().offer(a),
                        Err(e) => tracing::warn!(error = %e, "undecodable adapter from adapter/latest"),
                    }
                }
            }
            self.swap_in().await?;
            if adapters.lock().unwrap().version(epoch).is_some_and(|v| v >= min) {
                return Ok(true);
            }
            if self.shutdown.requested() {
                return Ok(false);
            }
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    }

    /// Loads every adapter newer than its slot holds into the policy (between episodes).
    async fn swap_in(&self) -> Result<()> {
        let (adapters, engine, id) = (self.adapters, self.engine, self.id);
        let pending = adapters.lock().unwrap().pending();
        for a in pending {
            if let Err(e) = tokio::task::block_in_place(|| {
                engine.set_adapter(&a.safetensors, &a.config_json, &a.slot, &a.base_delta)
            }) {
                // Not the learner's (a forged or corrupted frame): the policy keeps what it has,
                // and the learner's own adapter is asked for again.
                let refused = adapters.lock().unwrap().refuse(&a);
                tracing::warn!(epoch = a.epoch, version = a.version, slot = %a.slot, refused, error = %format!("{e:#}"), "refused an adapter that does not load; the policy keeps the one it has");
                continue;
            }
            adapters.lock().unwrap().loaded.insert(a.slot.clone(), (a.epoch, a.version));
            tracing::debug!(epoch = a.epoch, version = a.version, slot = %a.slot, "adapter swapped in");
            let event = serde_json::json!({"event": "adapter_applied", "actor": id, "epoch": a.epoch, "version": a.version, "slot": a.slot, "time_ms": runtime::now_ms()});
            if let Err(e) = self.session.put(self.keys.actor_metrics(id), event.to_string()).await {
                tracing::warn!(error = %e, "publishing adapter_applied");
            }
        }
        Ok(())
    }
}
