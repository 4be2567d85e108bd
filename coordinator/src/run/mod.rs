//! `coordinator start`: one run, from the base model's evaluation to the last stage's row.
//!
//! For each stage: tell the learner which task(s) it trains, hand out GRPO groups round by
//! round (a round is `groups_per_update` groups for the current adapter version; the next
//! round waits for the learner's next version, which keeps training on-policy), end the
//! stage (the learner saves its adapter), evaluate every training and held-out task on its
//! fixed initial states, and record the row.

mod evaluation;
mod learner_link;
mod work_plan;

use learner_link::Heard;

use crate::children::{self, Children, Launch, LearnerExited};
use crate::ledger::{LearnerSlot, Ledger, Turn};
use crate::metrics::SuccessMatrix;
use crate::options::{Resolved, StartOptions};
use crate::progress::{self, Progress};
use crate::service::Service;
use crate::state::{MetricsLog, RunDir, RunState};
use crate::suites::{self, Plan};
use crate::topology::{
    connect_endpoint, insecure, learner_listen, local_actor_count, print_join_commands, session_options,
};
use anyhow::{anyhow, bail, Result};
use proto::config::{Method, RunConfig, Security};
use proto::keys::Keys;
use proto::msg::*;
use proto::{decode, encode};
use runtime::artefact::{self, Blobs};
use runtime::{net, shutdown::Shutdown};
use std::path::{Path, PathBuf};
use std::sync::MutexGuard;
use std::time::{Duration, Instant};
use zenoh::Wait;

/// Everything a running coordinator holds.
struct Run {
    cfg: RunConfig,
    keys: Keys,
    dir: RunDir,
    plan: Plan,
    session: zenoh::Session,
    service: Service,
    state: RunState,
    shutdown: Shutdown,
    children: Children,
    metrics: MetricsLog,
    progress: Progress,
    /// Since when no actor has been alive (None: some actor is).
    no_actor_since: Option<Instant>,
    /// The artefacts this coordinator serves: the base, recorded stage checkpoints.
    blobs: Blobs,
    /// Times the learner died and a new incarnation started one (shown in the status).
    learner_restarts: u32,
    /// When this coordinator started the run (the summary line says how long it took).
    began: Instant,
    /// The run's wall time before this coordinator started it (earlier incarnations).
    wall_before: f64,
    /// Whether actors and the learner have been told that the run is over.
    released: bool,
}

/// Resolves the config and the plan without starting anything (`coordinator check`).
pub fn check(config: &Path, overrides: &[String]) -> Result<(RunConfig, Plan)> {
    let cfg = RunConfig::load(config, overrides)?;
    cfg.zenoh.check_security().map_err(|e| anyhow!("{}: {e}", config.display()))?;
    let plan = suites::plan(&cfg, &suites::catalogue(&cfg)?)?;
    Ok((cfg, plan))
}

/// `coordinator check`'s one-line answer.
pub fn check_summary(config: &Path, overrides: &[String]) -> Result<String> {
    let (cfg, plan) = check(config, overrides)?;
    Ok(format!(
        "{}: ok — run {:?}, suite {:?}, method {:?}; train {:?}; held-out {:?}",
        config.display(),
        cfg.run.name,
        cfg.suite.name,
        cfg.run.method,
        plan.train,
        plan.held_out
    ))
}

/// Runs (or resumes) a run until it completes or `shutdown` is raised; returns its directory.
pub async fn start(o: StartOptions, shutdown: Shutdown) -> Result<PathBuf> {
    let began = Instant::now();
    let Resolved { mut cfg, dir, mut state } = o.resolve()?;
    let plan = suites::plan(&cfg, &suites::catalogue(&cfg)?)?;
    let run_dir = RunDir::create(&dir)?;
    run_dir.write_config(&cfg.to_toml())?;
    let epoch = state.new_epoch();
    run_dir.save_state(&state)?;
    tracing::info!(epoch, "incarnation of the run");
    let secured = (cfg.zenoh.security == Security::Tls).then(|| PathBuf::from(&cfg.zenoh.certs));
    let launch = Launch {
        connect: connect_endpoint(&cfg),
        learner_listen: learner_listen(&cfg),
        config: run_dir.config_path(),
        run_dir: dir.clone(),
        certs: secured,
        insecure: insecure(&cfg),
    };
    let children = Children::new(launch);
    // The base first: every actor and the learner need it, and remote ones fetch it by hash.
    let blobs = Blobs::default();
    let base_key = serde_json::to_string(&(&cfg.suite, &cfg.policy))?;
    if let Some(base) = children.pretrain(&base_key, &shutdown).await? {
        let base = std::path::absolute(&base)?;
        let sha = runtime::artefact::sha256_file(&base)?;
        cfg.policy.base = base.to_string_lossy().to_string();
        cfg.policy.base_sha256 = sha.clone();
        run_dir.write_config(&cfg.to_toml())?;
        blobs.lock().unwrap().insert(sha, base);
    }
    let keys = Keys::new(&cfg.run.name);
    cfg.zenoh.apply_frame_limit();
    let session = net::open(&session_options(&cfg)?).await?;
    let metrics = run_dir.metrics_log()?;
    let service = Service::start(&session, &keys, &cfg, &metrics, blobs.clone(), epoch).await?;
    if cfg.zenoh.security == Security::Tls && cfg.zenoh.connect.is_empty() {
        print_join_commands(&cfg)?;
    }
    let mut run = Run {
        progress: Progress::new(plan.train.len()),
        children,
        cfg,
        keys,
        dir: run_dir,
        plan,
        session,
        service,
        wall_before: state.wall_s,
        state,
        shutdown,
        metrics,
        no_actor_since: None,
        blobs,
        learner_restarts: 0,
        began,
        released: false,
    };
    let result = match run.start_children() {
        Ok(()) => run.main().await,
        Err(e) => Err(e),
    };
    if let Err(e) = &result {
        tracing::error!(error = %format!("{e:#}"), "run failed");
    }
    run.stop().await;
    result.map(|_| dir)
}

/// How long completed work may go unheard of (its trajectories not in a group the learner
/// closed, its results not in) before it runs again.
const UNHEARD_GRACE: Duration = Duration::from_secs(10);

/// How often in a row the learner may exit during one stage before the run fails.
const LEARNER_RESTARTS_PER_STAGE: u32 = 3;

/// One label per stage: its task, or "all tasks" for a stage that trains several (multitask).
fn stage_labels(stages: &[Vec<String>]) -> Vec<String> {
    stages.iter().map(|t| if t.len() == 1 { t[0].clone() } else { "all tasks".to_string() }).collect()
}

impl Run {
    fn ledger(&self) -> MutexGuard<'_, Ledger> {
        self.service.ledger.lock().unwrap()
    }

    /// The learner, the local actors, and the loggers when `logging.backends` names any.
    fn start_children(&mut self) -> Result<()> {
        if !self.cfg.logging.backends.is_empty() {
            self.children.start_loggers()?;
        }
        self.start_learner()?;
        let n = local_actor_count(&self.cfg);
        let shares = children::actor_shares(&self.cfg.actors, n)?;
        self.children.start_actors(&shares, self.cfg.actors.envs_per_actor)
    }

    async fn main(&mut self) -> Result<()> {
        let stages: Vec<Vec<String>> = if self.cfg.run.method == Method::Multitask {
            vec![self.plan.train.clone()]
        } else {
            self.plan.train.iter().map(|t| vec![t.clone()]).collect()
        };
        self.state.matrix.stage_labels = stage_labels(&stages); // a state written before labels existed
        self.progress.stages = stages.len();
        // Stage 0 is the base model's evaluation; stage k trains stages[k - 1].
        for stage in 0..=stages.len() as u32 {
            if (stage == 0 && self.state.base_done) || (stage > 0 && stage <= self.state.stages_done) {
                continue;
            }
            let mut restarts = 0;
            loop {
                let result = match self.wait_for_learner().await {
                    Ok(()) => self.stage(stage, &stages).await,
                    Err(e) => Err(e),
                };
                match result {
                    Ok(()) => break,
                    Err(e) if e.is::<LearnerExited>() && restarts < LEARNER_RESTARTS_PER_STAGE => {
                        restarts += 1;
                        self.restart_learner(&e)?;
                    }
                    Err(e) => return Err(e),
                }
            }
        }
        self.state.finished = true;
        self.dir.save_state(&self.state)?;
        self.progress.finish();
        // The children wind down while the report and its plots are drawn.
        self.release().await;
        crate::report::write(&self.dir.path, &self.cfg, &self.state.matrix)?;
        if self.cfg.actors.videos_per_eval > 0 {
            // After the actors have closed their recordings (released above, stopped here).
            self.children.stop(20).await;
            if let Err(e) = crate::report::videos(&self.dir.path, self.cfg.actors.videos_per_eval) {
                // The run itself is complete and recorded; the videos can be rendered again later.
                tracing::error!(error = %format!("{e:#}"), run = %self.dir.path.display(), "rendering the evaluation videos failed; `coordinator videos RUN_DIR` renders them from the recordings");
            }
        }
        println!(
            "{}",
            crate::report::summary_line(
                &self.cfg.run.name,
                &self.state.matrix.metrics,
                &self.dir.path,
                self.began.elapsed()
            )
        );
        Ok(())
    }

    /// Runs stage `stage` and records its row: the base evaluation (0), or training
    /// `stages[stage - 1]`, saving its adapter and evaluating every task.
    async fn stage(&mut self, stage: u32, stages: &[Vec<String>]) -> Result<()> {
        if stage == 0 {
            let row = self.evaluate(0).await?;
            self.state.matrix = SuccessMatrix::from_base(
                self.plan.train.clone(),
                self.plan.held_out.clone(),
                stage_labels(stages),
                row,
            );
            self.state.base_done = true;
            return self.record_row(0);
        }
        let tasks = &stages[stage as usize - 1];
        self.command_learner(LearnerCommand::BeginStage { stage, tasks: tasks.clone() }).await?;
        self.train(stage, tasks).await?;
        let files = self.command_learner(LearnerCommand::EndStage { stage }).await?;
        self.keep_stage_files(stage, &files).await?;
        let row = self.evaluate(stage).await?;
        self.state.matrix.push(row);
        self.state.stages_done = stage;
        self.record_row(stage)
    }

    /// A [`LearnerExited`] when the learner died (a local child exited, or a learner of its
    /// own host vanished); local actors that exited are started again.
    fn check_processes(&mut self) -> Result<()> {
        self.children.check()?;
        match self.ledger().remote_learner_gone() {
            Some(why) => Err(LearnerExited { why }.into()),
            None => Ok(()),
        }
    }

    /// An error once no actor has been alive for `actors.wait_timeout_s` (when set); the
    /// progress line and status say meanwhile that the run waits for actors.
    fn check_actors(&mut self) -> Result<()> {
        let (none, failure) = {
            let ledger = self.ledger();
            (ledger.actors_alive() == 0, ledger.actor_failure().map(str::to_string))
        };
        if !none {
            self.no_actor_since = None;
            return Ok(());
        }
        let since = *self.no_actor_since.get_or_insert_with(Instant::now);
        let limit = self.cfg.actors.wait_timeout_s;
        if limit > 0 && since.elapsed() > Duration::from_secs(limit) {
            let why = failure.map(|f| format!("; the last actor that failed said: {f}")).unwrap_or_default();
            bail!("no actor alive for {limit} s (actors.wait_timeout_s){why}");
        }
        Ok(())
    }

    fn interrupted(&self) -> Result<()> {
        if self.shutdown.requested() {
            bail!("interrupted; resume with `coordinator start --resume {}`", self.dir.path.display());
        }
        Ok(())
    }

    /// A work id and `n` episode ids, never used before in this run (the state is saved
    /// when a new block of ids is reserved).
    fn next_ids(&mut self, n: usize) -> Result<(u64, Vec<u64>)> {
        let (work, ids, reserved) = self.state.take_ids(n as u64);
        if reserved {
            self.dir.save_state(&self.state)?;
        }
        Ok((work, ids))
    }

    /// Trains stage `stage` on `tasks`: rounds of `groups_per_update` groups, one adapter
    /// version per round. Round r goes to the queue once the learner is at most
    /// `grpo.max_policy_lag` versions behind it: at lag 0 rounds are strictly on-policy (act,
    /// then update); at lag 1 actors roll out round r + 1 with the previous adapter while the
    /// learner updates on round r (the behaviour log-probs keep the ratio exact).
    async fn train(&mut self, stage: u32, tasks: &[String]) -> Result<()> {
        let lag = self.cfg.grpo.max_policy_lag;
        let (budget, rounds) = work_plan::rounds(&self.cfg, tasks);
        let started = Instant::now();
        self.ledger().begin_training();
        // The learner's answer to BeginStage: a version heard on the topic may be any peer's.
        let first = self.ledger().learner_version();
        // Owned copies: the id counter below borrows the run mutably while the plan is read.
        let (cfg, plan, epoch) = (self.cfg.clone(), self.plan.clone(), self.state.epoch);
        for index in 0..rounds {
            let due = (first + index as u64).saturating_sub(lag).max(first);
            self.wait_for_version(due, Heard::OnTheTopic, stage, tasks, started, budget).await?;
            let round = work_plan::Round { index, first_version: first, due };
            let items = work_plan::training_round(&cfg, &plan, epoch, stage, tasks, &round, &mut |n| self.next_ids(n))?;
            let mut ledger = self.ledger();
            for item in items {
                ledger.push_work(item);
            }
        }
        // The stage is trained when the learner itself says it is at its last round's version.
        self.wait_for_version(first + rounds as u64, Heard::FromTheLearner, stage, tasks, started, budget).await
    }

    /// Publishes the `status` message.
    fn status(&self, phase: &str, stage: u32, task: &str, done: u64, total: u64) {
        let at = progress::Standing {
            run: &self.cfg.run.name,
            phase,
            stage,
            stages: self.progress.stages,
            task,
            done,
            total,
        };
        let mut s = progress::status_json(&at, &self.ledger());
        s["actor_restarts"] = self.children.actor_restarts().into();
        s["learner_restarts"] = self.learner_restarts.into();
        s["epoch"] = self.state.epoch.into();
        // How the run is secured, so that a dashboard shows an unprotected one as such.
        s["security"] = match (self.cfg.zenoh.security, insecure(&self.cfg)) {
            (Security::Tls, _) => "tls",
            (Security::None, true) => "INSECURE: plain TCP beyond loopback",
            (Security::None, false) => "loopback only",
        }
        .into();
        // Where the run directory is on the coordinator's host (a notebook there shows its videos).
        s["dir"] = self.dir.path.to_string_lossy().to_string().into();
        let _ = self.session.put(self.keys.status(), s.to_string()).wait();
    }

    /// Tells actors the run is over (Finished to every lease request from now on) and, when
    /// it completed or was asked to stop, the learner to checkpoint and exit. Once per run.
    async fn release(&mut self) {
        if std::mem::replace(&mut self.released, true) {
            return;
        }
        self.ledger().finish();
        if self.state.finished || self.shutdown.requested() {
            if let Err(e) = self.ask_learner(LearnerCommand::Shutdown).await {
                tracing::warn!(error = %e, "learner did not acknowledge shutdown");
            }
        }
    }

    /// Ends the run: [`Run::release`], then the children (given a moment to leave on their
    /// own after Finished) and the service's handlers stop.
    async fn stop(&mut self) {
        self.release().await;
        self.status(if self.state.finished { "done" } else { "stopped" }, self.state.stages_done, "", 0, 0);
        let leaving = Instant::now();
        while self.ledger().actors_alive() > 0 && leaving.elapsed() < Duration::from_millis(1500) {
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        self.children.stop(20).await;
        self.children.stop_loggers(60).await;
        let _ = self.dir.save_state(&self.state);
        self.service.shutdown().await;
        // Closed here, not when the last clone goes: a study's next run binds the same port
        // at once, and a liveliness watch still holds a clone until it sees its consumer gone.
        if let Err(e) = self.session.close().await {
            tracing::warn!(error = %e, "closing the run's Zenoh session");
        }
    }
}
