//! The coordinator's link to its learner: starting it (or finding a remote one), asking it
//! (a command with a deadline, the first plausible answer taken), restarting it from the
//! last checkpoint when it dies, waiting for the adapter versions a round needs, and keeping
//! the files a stage hands over.

use super::*;
use crate::refusals::Refused;

/// How long training waits without a new version before it asks the learner where it is.
const ASK_LEARNER_AFTER: Duration = Duration::from_secs(10);

/// How often a version heard on the topic and not yet told by the learner is asked about.
const CONFIRM_EVERY: Duration = Duration::from_millis(200);

/// Whose word a wait for an adapter version takes.
#[derive(Clone, Copy)]
pub(super) enum Heard {
    /// The adapter topic's (what the next round is leased on: heard at once, and a forged
    /// version there only leases a round early, whose actors wait for the adapter it names).
    OnTheTopic,
    /// The learner's own answer (what a stage ends on: the next stage's versions count from it).
    FromTheLearner,
}

/// The deadline of a command whose work has no bound the coordinator could know (EndStage).
const LONG_COMMAND: Duration = Duration::from_secs(24 * 3600);
/// How often a command that has not been answered yet says so on the progress line.
const STILL_WAITING_EVERY: Duration = Duration::from_secs(30);
/// How long a command nobody answered waits for the learner's liveliness token to vanish
/// (Zenoh's lease is 10 s) before it is an error.
const UNANSWERED_GRACE: Duration = Duration::from_secs(15);

impl Run {
    /// Makes the stage's adapter and checkpoint files (`files`, from the learner's EndStage)
    /// present in the run directory, fetching those a learner of its own host wrote, and
    /// serves the checkpoint to the learners that may start from it. A learner that dies
    /// before they arrive is a [`LearnerExited`]: the stage runs again.
    pub(super) async fn keep_stage_files(&mut self, stage: u32, files: &[FileHash]) -> Result<()> {
        // Only the stage's adapter and checkpoint files, by exact name: never the run's
        // config.toml, a venv or anything a restarted child imports.
        let allowed = |p: &str| proto::names::stage_file(stage, p);
        let fetched = match artefact::collect(
            &self.session,
            &self.keys,
            &self.dir.path,
            files,
            &allowed,
            Duration::from_secs(60),
        )
        .await
        {
            Ok(n) => n,
            Err(e) if !self.ledger().learner_alive() => {
                return Err(LearnerExited {
                    why: format!("the learner died before stage {stage}'s files arrived: {e:#}"),
                }
                .into());
            }
            Err(e) => {
                return Err(e.context(format!("fetching stage {stage}'s adapter and checkpoint from the learner")))
            }
        };
        if fetched > 0 {
            tracing::info!(
                stage,
                fetched,
                files = files.len(),
                "stage adapter and checkpoint fetched from the learner"
            );
        }
        let prefix = format!("learner/stage-{stage}/");
        let checkpoint: Vec<FileHash> = files.iter().filter(|f| f.path.starts_with(&prefix)).cloned().collect();
        if checkpoint.iter().all(|f| f.path != format!("{prefix}state.json")) {
            bail!("the learner's files for stage {stage} hold no {prefix}state.json");
        }
        artefact::offer(&self.blobs, &self.dir.path, &checkpoint)
    }

    /// The learner exited: a new incarnation starts a learner from the last recorded stage's
    /// checkpoint, and the stage in flight runs again from its start. Work of the old
    /// incarnation is dropped and refused when it comes back, so nothing counts twice.
    pub(super) fn restart_learner(&mut self, why: &anyhow::Error) -> Result<()> {
        let epoch = self.state.new_epoch();
        self.dir.save_state(&self.state)?;
        let abandoned = { self.ledger().new_incarnation(epoch) };
        tracing::warn!(error = %format!("{why:#}"), epoch, abandoned, from_stage = self.state.stages_done, "the learner exited; starting it again from its last checkpoint, and the stage in flight runs again");
        self.learner_restarts += 1;
        self.start_learner()
    }

    /// A learner for the current incarnation, from the last recorded stage's checkpoint: a
    /// local child, or (`learner.remote`) the turn opened to the first learner that joins,
    /// with the checkpoint's files served to it.
    pub(super) fn start_learner(&mut self) -> Result<()> {
        let (stages_done, epoch) = (self.state.stages_done, self.state.epoch);
        if !self.cfg.learner.remote {
            let (share, pinned) = children::learner_share(&self.cfg.learner)?;
            let key = self.ledger().lease_key().clone();
            return self.children.start_learner(stages_done, epoch, &share, pinned, &key);
        }
        let checkpoint = if stages_done > 0 {
            artefact::manifest(&self.dir.path, &format!("learner/stage-{stages_done}"))?
        } else {
            vec![]
        };
        artefact::offer(&self.blobs, &self.dir.path, &checkpoint)?;
        tracing::info!(
            epoch,
            resume_stage = stages_done,
            "waiting for a learner to join (`learner --connect {}` on its host)",
            self.cfg
                .zenoh
                .connect
                .first()
                .or(self.cfg.zenoh.listen.first())
                .map(|e| e.replace("0.0.0.0", "HOST"))
                .unwrap_or_else(|| "tcp/HOST:7447".into())
        );
        self.ledger().set_learner_slot(LearnerSlot::Open(Turn { resume_stage: stages_done, checkpoint }));
        Ok(())
    }

    pub(super) async fn wait_for_learner(&mut self) -> Result<()> {
        let start = Instant::now();
        loop {
            self.check_processes()?;
            if self.ledger().any_learner_alive() {
                match self.ask_learner(LearnerCommand::Ping).await {
                    Ok(LearnerReply::Ok { epoch, version, .. }) if epoch == self.state.epoch => {
                        self.ledger().learner_says(epoch, version);
                        return Ok(());
                    }
                    Ok(LearnerReply::Ok { epoch, .. }) => {
                        tracing::debug!(epoch, current = self.state.epoch, "a learner of another incarnation answered")
                    }
                    _ => {}
                }
            }
            self.interrupted()?;
            if start.elapsed() > Duration::from_secs(1800) {
                if self.cfg.learner.remote {
                    bail!("no learner joined in 30 minutes (learner.remote = true): start `learner --connect ROUTER` on the learner's host");
                }
                bail!("no learner after 30 minutes; see {}", self.children.learner_log().display());
            }
            self.status("starting", 0, "", 0, 0);
            tokio::time::sleep(Duration::from_millis(200)).await;
        }
    }

    /// Sends the learner one command and waits for its answer, watching the children
    /// meanwhile (a learner that dies mid-command is a [`LearnerExited`], not a hang).
    /// EndStage has no short deadline: a method's end-of-task work (EWC's Fisher over 65,536
    /// steps, a large VLA's checkpoint) takes as long as it takes, and a learner that dies
    /// meanwhile is noticed by its process or liveliness token, not by the clock.
    pub(super) async fn ask_learner(&mut self, cmd: LearnerCommand) -> Result<LearnerReply> {
        let timeout = match cmd {
            LearnerCommand::EndStage { .. } => LONG_COMMAND,
            _ => Duration::from_secs(600),
        };
        self.ask_learner_within(cmd, timeout).await
    }

    /// [`Self::ask_learner`] with an answer due within `timeout`.
    pub(super) async fn ask_learner_within(&mut self, cmd: LearnerCommand, timeout: Duration) -> Result<LearnerReply> {
        let key = self.keys.learner_control(self.state.epoch);
        let session = self.session.clone();
        // Every queryable on the key is asked and the first answer that may be the learner's
        // is taken: one that does not decode, speaks for another incarnation or lists a file
        // its command may not hand over (any peer of an unsecured run can answer) is refused.
        let (epoch, refused) = (self.state.epoch, self.service.ledger.clone());
        let end_stage = match &cmd {
            LearnerCommand::EndStage { stage } => Some(*stage),
            _ => None,
        };
        let plausible = move |b: &[u8]| {
            let why = match decode::<LearnerReply>(b) {
                Err(e) => Some(format!("it does not decode: {e}")),
                Ok(LearnerReply::Ok { epoch: e, .. }) if e != epoch => Some(format!("it speaks for incarnation {e}")),
                Ok(LearnerReply::Ok { files, .. }) => end_stage
                    .and_then(|stage| files.iter().find_map(|f| proto::names::stage_file(stage, &f.path).err())),
                Ok(_) => None,
            };
            if let Some(why) = &why {
                let n = refused.lock().unwrap().refuse(Refused::Reply, 1);
                tracing::warn!(refused = n, "refused an answer on learner/control: {why}");
            }
            why.is_none()
        };
        let request = net::request_first(&session, &key, encode(&cmd), timeout, plausible);
        let asked = Instant::now();
        let mut told = Instant::now();
        tokio::pin!(request);
        let bytes = loop {
            tokio::select! {
                r = &mut request => break r?,
                _ = tokio::time::sleep(Duration::from_millis(500)) => self.check_processes()?,
            }
            if told.elapsed() >= STILL_WAITING_EVERY {
                told = Instant::now();
                let secs = asked.elapsed().as_secs();
                let log = match self.cfg.learner.remote {
                    true => "the learner's log on its host".to_string(),
                    false => self.children.learner_log().display().to_string(),
                };
                tracing::info!("waiting for the learner to carry out {cmd:?}: {secs} s so far (see {log})");
            }
        };
        let bytes = match bytes {
            Some(b) => b,
            None if asked.elapsed() >= timeout => bail!("the learner did not answer {cmd:?} within {timeout:?}"),
            None => {
                // Nobody answered before the deadline: the learner's queryable is gone, and
                // its liveliness token follows within Zenoh's lease (a SIGKILLed or cut-off
                // remote learner). Then it is a learner that exited, and the stage runs
                // again with the next one.
                let until = Instant::now() + UNANSWERED_GRACE;
                while Instant::now() < until {
                    self.check_processes()?;
                    tokio::time::sleep(Duration::from_millis(200)).await;
                }
                bail!("the learner did not answer {cmd:?}, and its liveliness token stayed for {UNANSWERED_GRACE:?}")
            }
        };
        Ok(decode::<LearnerReply>(&bytes)?)
    }

    /// Pings the learner for its adapter version (kept in the ledger) and the work ids
    /// of the groups it has closed in this stage; `None` when this incarnation's learner did
    /// not answer. No answer (a cut link, a learner in a long update) is not an error: the
    /// topic or the next ask will tell, and a learner that died is a [`LearnerExited`].
    pub(super) async fn ask_version(&mut self) -> Result<Option<Vec<u64>>> {
        match self.ask_learner_within(LearnerCommand::Ping, Duration::from_secs(10)).await {
            Ok(LearnerReply::Ok { epoch, version, closed, .. }) => {
                self.ledger().learner_says(epoch, version);
                return Ok((epoch == self.state.epoch).then_some(closed));
            }
            Ok(_) => {}
            Err(e) if e.is::<LearnerExited>() => return Err(e),
            Err(e) => tracing::debug!(error = %format!("{e:#}"), "no answer to a version ping; asking again later"),
        }
        Ok(None)
    }

    /// Has the learner carry out `cmd` ([`Self::ask_learner`]), its answer checked to be this
    /// incarnation's and a success; the files it wrote.
    pub(super) async fn command_learner(&mut self, cmd: LearnerCommand) -> Result<Vec<FileHash>> {
        match self.ask_learner(cmd.clone()).await? {
            LearnerReply::Ok { epoch, files, version, .. } if epoch == self.state.epoch => {
                self.ledger().learner_says(epoch, version);
                Ok(files)
            }
            LearnerReply::Ok { epoch, .. } => Err(LearnerExited {
                why: format!("a learner of incarnation {epoch} answered {cmd:?} in incarnation {}", self.state.epoch),
            }
            .into()),
            LearnerReply::Stopping => {
                Err(LearnerExited { why: format!("the learner stopped instead of carrying out {cmd:?}") }.into())
            }
            LearnerReply::Error { reason } => bail!("learner failed {cmd:?}: {reason}"),
        }
    }

    /// Waits, showing training progress, until adapter version `target` is heard as `heard`
    /// says; asks the learner where it is after a version jump on the topic, a quiet while,
    /// or (for [`Heard::FromTheLearner`]) once the topic has the version.
    pub(super) async fn wait_for_version(
        &mut self,
        target: u64,
        heard: Heard,
        stage: u32,
        tasks: &[String],
        started: Instant,
        budget: u32,
    ) -> Result<()> {
        let label = tasks.join("+");
        let mut asked = Instant::now();
        loop {
            self.check_processes()?;
            self.check_actors()?;
            self.interrupted()?;
            let (on_topic, told, done) = {
                let ledger = self.ledger();
                (ledger.version(), ledger.learner_version(), ledger.train_episodes_done())
            };
            let version = match heard {
                Heard::OnTheTopic => on_topic,
                Heard::FromTheLearner => told,
            };
            if version >= target {
                return Ok(());
            }
            // The topic has a version the learner has not told yet: ask it.
            let confirm =
                matches!(heard, Heard::FromTheLearner) && on_topic >= target && asked.elapsed() > CONFIRM_EVERY;
            let unsure = self.ledger().take_version_unsure();
            if unsure || confirm || asked.elapsed() > ASK_LEARNER_AFTER {
                if let Some(closed) = self.ask_version().await? {
                    // The answer comes after every frame that reached the learner before the
                    // question: a group completed a while ago and not closed will not be.
                    self.ledger().requeue_unheard(UNHEARD_GRACE, &|_, item| {
                        item.kind != WorkKind::Train || closed.contains(&item.work_id)
                    });
                }
                asked = Instant::now();
                continue;
            }
            let eta = progress::eta(started.elapsed(), done, budget as u64);
            self.status("train", stage, &label, done, budget as u64);
            self.progress.show(stage, &label, done, budget as u64, &self.service.ledger.lock().unwrap(), eta);
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    }
}
