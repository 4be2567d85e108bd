//! The coordinator's side of the fabric: it answers `config` and `work`, listens to
//! evaluation results, adapter versions, metrics and liveliness, and expires leases. Each
//! handler is a task owned by [`Fabric`], which stops and awaits them all at shutdown; what
//! they learn lands in [`Shared`], which the stage loop reads.

use crate::queue::WorkQueue;
use crate::state::MetricsLog;
use anyhow::{anyhow, Result};
use proto::config::RunConfig;
use proto::keys::{Keys, ROLE_ACTOR, ROLE_COORDINATOR, ROLE_LEARNER};
use proto::msg::*;
use proto::{decode, encode};
use runtime::alive::{self, AliveSet, Change};
use runtime::shutdown::Tasks;
use std::collections::{BTreeMap, HashMap};
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// What the fabric handlers share with the stage loop.
pub struct Shared {
    /// Work waiting, leased and done.
    pub queue: WorkQueue,
    /// Actors whose liveliness token is up.
    pub actors: AliveSet,
    /// Whether the learner's liveliness token is up.
    pub learner_alive: bool,
    /// The newest adapter version heard.
    pub version: u64,
    /// Evaluation results by episode id (the first result of an episode counts).
    pub eval: HashMap<u64, EvalResult>,
    /// Evaluation episodes whose simulator raised (counted as failures).
    pub eval_errors: u64,
    /// Frames that did not decode.
    pub bad_frames: u64,
    /// The success rate of the learner's latest update (for the progress line and status).
    pub recent_success: Option<f64>,
    /// Training episodes completed in the current stage.
    pub train_episodes_done: u64,
    /// The latest actor that reported it could not start, and why.
    pub actor_failure: Option<String>,
}

impl Shared {
    /// Nothing heard yet; leases last `lease_timeout`.
    pub fn new(lease_timeout: Duration) -> Self {
        Shared {
            queue: WorkQueue::new(lease_timeout),
            actors: AliveSet::default(),
            learner_alive: false,
            version: 0,
            eval: HashMap::new(),
            eval_errors: 0,
            bad_frames: 0,
            recent_success: None,
            train_episodes_done: 0,
            actor_failure: None,
        }
    }
}

/// The running handlers, the state they fill and the coordinator's liveliness token.
pub struct Fabric {
    /// What the handlers learn.
    pub shared: Arc<Mutex<Shared>>,
    tasks: Tasks,
    token: Option<zenoh::liveliness::LivelinessToken>,
}

impl Fabric {
    /// Declares the queryables and subscribers of run `cfg` and starts their handlers;
    /// `blobs` (hash → file) are the artefacts this coordinator owns (the base checkpoint).
    pub async fn serve(session: &zenoh::Session, keys: &Keys, cfg: &RunConfig, log: &MetricsLog, blobs: BTreeMap<String, PathBuf>) -> Result<Fabric> {
        let err = |e: zenoh::Error| anyhow!("{e}");
        let shared = Arc::new(Mutex::new(Shared::new(Duration::from_secs(cfg.actors.lease_timeout_s))));
        let mut tasks = Tasks::new();

        // The resolved config, for actors that join with only --connect.
        let config_q = session.declare_queryable(keys.config()).await.map_err(err)?;
        let text = cfg.to_toml();
        tasks.spawn("config", async move {
            while let Ok(q) = config_q.recv_async().await {
                let _ = q.reply(q.key_expr().clone(), text.clone()).await;
            }
        });

        // Artefacts, for machines that lack them.
        tasks.spawn("blob", runtime::artefact::serve(session, keys, blobs).await?);

        // Work leases.
        let work_q = session.declare_queryable(keys.work()).await.map_err(err)?;
        let sh = shared.clone();
        let group = cfg.grpo.group_size as u64;
        tasks.spawn("work", async move {
            while let Ok(q) = work_q.recv_async().await {
                let reply = match q.payload().map(|p| decode::<WorkRequest>(&p.to_bytes())) {
                    Some(Ok(req)) => handle_work(&mut sh.lock().unwrap(), req, group),
                    Some(Err(e)) => {
                        sh.lock().unwrap().bad_frames += 1;
                        tracing::warn!(error = %e, "dropped a bad frame on work");
                        WorkReply::Rejected { reason: e.to_string() }
                    }
                    None => WorkReply::Rejected { reason: "empty work request".into() },
                };
                let _ = q.reply(q.key_expr().clone(), encode(&reply)).await;
            }
        });

        // Evaluation results.
        let eval_sub = session.declare_subscriber(keys.eval_all()).await.map_err(err)?;
        let sh = shared.clone();
        tasks.spawn("eval", async move {
            while let Ok(s) = eval_sub.recv_async().await {
                let mut sh = sh.lock().unwrap();
                match decode::<EvalResult>(&s.payload().to_bytes()) {
                    Ok(r) => {
                        if let Some(e) = &r.error {
                            sh.eval_errors += 1;
                            tracing::warn!(task = %r.task, episode = r.episode_id, actor = %r.actor, error = %e, "evaluation episode failed in the simulator (counted as a failure)");
                        }
                        sh.eval.entry(r.episode_id).or_insert(r);
                    }
                    Err(e) => {
                        sh.bad_frames += 1;
                        tracing::warn!(error = %e, "dropped a bad frame on eval/*");
                    }
                }
            }
        });

        // Adapter versions: only the header matters here.
        let adapter_sub = session.declare_subscriber(keys.adapter()).await.map_err(err)?;
        let sh = shared.clone();
        tasks.spawn("adapter", async move {
            while let Ok(s) = adapter_sub.recv_async().await {
                if let Ok(a) = decode::<AdapterVersion>(&s.payload().to_bytes()) {
                    let mut sh = sh.lock().unwrap();
                    sh.version = sh.version.max(a.version);
                }
            }
        });

        // The learner's and actors' metrics, every event copied to metrics.jsonl.
        let learner_sub = session.declare_subscriber(keys.metrics("learner")).await.map_err(err)?;
        let sh = shared.clone();
        let l = log.clone();
        tasks.spawn("metrics/learner", async move {
            while let Ok(s) = learner_sub.recv_async().await {
                if let Ok(v) = serde_json::from_slice::<serde_json::Value>(&s.payload().to_bytes()) {
                    sh.lock().unwrap().recent_success = v["success_rate"].as_f64();
                    l.append(&v);
                }
            }
        });
        let actor_sub = session.declare_subscriber(keys.actor_metrics_all()).await.map_err(err)?;
        let l = log.clone();
        let sh = shared.clone();
        tasks.spawn("metrics/actor", async move {
            while let Ok(s) = actor_sub.recv_async().await {
                if let Ok(v) = serde_json::from_slice::<serde_json::Value>(&s.payload().to_bytes()) {
                    if v["event"] == "actor_failed" {
                        let (actor, error) = (v["actor"].as_str().unwrap_or("?"), v["error"].as_str().unwrap_or("?"));
                        tracing::error!(actor, error, "an actor could not start");
                        sh.lock().unwrap().actor_failure = Some(format!("{actor}: {error}"));
                    }
                    l.append(&v);
                }
            }
        });

        // Liveliness: an actor that leaves hands its leases back.
        let mut actors = alive::watch(session, keys, ROLE_ACTOR).await?;
        let sh = shared.clone();
        tasks.spawn("alive/actor", async move {
            while let Some(c) = actors.recv().await {
                let mut sh = sh.lock().unwrap();
                sh.actors.apply(&c);
                match &c {
                    Change::Joined(id) => tracing::info!(actor = %id, alive = sh.actors.0.len(), "actor joined"),
                    Change::Left(id) => {
                        let back = sh.queue.actor_left(id);
                        tracing::warn!(actor = %id, requeued = back.len(), alive = sh.actors.0.len(), "actor left; its leases go back to the queue");
                    }
                }
            }
        });
        let mut learners = alive::watch(session, keys, ROLE_LEARNER).await?;
        let sh = shared.clone();
        tasks.spawn("alive/learner", async move {
            while let Some(c) = learners.recv().await {
                sh.lock().unwrap().learner_alive = matches!(c, Change::Joined(_));
            }
        });

        // Lease deadlines.
        let sh = shared.clone();
        tasks.spawn("lease expiry", async move {
            loop {
                tokio::time::sleep(Duration::from_millis(500)).await;
                for (lease, work, actor) in sh.lock().unwrap().queue.expire(Instant::now()) {
                    tracing::warn!(lease, work, actor = %actor, "lease expired; work goes back to the queue");
                }
            }
        });

        let token = alive::declare(session, keys, ROLE_COORDINATOR, ROLE_COORDINATOR).await?;
        Ok(Fabric { shared, tasks, token: Some(token) })
    }

    /// Stops every handler, waits for them, and drops the liveliness token.
    pub async fn shutdown(&mut self) {
        self.tasks.shutdown().await;
        self.token.take();
    }
}

/// The coordinator's answer to one work request.
pub fn handle_work(sh: &mut Shared, req: WorkRequest, group: u64) -> WorkReply {
    if sh.queue.is_finished() {
        return WorkReply::Finished;
    }
    match req {
        WorkRequest::Lease { actor } => match sh.queue.lease(&actor, Instant::now()) {
            Some(l) => {
                tracing::debug!(actor = %actor, lease = l.lease_id, work = l.item.work_id, task = %l.item.task, "lease");
                WorkReply::Lease(l)
            }
            None => WorkReply::Idle { retry_ms: 50 },
        },
        WorkRequest::Complete { actor, lease_id } => {
            if sh.queue.complete(&actor, lease_id) {
                sh.train_episodes_done += group;
                WorkReply::Ack
            } else {
                WorkReply::Rejected { reason: format!("lease {lease_id} is not out with {actor} (expired?)") }
            }
        }
        WorkRequest::Renew { actor, lease_id } => {
            if sh.queue.renew(&actor, lease_id, Instant::now()) {
                WorkReply::Ack
            } else {
                WorkReply::Rejected { reason: format!("lease {lease_id} is not out with {actor} (expired?)") }
            }
        }
        WorkRequest::Release { actor, lease_id } => {
            if sh.queue.release(&actor, lease_id) {
                tracing::info!(actor = %actor, lease = lease_id, "lease handed back");
                WorkReply::Ack
            } else {
                WorkReply::Rejected { reason: format!("lease {lease_id} is not out with {actor}") }
            }
        }
    }
}
