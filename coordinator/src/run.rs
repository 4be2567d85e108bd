//! `coordinator start`: one run, from the base model's evaluation to the last stage's row.
//!
//! For each stage: tell the learner which task(s) it trains, hand out GRPO groups round by
//! round (a round is `groups_per_update` groups for the current adapter version; the next
//! round waits for the learner's next version, which keeps training on-policy), end the
//! stage (the learner saves its adapter), evaluate every training and held-out task on its
//! fixed initial states, and record the row.

use crate::metrics::SuccessMatrix;
use crate::queue::WorkQueue;
use crate::spawn::{self, Child};
use crate::suites::{self, Plan};
use anyhow::{anyhow, bail, Context, Result};
use proto::config::{Method, RunConfig};
use proto::keys::{Keys, ROLE_ACTOR, ROLE_LEARNER};
use proto::msg::*;
use proto::{decode, encode};
use runtime::alive::{self, AliveSet, Change};
use runtime::{net, shutdown::Shutdown};
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, HashMap};
use std::io::{IsTerminal, Write};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// `coordinator start` flags.
#[derive(Debug, Clone, Default)]
pub struct StartOptions {
    /// Run config.
    pub config: Option<PathBuf>,
    /// `--set` overrides.
    pub overrides: Vec<String>,
    /// Local actors (None: the config's, else one per core).
    pub actors: Option<u32>,
    /// Simulators per actor.
    pub envs_per_actor: Option<u32>,
    /// Router endpoint.
    pub listen: Option<String>,
    /// Run directory (default `runs/{run}`).
    pub run_dir: Option<PathBuf>,
    /// Seed.
    pub seed: Option<u64>,
    /// Continue the run in this directory.
    pub resume: Option<PathBuf>,
}

/// What `--resume` needs: written after the base evaluation and after every stage.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct RunState {
    /// Stages whose row is recorded (0: only the base evaluation).
    pub stages_done: u32,
    /// Whether the base evaluation is recorded.
    pub base_done: bool,
    /// The matrix so far.
    pub matrix: SuccessMatrix,
    /// Next episode id.
    pub next_episode: u64,
    /// Next work id.
    pub next_work: u64,
    /// The run is complete.
    pub finished: bool,
}

/// What the fabric handlers share with the stage loop.
struct Shared {
    queue: WorkQueue,
    actors: AliveSet,
    learner_alive: bool,
    version: u64,
    eval: HashMap<u64, EvalResult>,
    eval_errors: u64,
    bad_frames: u64,
    recent_return: Option<f64>,
    train_episodes_done: u64,
}

/// Everything a running coordinator holds.
struct Run {
    cfg: RunConfig,
    keys: Keys,
    dir: PathBuf,
    plan: Plan,
    session: zenoh::Session,
    shared: Arc<Mutex<Shared>>,
    state: RunState,
    shutdown: Shutdown,
    children: Vec<Child>,
    metrics_log: std::fs::File,
    progress: Progress,
}

fn hash_seed(parts: &[u64]) -> u64 {
    // SplitMix64 over the parts: reproducible seeds for (run seed, stage, round, index).
    let mut h: u64 = 0x9E37_79B9_7F4A_7C15;
    for &p in parts {
        h ^= p.wrapping_add(0x9E37_79B9_7F4A_7C15).wrapping_add(h << 6).wrapping_add(h >> 2);
        h = (h ^ (h >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        h = (h ^ (h >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        h ^= h >> 31;
    }
    h
}

fn task_hash(task: &str) -> u64 {
    task.bytes().fold(1469598103934665603u64, |h, b| (h ^ b as u64).wrapping_mul(1099511628211))
}

/// Resolves the config and the plan without starting anything (`coordinator check`).
pub fn check(config: &Path, overrides: &[String]) -> Result<(RunConfig, Plan)> {
    let cfg = RunConfig::load(config, overrides)?;
    let cat = suites::catalogue(&spawn::bin_dir().join("actor"), &cfg.actors.python, &cfg.suite.name)?;
    let plan = suites::plan(&cfg, &cat)?;
    Ok((cfg, plan))
}

/// Runs (or resumes) a run; returns its directory.
pub async fn start(o: StartOptions) -> Result<PathBuf> {
    let shutdown = Shutdown::install();
    let (cfg, dir, state) = match &o.resume {
        Some(dir) => {
            let cfg = RunConfig::load(&dir.join("config.toml"), &o.overrides)?;
            let state: RunState = serde_json::from_str(
                &std::fs::read_to_string(dir.join("state.json")).with_context(|| format!("{}/state.json: nothing to resume", dir.display()))?,
            )?;
            if state.finished {
                bail!("run {} is already complete", dir.display());
            }
            let mut cfg = cfg;
            if let Some(n) = o.actors {
                cfg.actors.count = Some(n);
            }
            if let Some(l) = &o.listen {
                cfg.zenoh.listen = vec![l.clone()];
            }
            tracing::info!(stages_done = state.stages_done, dir = %dir.display(), "resuming");
            (cfg, dir.clone(), state)
        }
        None => {
            let path = o.config.as_ref().ok_or_else(|| anyhow!("coordinator start CONFIG"))?;
            let mut cfg = RunConfig::load(path, &o.overrides)?;
            if let Some(s) = o.seed {
                cfg.run.seed = s;
            }
            if let Some(n) = o.actors {
                cfg.actors.count = Some(n);
            }
            if let Some(k) = o.envs_per_actor {
                cfg.actors.envs_per_actor = k;
            }
            if let Some(l) = &o.listen {
                cfg.zenoh.listen = vec![l.clone()];
            }
            let dir = o.run_dir.clone().unwrap_or_else(|| PathBuf::from("runs").join(&cfg.run.name));
            if dir.join("state.json").exists() {
                // A fresh start never mixes with an earlier run's files: keep those aside.
                let aside = PathBuf::from(format!("{}.old-{}", dir.display(), runtime::now_ms()));
                std::fs::rename(&dir, &aside)?;
                tracing::warn!(old = %aside.display(), "the run directory held an earlier run; moved it aside (use --resume to continue it)");
            }
            (cfg, dir, RunState::default())
        }
    };
    let cat = suites::catalogue(&spawn::bin_dir().join("actor"), &cfg.actors.python, &cfg.suite.name)?;
    let plan = suites::plan(&cfg, &cat)?;
    std::fs::create_dir_all(dir.join("plots"))?;
    std::fs::create_dir_all(dir.join("adapters"))?;
    std::fs::create_dir_all(dir.join("recordings"))?;
    std::fs::write(dir.join("config.toml"), cfg.to_toml())?;
    let keys = Keys::new(&cfg.run.name);
    let session = net::open(&net::NetOptions {
        router: true,
        listen: cfg.zenoh.listen.clone(),
        connect: vec![],
        multicast_scouting: cfg.zenoh.multicast_scouting,
    })
    .await?;
    let shared = Arc::new(Mutex::new(Shared {
        queue: WorkQueue::new(Duration::from_secs(cfg.actors.lease_timeout_s)),
        actors: AliveSet::default(),
        learner_alive: false,
        version: 0,
        eval: HashMap::new(),
        eval_errors: 0,
        bad_frames: 0,
        recent_return: None,
        train_episodes_done: 0,
    }));
    let metrics_log = std::fs::OpenOptions::new().create(true).append(true).open(dir.join("metrics.jsonl"))?;
    let mut run = Run {
        progress: Progress::new(plan.train.len()),
        cfg,
        keys,
        dir: dir.clone(),
        plan,
        session,
        shared,
        state,
        shutdown,
        children: vec![],
        metrics_log,
    };
    run.serve().await?;
    let result = run.main().await;
    if let Err(e) = &result {
        tracing::error!(error = %format!("{e:#}"), "run failed");
    }
    run.stop().await;
    result.map(|_| dir)
}

impl Run {
    /// Declares the queryables and subscribers, then starts the learner and local actors.
    async fn serve(&mut self) -> Result<()> {
        let err = |e: zenoh::Error| anyhow!("{e}");
        // Config for actors that join with only --connect.
        let cfg_q = self.session.declare_queryable(self.keys.config()).await.map_err(err)?;
        let text = self.cfg.to_toml();
        tokio::spawn(async move {
            while let Ok(q) = cfg_q.recv_async().await {
                let _ = q.reply(q.key_expr().clone(), text.clone()).await;
            }
        });
        // Work leases.
        let work_q = self.session.declare_queryable(self.keys.work()).await.map_err(err)?;
        let shared = self.shared.clone();
        let group = self.cfg.grpo.group_size as u64;
        tokio::spawn(async move {
            while let Ok(q) = work_q.recv_async().await {
                let reply = match q.payload().map(|p| decode::<WorkRequest>(&p.to_bytes())) {
                    Some(Ok(req)) => handle_work(&mut shared.lock().unwrap(), req, group),
                    Some(Err(e)) => {
                        shared.lock().unwrap().bad_frames += 1;
                        tracing::warn!(error = %e, "dropped a bad frame on work");
                        WorkReply::Rejected { reason: e.to_string() }
                    }
                    None => WorkReply::Rejected { reason: "empty work request".into() },
                };
                let _ = q.reply(q.key_expr().clone(), encode(&reply)).await;
            }
        });
        // Evaluation results.
        let sub = self.session.declare_subscriber(self.keys.eval_all()).await.map_err(err)?;
        let shared = self.shared.clone();
        tokio::spawn(async move {
            while let Ok(s) = sub.recv_async().await {
                let mut sh = shared.lock().unwrap();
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
        // Adapter versions (only the header matters here).
        let sub = self.session.declare_subscriber(self.keys.adapter()).await.map_err(err)?;
        let shared = self.shared.clone();
        tokio::spawn(async move {
            while let Ok(s) = sub.recv_async().await {
                if let Ok(a) = decode::<AdapterVersion>(&s.payload().to_bytes()) {
                    let mut sh = shared.lock().unwrap();
                    sh.version = sh.version.max(a.version);
                }
            }
        });
        // The learner's and actors' metrics: recent success for the progress line, every event
        // copied to metrics.jsonl.
        let sub = self.session.declare_subscriber(self.keys.metrics("learner")).await.map_err(err)?;
        let actor_sub = self.session.declare_subscriber(self.keys.metrics("actor/*")).await.map_err(err)?;
        let mut log = self.metrics_log.try_clone()?;
        tokio::spawn(async move {
            while let Ok(s) = actor_sub.recv_async().await {
                if let Ok(v) = serde_json::from_slice::<serde_json::Value>(&s.payload().to_bytes()) {
                    let _ = writeln!(log, "{v}");
                }
            }
        });
        let shared = self.shared.clone();
        let mut log = self.metrics_log.try_clone()?;
        tokio::spawn(async move {
            while let Ok(s) = sub.recv_async().await {
                let bytes = s.payload().to_bytes();
                if let Ok(v) = serde_json::from_slice::<serde_json::Value>(&bytes) {
                    shared.lock().unwrap().recent_return = v["mean_return"].as_f64();
                    let _ = writeln!(log, "{v}");
                }
            }
        });
        // Liveliness.
        let mut actors = alive::watch(&self.session, &self.keys, ROLE_ACTOR).await?;
        let shared = self.shared.clone();
        tokio::spawn(async move {
            while let Some(c) = actors.recv().await {
                let mut sh = shared.lock().unwrap();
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
        let mut learners = alive::watch(&self.session, &self.keys, ROLE_LEARNER).await?;
        let shared = self.shared.clone();
        tokio::spawn(async move {
            while let Some(c) = learners.recv().await {
                shared.lock().unwrap().learner_alive = matches!(c, Change::Joined(_));
            }
        });
        let _token = Box::leak(Box::new(alive::declare(&self.session, &self.keys, "coordinator", "coordinator").await?));
        // Lease deadlines.
        let shared = self.shared.clone();
        tokio::spawn(async move {
            loop {
                tokio::time::sleep(Duration::from_millis(500)).await;
                for (lease, work, actor) in shared.lock().unwrap().queue.expire(Instant::now()) {
                    tracing::warn!(lease, work, actor = %actor, "lease expired; work goes back to the queue");
                }
            }
        });
        self.spawn_children().await
    }

    /// Builds the base policy if it is missing (one time, cached), before any actor needs it.
    async fn pretrain(&mut self, cfg_path: &str, logs: &Path) -> Result<()> {
        let mut child = spawn::start("learner", "pretrain", &["pretrain".into(), "--config".into(), cfg_path.into()], logs)?;
        tracing::info!(log = %child.log.display(), "preparing the base policy (built once, then cached in .cache/base)");
        loop {
            tokio::select! {
                status = child.proc.wait() => {
                    let status = status?;
                    if !status.success() {
                        bail!("building the base policy failed ({status}); see {}", child.log.display());
                    }
                    return Ok(());
                }
                _ = self.shutdown.wait() => {
                    spawn::terminate(&child);
                    bail!("interrupted while building the base policy");
                }
            }
        }
    }

    async fn spawn_children(&mut self) -> Result<()> {
        let connect = self.connect_endpoint();
        let logs = self.dir.join("logs");
        let cfg_path = self.dir.join("config.toml").to_string_lossy().to_string();
        self.pretrain(&cfg_path, &logs).await?;
        let mut args = vec!["--connect".into(), connect.clone(), "--config".into(), cfg_path.clone(), "--run-dir".into(), self.dir.to_string_lossy().to_string()];
        if self.state.stages_done > 0 {
            args.push("--from-checkpoint".into());
            args.push(self.dir.join("learner").join(format!("stage-{}", self.state.stages_done)).to_string_lossy().to_string());
        }
        self.children.push(spawn::start("learner", "learner", &args, &logs)?);
        let n = self.cfg.actors.count.unwrap_or_else(|| std::thread::available_parallelism().map(|n| n.get() as u32).unwrap_or(1));
        for i in 0..n {
            let mut args = vec!["--connect".into(), connect.clone(), "--config".into(), cfg_path.clone(), "--id".into(), format!("local-{i}")];
            args.extend(["--envs".into(), self.cfg.actors.envs_per_actor.to_string()]);
            args.extend(["--record-dir".into(), self.dir.join("recordings").to_string_lossy().to_string()]);
            self.children.push(spawn::start("actor", &format!("actor-{i}"), &args, &logs)?);
        }
        Ok(())
    }

    /// Where local children connect: the first listen endpoint, 0.0.0.0 made loopback.
    fn connect_endpoint(&self) -> String {
        let ep = self.cfg.zenoh.listen.first().cloned().unwrap_or_else(|| "tcp/127.0.0.1:7447".into());
        ep.replace("0.0.0.0", "127.0.0.1").replace("[::]", "[::1]")
    }

    async fn main(&mut self) -> Result<()> {
        self.wait_for_learner().await?;
        if !self.state.base_done {
            self.state.next_episode = self.state.next_episode.max(1);
            let (s0, h0) = self.evaluate(0).await?;
            self.state.matrix = SuccessMatrix { tasks: self.plan.train.clone(), held_out: self.plan.held_out.clone(), s0, h0, ..Default::default() };
            self.state.base_done = true;
            self.record_row(0)?;
        }
        let stages: Vec<Vec<String>> = if self.cfg.run.method == Method::Multitask {
            vec![self.plan.train.clone()]
        } else {
            self.plan.train.iter().map(|t| vec![t.clone()]).collect()
        };
        self.progress.stages = stages.len();
        for (i, tasks) in stages.iter().enumerate() {
            let stage = i as u32 + 1;
            if stage <= self.state.stages_done {
                continue;
            }
            self.learner(LearnerCommand::BeginStage { stage, tasks: tasks.clone() }).await?;
            self.train(stage, tasks).await?;
            let dir = self.dir.join("adapters").join(format!("stage-{stage}"));
            self.learner(LearnerCommand::EndStage { stage, dir: dir.to_string_lossy().to_string() }).await?;
            let (s, h) = self.evaluate(stage).await?;
            self.state.matrix.s.push(s);
            self.state.matrix.h.push(h);
            self.state.stages_done = stage;
            self.record_row(stage)?;
        }
        self.state.finished = true;
        self.save_state()?;
        self.progress.finish();
        crate::report::write(&self.dir, &self.cfg, &self.state.matrix)?;
        let m = &self.state.matrix.metrics;
        let fmt = |v: Option<f64>| v.map(|x| format!("{x:.3}")).unwrap_or_else(|| "null".into());
        println!(
            "run {} complete: AVG {} (ΔAVG {}), NBT {}, FWT {}, ZS {} (ΔZS {})\nreport: {}",
            self.cfg.run.name, fmt(m.avg), fmt(m.d_avg), fmt(m.nbt), fmt(m.fwt), fmt(m.zs), fmt(m.d_zs),
            self.dir.join("report.md").display()
        );
        Ok(())
    }

    async fn wait_for_learner(&mut self) -> Result<()> {
        let start = Instant::now();
        loop {
            self.check_children()?;
            if self.shared.lock().unwrap().learner_alive {
                if let Ok(LearnerReply::Ok { version, .. }) = self.learner_once(LearnerCommand::Ping).await {
                    let mut sh = self.shared.lock().unwrap();
                    sh.version = sh.version.max(version);
                    return Ok(());
                }
            }
            self.interrupted()?;
            if start.elapsed() > Duration::from_secs(1800) {
                bail!("no learner after 30 minutes; see {}", self.dir.join("logs/learner.log").display());
            }
            self.status("starting", 0, "", 0, 0);
            tokio::time::sleep(Duration::from_millis(200)).await;
        }
    }

    fn check_children(&mut self) -> Result<()> {
        for c in self.children.iter_mut() {
            if let Ok(Some(status)) = c.proc.try_wait() {
                if c.name == "learner" {
                    bail!("the learner exited ({status}); see {}", c.log.display());
                }
            }
        }
        Ok(())
    }

    fn interrupted(&self) -> Result<()> {
        if self.shutdown.requested() {
            bail!("interrupted; resume with `coordinator start --resume {}`", self.dir.display());
        }
        Ok(())
    }

    async fn learner_once(&self, cmd: LearnerCommand) -> Result<LearnerReply> {
        let bytes = net::request(&self.session, &self.keys.learner_control(), encode(&cmd), Duration::from_secs(600))
            .await?
            .ok_or_else(|| anyhow!("the learner did not answer {cmd:?}"))?;
        Ok(decode::<LearnerReply>(&bytes)?)
    }

    async fn learner(&mut self, cmd: LearnerCommand) -> Result<()> {
        match self.learner_once(cmd.clone()).await? {
            LearnerReply::Ok { .. } => Ok(()),
            LearnerReply::Error { reason } => bail!("learner failed {cmd:?}: {reason}"),
        }
    }

    fn next_ids(&mut self, n: usize) -> (u64, Vec<u64>) {
        let work = self.state.next_work;
        self.state.next_work += 1;
        let ids = (0..n as u64).map(|i| self.state.next_episode + i).collect();
        self.state.next_episode += n as u64;
        (work, ids)
    }

    /// Trains stage `stage` on `tasks`: rounds of `groups_per_update` groups.
    async fn train(&mut self, stage: u32, tasks: &[String]) -> Result<()> {
        let g = self.cfg.grpo.group_size;
        let u = self.cfg.grpo.groups_per_update;
        let budget: u32 = tasks.iter().map(|t| self.cfg.episodes_for(t)).sum();
        let rounds = budget.div_ceil(g * u).max(1);
        let started = Instant::now();
        self.shared.lock().unwrap().train_episodes_done = 0;
        for round in 0..rounds {
            let version = self.shared.lock().unwrap().version;
            for i in 0..u {
                let task = &tasks[((round * u + i) as usize) % tasks.len()];
                let n_init = self.plan.n_init[task];
                let pool = match self.cfg.stage.train_init_states { 0 => n_init, k => k.min(n_init) };
                let seed = hash_seed(&[self.cfg.run.seed, stage as u64, round as u64, i as u64]);
                let init_state = (seed % pool as u64) as u32;
                let (work_id, ids) = self.next_ids(g as usize);
                let episodes = ids.iter().enumerate().map(|(k, &episode_id)| EpisodeSpec { episode_id, init_state, seed: hash_seed(&[seed, k as u64]) }).collect();
                // DWE trains one adapter per task; every other method trains the current one.
                let adapter_slot = (self.cfg.run.method == Method::Dwe).then(|| task.clone());
                let item = WorkItem { work_id, kind: WorkKind::Train, stage, task: task.clone(), episodes, min_policy_version: version, adapter_slot };
                self.shared.lock().unwrap().queue.push(item);
            }
            // The round is over when the learner has published the next version.
            loop {
                self.check_children()?;
                self.interrupted()?;
                let (v, alive) = {
                    let sh = self.shared.lock().unwrap();
                    (sh.version, sh.learner_alive)
                };
                if v > version {
                    break;
                }
                if !alive {
                    bail!("the learner is gone; see {}", self.dir.join("logs/learner.log").display());
                }
                let done = self.shared.lock().unwrap().train_episodes_done;
                let eta = started.elapsed().as_secs_f64() / (done.max(1) as f64) * (budget as f64 - done as f64).max(0.0);
                self.status("train", stage, &tasks.join("+"), done, budget as u64);
                self.progress.show(stage, &tasks.join("+"), done, budget as u64, &self.shared.lock().unwrap(), eta);
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
        }
        Ok(())
    }

    /// Evaluates every training and held-out task on its fixed initial states.
    async fn evaluate(&mut self, stage: u32) -> Result<(Vec<f64>, Vec<f64>)> {
        let version = self.shared.lock().unwrap().version;
        let tasks: Vec<String> = self.plan.train.iter().chain(self.plan.held_out.iter()).cloned().collect();
        let mut expected: BTreeMap<String, Vec<u64>> = BTreeMap::new();
        for task in &tasks {
            let n_init = self.plan.n_init[task];
            let n = match self.cfg.stage.eval_init_states { 0 => n_init, k => k.min(n_init) };
            let states: Vec<u32> = (0..n).collect();
            for chunk in states.chunks(self.cfg.stage.eval_chunk as usize) {
                let (work_id, ids) = self.next_ids(chunk.len());
                let episodes = chunk
                    .iter()
                    .zip(&ids)
                    .map(|(&init_state, &episode_id)| EpisodeSpec { episode_id, init_state, seed: hash_seed(&[self.cfg.run.seed, task_hash(task), init_state as u64]) })
                    .collect();
                expected.entry(task.clone()).or_default().extend(&ids);
                let item = WorkItem { work_id, kind: WorkKind::Eval, stage, task: task.clone(), episodes, min_policy_version: version, adapter_slot: self.eval_slot(stage, task) };
                self.shared.lock().unwrap().queue.push(item);
            }
        }
        let total: usize = expected.values().map(Vec::len).sum();
        let started = Instant::now();
        loop {
            self.check_children()?;
            self.interrupted()?;
            let got = {
                let sh = self.shared.lock().unwrap();
                expected.values().flatten().filter(|id| sh.eval.contains_key(id)).count()
            };
            if got == total {
                break;
            }
            let eta = started.elapsed().as_secs_f64() / (got.max(1) as f64) * (total - got) as f64;
            self.status("eval", stage, "all tasks", got as u64, total as u64);
            self.progress.show_eval(stage, got, total, &self.shared.lock().unwrap(), eta);
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
        let sh = self.shared.lock().unwrap();
        let rate = |task: &String| {
            let ids = &expected[task];
            ids.iter().filter(|id| sh.eval[id].success).count() as f64 / ids.len() as f64
        };
        let s = self.plan.train.iter().map(rate).collect();
        let h = self.plan.held_out.iter().map(rate).collect();
        Ok((s, h))
    }

    /// DWE (paper, "Dynamic Weight Expansion"): training task j is evaluated with its own
    /// adapter once trained, tasks not trained yet and held-out tasks with the base model.
    /// Other methods: the current adapter.
    fn eval_slot(&self, stage: u32, task: &str) -> Option<String> {
        if self.cfg.run.method != Method::Dwe {
            return None;
        }
        let trained = self.plan.train.iter().take(stage as usize).any(|t| t == task);
        Some(if trained { task.to_string() } else { "base".to_string() })
    }

    /// Records stage `stage`'s row: matrix file, metrics stream, state.
    fn record_row(&mut self, stage: u32) -> Result<()> {
        let sequential = self.cfg.run.method != Method::Multitask;
        self.state.matrix.metrics = self.state.matrix.compute(sequential);
        let m = &self.state.matrix;
        let tmp = self.dir.join("success_matrix.json.tmp");
        std::fs::write(&tmp, serde_json::to_vec_pretty(m)?)?;
        std::fs::rename(&tmp, self.dir.join("success_matrix.json"))?;
        let (row, held) = if stage == 0 { (&m.s0, &m.h0) } else { (&m.s[stage as usize - 1], &m.h[stage as usize - 1]) };
        let event = serde_json::json!({
            "event": "row", "stage": stage, "tasks": m.tasks, "held_out": m.held_out,
            "success": row, "held_out_success": held, "metrics": m.metrics, "time_ms": runtime::now_ms(),
        });
        writeln!(self.metrics_log, "{event}")?;
        let publish = |key: String, v: String| self.session.put(key, v);
        let _ = futures_lite_block(publish(self.keys.metrics("row"), event.to_string()));
        let _ = futures_lite_block(publish(self.keys.metrics("success_matrix"), serde_json::to_string(m)?));
        self.progress.row(stage, row, held);
        self.save_state()
    }

    fn save_state(&self) -> Result<()> {
        let tmp = self.dir.join("state.json.tmp");
        std::fs::write(&tmp, serde_json::to_vec_pretty(&self.state)?)?;
        std::fs::rename(&tmp, self.dir.join("state.json"))?;
        Ok(())
    }

    fn status(&self, phase: &str, stage: u32, task: &str, done: u64, total: u64) {
        let sh = self.shared.lock().unwrap();
        let s = serde_json::json!({
            "run": self.cfg.run.name, "phase": phase, "stage": stage, "stages": self.progress.stages,
            "task": task, "episodes_done": done, "episodes_total": total, "recent_success": sh.recent_return,
            "policy_version": sh.version, "actors_alive": sh.actors.0.len(), "leases_out": sh.queue.out(),
            "pending": sh.queue.pending(), "bad_frames": sh.bad_frames, "time_ms": runtime::now_ms(),
        });
        drop(sh);
        let _ = futures_lite_block(self.session.put(self.keys.status(), s.to_string()));
    }

    /// Ends the run: actors are told Finished, the learner checkpoints and exits.
    async fn stop(&mut self) {
        self.shared.lock().unwrap().queue.finish();
        if self.state.finished || self.shutdown.requested() {
            if let Err(e) = self.learner_once(LearnerCommand::Shutdown).await {
                tracing::warn!(error = %e, "learner did not acknowledge shutdown");
            }
        }
        self.status(if self.state.finished { "done" } else { "stopped" }, self.state.stages_done, "", 0, 0);
        // Give actors a moment to hear Finished, then ask the rest to stop.
        tokio::time::sleep(Duration::from_millis(1500)).await;
        for c in &self.children {
            spawn::terminate(c);
        }
        spawn::reap(&mut self.children, 20).await;
        let _ = self.save_state();
    }
}

/// Resolves a Zenoh put builder synchronously (status and metrics are small).
fn futures_lite_block<T: zenoh::Wait>(b: T) -> <T as zenoh::Resolvable>::To {
    b.wait()
}

/// The coordinator's answer to one work request.
fn handle_work(sh: &mut Shared, req: WorkRequest, group: u64) -> WorkReply {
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

/// The live progress line (a terminal) or periodic log lines (otherwise).
struct Progress {
    stages: usize,
    tty: bool,
    last: Instant,
}

impl Progress {
    fn new(stages: usize) -> Self {
        Progress { stages, tty: std::io::stderr().is_terminal(), last: Instant::now() - Duration::from_secs(60) }
    }

    fn due(&mut self) -> bool {
        let every = if self.tty { Duration::from_millis(250) } else { Duration::from_secs(10) };
        if self.last.elapsed() >= every {
            self.last = Instant::now();
            true
        } else {
            false
        }
    }

    fn emit(&self, line: String) {
        if self.tty {
            eprint!("\r\x1b[2K{line}");
        } else {
            tracing::info!("{line}");
        }
    }

    fn show(&mut self, stage: u32, task: &str, done: u64, total: u64, sh: &Shared, eta: f64) {
        if self.due() {
            let recent = sh.recent_return.map(|r| format!("{r:.2}")).unwrap_or_else(|| "-".into());
            self.emit(format!(
                "stage {stage}/{} {task}: episodes {done}/{total}  recent success {recent}  policy v{}  actors {}  ETA {:.0}s",
                self.stages, sh.version, sh.actors.0.len(), eta
            ));
        }
    }

    fn show_eval(&mut self, stage: u32, got: usize, total: usize, sh: &Shared, eta: f64) {
        if self.due() {
            self.emit(format!("stage {stage}/{} evaluating: episodes {got}/{total}  policy v{}  actors {}  ETA {:.0}s", self.stages, sh.version, sh.actors.0.len(), eta));
        }
    }

    fn row(&mut self, stage: u32, row: &[f64], held: &[f64]) {
        if self.tty {
            eprintln!();
        }
        let f = |v: &[f64]| v.iter().map(|x| format!("{x:.2}")).collect::<Vec<_>>().join(" ");
        tracing::info!(stage, "row recorded: train [{}] held-out [{}]", f(row), f(held));
    }

    fn finish(&mut self) {
        if self.tty {
            eprintln!();
        }
    }
}
