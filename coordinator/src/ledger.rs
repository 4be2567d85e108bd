//! The run's ledger: what the coordinator's handlers ([`crate::handlers`]) learn and the
//! stage loop reads — the work queue and its leases, the open evaluation episodes and their
//! results, the learner's version and turn, the actors alive, and the counters of everything
//! refused — with the admission rules for results and adapters.

use crate::queue::WorkQueue;
use crate::refusals::{Refusals, Refused};
use proto::msg::*;
use runtime::alive::AliveSet;
use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::time::{Duration, Instant};

/// The id of incarnation `epoch`'s learner (its liveliness token): one per incarnation, so a
/// learner of an older one is never taken for the current one.
pub fn learner_id(epoch: Epoch) -> String {
    format!("learner-{epoch}")
}

/// What the handlers share with the stage loop.
pub struct Ledger {
    /// Work waiting, leased and done.
    pub queue: WorkQueue,
    /// Actors whose liveliness token is up.
    pub actors: AliveSet,
    /// Learners whose liveliness token is up (one id per incarnation: `learner-{epoch}`).
    pub learners: AliveSet,
    /// The run's current incarnation: work, results and adapters of another are refused.
    epoch: Epoch,
    /// The newest adapter version of this incarnation: from the learner's answers, and from
    /// the adapter topic when a version there is the next one.
    version: u64,
    /// Whether the learner should be asked for its version (a jump was heard).
    version_unsure: bool,
    /// Whether the learner of this incarnation has told its version yet: until it has, the
    /// topic's versions are not taken (a restarted learner starts from its checkpoint's).
    version_known: bool,
    /// The newest version the learner itself has told in this incarnation (its answers to
    /// commands and pings). A stage starts and ends, and an evaluation acts, on this one: any
    /// peer of an unsecured run can put an adapter of the next version on the topic.
    learner_version: u64,
    /// Evaluation results by episode id (the first result of an episode counts).
    eval: HashMap<u64, EvalResult>,
    /// The evaluation episodes issued and not yet pruned, by episode id: a result must match
    /// one of them.
    eval_open: HashMap<u64, OpenEval>,
    /// The success rate of the learner's latest update (for the progress line and status).
    recent_success: Option<f64>,
    /// Training episodes completed in the current stage.
    train_episodes_done: u64,
    /// The latest actor that reported it could not start, and why.
    actor_failure: Option<String>,
    /// Where the learner of the current incarnation stands, when it runs on a host of its own.
    learner_slot: LearnerSlot,
    /// Tags each lease; the learner holds it too and checks every trajectory's tag.
    lease_key: LeaseKey,
    /// Work completed in the current phase (a stage's training, or an evaluation), with
    /// when: its episodes must then be heard of ([`Ledger::requeue_unheard`]).
    completed: BTreeMap<u64, (WorkItem, Instant)>,
    /// Leases one actor may hold at once (`actors.max_leases_per_actor`).
    max_leases_per_actor: usize,
    /// Actors whose access was revoked (`coordinator revoke`): their leases and results are
    /// refused.
    revoked: BTreeSet<String>,
    /// What was refused or done again, counted (in the status).
    refusals: Refusals,
}

/// An evaluation episode the coordinator issued: what its result must say.
#[derive(Debug, Clone, PartialEq)]
pub struct OpenEval {
    /// The work item it is part of.
    pub work_id: u64,
    /// The stage being evaluated.
    pub stage: u32,
    /// The task.
    pub task: String,
    /// The fixed initial state.
    pub init_state: u32,
    /// The adapter version it must run with, at least.
    pub min_policy_version: u64,
}

/// The turn of a learner of its own host (`learner.remote`), handed out on `learner/join`.
#[derive(Debug, Clone, PartialEq)]
pub enum LearnerSlot {
    /// The coordinator starts its own learner.
    Local,
    /// The incarnation waits for a learner.
    Open(Turn),
    /// A learner took the turn.
    Assigned {
        /// What it was given (given again if it asks again: the first answer was lost).
        turn: Turn,
        /// Where it runs.
        host: String,
        /// When it took the turn.
        at: Instant,
        /// Whether its liveliness token was seen since.
        seen: bool,
    },
}

/// What the learner of an incarnation starts from.
#[derive(Debug, Clone, PartialEq)]
pub struct Turn {
    /// Stages recorded so far: it starts from that stage's checkpoint (0: the base).
    pub resume_stage: u32,
    /// The files of `learner/stage-{resume_stage}/`, served by the coordinator.
    pub checkpoint: Vec<FileHash>,
}

/// The wait an idle actor is told before it asks again without a work-ready notice.
pub const IDLE_RETRY_MS: u64 = 500;

/// How long an assigned learner may take to declare itself alive before it counts as dead.
pub const LEARNER_JOIN_GRACE: Duration = Duration::from_secs(60);

impl Ledger {
    /// Nothing heard yet in incarnation `epoch`; leases last `lease_timeout`.
    pub fn new(epoch: Epoch, lease_timeout: Duration, lease_key: LeaseKey) -> Self {
        Ledger {
            lease_key,
            completed: BTreeMap::new(),
            max_leases_per_actor: 2,
            revoked: BTreeSet::new(),
            refusals: Refusals::default(),
            epoch,
            queue: WorkQueue::new(lease_timeout),
            actors: AliveSet::default(),
            learners: AliveSet::default(),
            version: 0,
            version_unsure: false,
            version_known: false,
            learner_version: 0,
            eval: HashMap::new(),
            eval_open: HashMap::new(),
            recent_success: None,
            train_episodes_done: 0,
            actor_failure: None,
            learner_slot: LearnerSlot::Local,
        }
    }

    /// What was refused or done again so far.
    pub fn refusals(&self) -> &Refusals {
        &self.refusals
    }

    /// Counts one refusal of `what` (or `n` requeued items); returns the new count.
    pub fn refuse(&mut self, what: Refused, n: u64) -> u64 {
        self.refusals.add(what, n)
    }

    /// Sets the count of actor events refused by their budget.
    pub fn set_refused_events(&mut self, n: u64) {
        self.refusals.refused_events = n;
    }

    /// The success rate of the learner's latest update, as its metrics said.
    pub fn recent_success(&self) -> Option<f64> {
        self.recent_success
    }

    /// The learner's latest update reported success rate `rate`.
    pub fn note_update(&mut self, rate: Option<f64>) {
        self.recent_success = rate;
    }

    /// The latest actor that reported it could not start, and why.
    pub fn actor_failure(&self) -> Option<&str> {
        self.actor_failure.as_deref()
    }

    /// An actor reported that it could not start.
    pub fn note_actor_failure(&mut self, why: String) {
        self.actor_failure = Some(why);
    }

    /// Training episodes completed in the current stage.
    pub fn train_episodes_done(&self) -> u64 {
        self.train_episodes_done
    }

    /// Where the learner of the current incarnation stands.
    pub fn learner_slot(&self) -> &LearnerSlot {
        &self.learner_slot
    }

    /// The learner's turn moves to `slot` (opened for a learner of its own host to take, or
    /// taken by one).
    pub fn set_learner_slot(&mut self, slot: LearnerSlot) {
        self.learner_slot = slot;
    }

    /// At most `n` leases out with one actor at once (`actors.max_leases_per_actor`).
    pub fn with_max_leases_per_actor(mut self, n: usize) -> Self {
        self.max_leases_per_actor = n;
        self
    }

    /// The next lease for `actor` (at most `actors.max_leases_per_actor` out at once), tagged
    /// with the lease key so that the learner admits its trajectories; None when nothing waits.
    pub fn lease_for(&mut self, actor: &str, now: Instant) -> Option<Lease> {
        let mut l = self.queue.lease(actor, now, self.max_leases_per_actor)?;
        l.tag = self.lease_key.tag(&l.item, actor);
        Some(l)
    }

    /// The lease key, for the learner this coordinator starts or assigns.
    pub fn lease_key(&self) -> &LeaseKey {
        &self.lease_key
    }

    /// Whether `actor`'s access to the run was revoked.
    pub fn is_revoked(&self, actor: &str) -> bool {
        self.revoked.contains(actor)
    }

    /// Takes the run's revocations (`coordinator revoke`): the leases of each newly revoked
    /// actor go back to the queue. Returns every revoked actor.
    pub fn set_revoked(&mut self, revoked: BTreeSet<String>) -> &BTreeSet<String> {
        for id in revoked.difference(&self.revoked) {
            let back = self.queue.actor_left(id);
            tracing::warn!(actor = %id, requeued = back.len(), "actor revoked: its leases go back to the queue and its work is refused");
        }
        self.revoked = revoked;
        &self.revoked
    }

    /// The run's current incarnation.
    pub fn epoch(&self) -> Epoch {
        self.epoch
    }

    /// The newest adapter version of this incarnation (the learner's, or the topic's next).
    pub fn version(&self) -> u64 {
        self.version
    }

    /// The newest version the learner itself has told in this incarnation.
    pub fn learner_version(&self) -> u64 {
        self.learner_version
    }

    /// Whether a jump in the topic's versions was heard since the last call: the learner
    /// should be asked for its version.
    pub fn take_version_unsure(&mut self) -> bool {
        std::mem::take(&mut self.version_unsure)
    }

    /// A new incarnation of the run (a restarted learner's): nothing of the old one's work,
    /// versions or counts of this phase stands. Returns how many leases were abandoned.
    pub fn new_incarnation(&mut self, epoch: Epoch) -> usize {
        self.epoch = epoch;
        self.version = 0;
        self.version_known = false;
        self.learner_version = 0;
        self.begin_training();
        self.queue.abandon()
    }

    /// A phase (a stage's training, or an evaluation) begins: the work completed so far is
    /// no longer waited for.
    pub fn begin_phase(&mut self) {
        self.completed.clear();
    }

    /// A stage's training begins: [`Ledger::begin_phase`], its episode count from 0.
    pub fn begin_training(&mut self) {
        self.begin_phase();
        self.train_episodes_done = 0;
    }

    /// A lease completed by its actor: its episodes (`episodes` training ones) must now be
    /// heard of ([`Ledger::requeue_unheard`]).
    pub fn note_completed(&mut self, item: WorkItem, episodes: u64) {
        self.train_episodes_done += episodes;
        self.completed.insert(item.work_id, (item, Instant::now()));
    }

    /// The counted result of evaluation episode `id`, once one arrived.
    pub fn result(&self, id: u64) -> Option<&EvalResult> {
        self.eval.get(&id)
    }

    /// Opens an evaluation of `stage` at adapter `version`: its episodes become the ones whose
    /// results count, and its work items enter the queue. Returns each task's episode ids.
    pub fn open_evaluation(&mut self, stage: u32, version: u64, items: Vec<WorkItem>) -> BTreeMap<String, Vec<u64>> {
        let mut expected: BTreeMap<String, Vec<u64>> = BTreeMap::new();
        for item in items {
            for e in &item.episodes {
                expected.entry(item.task.clone()).or_default().push(e.episode_id);
                let open = OpenEval {
                    work_id: item.work_id,
                    stage,
                    task: item.task.clone(),
                    init_state: e.init_state,
                    min_policy_version: version,
                };
                self.eval_open.insert(e.episode_id, open);
            }
            self.queue.push(item);
        }
        expected
    }

    /// Closes the evaluation: its results are recorded, and a late answer to one of its
    /// episodes is refused from now on.
    pub fn close_evaluation(&mut self) {
        self.eval.clear();
        self.eval_open.clear();
    }

    /// Keeps an evaluation result if it answers an open evaluation episode of this
    /// incarnation (the first answer counts); counts and logs it otherwise.
    pub fn offer_eval(&mut self, r: EvalResult) {
        if self.revoked.contains(&r.actor) {
            self.refusals.add(Refused::ForeignResult, 1);
            tracing::warn!(episode = r.episode_id, actor = %r.actor, "refused an evaluation result: its actor's access was revoked");
            return;
        }
        if r.epoch != self.epoch {
            self.refusals.add(Refused::Stale, 1);
            tracing::info!(episode = r.episode_id, actor = %r.actor, epoch = r.epoch, current = self.epoch, "refused an evaluation result of another incarnation of the run");
            return;
        }
        let holder = self.queue.holder(r.work_id);
        if self.eval_open.get(&r.episode_id).is_some_and(|o| o.work_id == r.work_id) && holder != Some(r.actor.as_str())
        {
            self.refusals.add(Refused::ForeignResult, 1);
            tracing::warn!(episode = r.episode_id, actor = %r.actor, holder = ?holder, refused = self.refusals.foreign_results, "refused an evaluation result: its actor does not hold that episode's lease");
            return;
        }
        let why = match self.eval_open.get(&r.episode_id) {
            None => Some("no open evaluation episode has this id (a late answer to an evaluation already recorded, or a forged one)".to_string()),
            Some(o) if (o.work_id, o.stage, o.task.as_str(), o.init_state) != (r.work_id, r.stage, r.task.as_str(), r.init_state) => Some(format!(
                "it says work {} stage {} task {} state {}, the episode was issued as work {} stage {} task {} state {}",
                r.work_id, r.stage, r.task, r.init_state, o.work_id, o.stage, o.task, o.init_state
            )),
            Some(o) if r.policy_version < o.min_policy_version => Some(format!("it ran adapter version {}, the evaluation needs {} or later", r.policy_version, o.min_policy_version)),
            Some(_) => None,
        };
        if let Some(why) = why {
            self.refusals.add(Refused::Result, 1);
            tracing::warn!(episode = r.episode_id, actor = %r.actor, refused = self.refusals.refused_results, "refused an evaluation result: {why}");
            return;
        }
        if self.eval.contains_key(&r.episode_id) {
            self.refusals.add(Refused::DuplicateResult, 1);
            tracing::info!(episode = r.episode_id, actor = %r.actor, duplicates = self.refusals.duplicate_results, "a second result for an evaluation episode: the first counts");
            return;
        }
        if let Some(e) = &r.error {
            self.refusals.add(Refused::EvalError, 1);
            tracing::warn!(task = %r.task, episode = r.episode_id, actor = %r.actor, error = %e, "evaluation episode failed in the simulator (counted as a failure)");
        }
        self.eval.insert(r.episode_id, r);
    }

    /// Puts back in the queue the work completed at least `grace` ago whose episodes `heard`
    /// does not account for (its actor completed the lease without publishing them, or they
    /// were lost on the way), so that a phase never waits for what will not come; returns
    /// how many.
    pub fn requeue_unheard(&mut self, grace: Duration, heard: &dyn Fn(&Ledger, &WorkItem) -> bool) -> usize {
        let now = Instant::now();
        let lost: Vec<u64> = self
            .completed
            .iter()
            .filter(|(_, (item, at))| now.duration_since(*at) >= grace && !heard(self, item))
            .map(|(id, _)| *id)
            .collect();
        for id in &lost {
            let (item, _) = self.completed.remove(id).expect("listed above");
            tracing::warn!(work = id, task = %item.task, kind = ?item.kind, "completed work whose episodes never arrived (its actor completed the lease without publishing them, or they were lost): running it again");
            if item.kind == WorkKind::Train {
                self.train_episodes_done = self.train_episodes_done.saturating_sub(item.episodes.len() as u64);
            }
            self.queue.push(item);
        }
        self.refusals.add(Refused::Requeued, lost.len() as u64);
        lost.len()
    }

    /// Takes the version of an adapter heard on the topic: the learner publishes one version
    /// after another, so a version of this incarnation beyond the next one is refused and
    /// the learner, which knows, is asked instead.
    pub fn offer_adapter(&mut self, a: &AdapterVersion) {
        if a.epoch != self.epoch {
            tracing::debug!(
                epoch = a.epoch,
                current = self.epoch,
                version = a.version,
                "ignored an adapter of another incarnation"
            );
        } else if !self.version_known {
            tracing::debug!(version = a.version, "an adapter before the learner told its version; it is asked");
        } else if a.version <= self.version.saturating_add(1) {
            self.version = self.version.max(a.version);
        } else {
            self.refusals.add(Refused::Adapter, 1);
            self.version_unsure = true;
            tracing::warn!(
                version = a.version,
                current = self.version,
                refused = self.refusals.refused_adapters,
                "refused an adapter version that jumps ahead of the next one; asking the learner for its version"
            );
        }
    }

    /// The learner's own answer: its incarnation and version.
    pub fn learner_says(&mut self, epoch: Epoch, version: u64) {
        if epoch == self.epoch {
            self.version = self.version.max(version);
            self.learner_version = self.learner_version.max(version);
            self.version_known = true;
        }
    }

    /// The learner id of the current incarnation.
    pub fn learner_id(&self) -> String {
        learner_id(self.epoch)
    }

    /// Why the learner of its own host that took this incarnation's turn counts as dead, if
    /// it does: its liveliness token came and went (process killed, host down, link cut for
    /// longer than Zenoh's lease), or it never declared one.
    pub fn remote_learner_gone(&mut self) -> Option<String> {
        let id = self.learner_id();
        let alive = self.learners.0.contains(&id);
        let LearnerSlot::Assigned { host, at, seen, .. } = &mut self.learner_slot else { return None };
        if alive {
            *seen = true;
            return None;
        }
        if *seen {
            Some(format!(
                "the learner on {host} is gone (its liveliness token vanished: the process died or its link was cut)"
            ))
        } else if at.elapsed() > LEARNER_JOIN_GRACE {
            Some(format!(
                "the learner on {host} took the turn but did not declare itself alive within {LEARNER_JOIN_GRACE:?}"
            ))
        } else {
            None
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::handlers::{learner_join::handle_join, work::handle_work};
    use runtime::alive::Change;

    fn item(work_id: u64, epoch: Epoch) -> WorkItem {
        WorkItem {
            work_id,
            epoch,
            kind: WorkKind::Train,
            stage: 1,
            task: "t".into(),
            episodes: vec![],
            min_policy_version: 0,
            adapter_slot: None,
            trains_version: 1,
        }
    }

    #[test]
    fn a_lease_of_an_older_incarnation_is_refused_by_name() {
        let mut sh = Ledger::new(2, Duration::from_secs(60), LeaseKey::random().unwrap());
        sh.queue.push(item(1, 2));
        let WorkReply::Lease(l) = handle_work(&mut sh, WorkRequest::Lease { actor: "a".into() }, 4) else {
            panic!("no lease")
        };
        assert_eq!(
            l.tag,
            sh.lease_key.tag(&item(1, 2), "a"),
            "the lease is tagged for its actor, item and incarnation"
        );
        // A resumed coordinator's queue numbers leases from 1 again: the same lease id from
        // the old incarnation must not complete the new one's work.
        for old in [
            WorkRequest::Complete { actor: "a".into(), lease_id: l.lease_id, epoch: 1 },
            WorkRequest::Renew { actor: "a".into(), lease_id: l.lease_id, epoch: 1 },
            WorkRequest::Release { actor: "a".into(), lease_id: l.lease_id, epoch: 1 },
        ] {
            match handle_work(&mut sh, old, 4) {
                WorkReply::Rejected { reason } => {
                    assert!(reason.contains("incarnation 1") && reason.contains("incarnation 2"), "{reason}")
                }
                other => panic!("accepted an old incarnation's request: {other:?}"),
            }
        }
        assert_eq!((sh.refusals().stale, sh.queue.out(), sh.train_episodes_done), (3, 1, 0));
        assert_eq!(
            handle_work(&mut sh, WorkRequest::Complete { actor: "a".into(), lease_id: l.lease_id, epoch: 2 }, 4),
            WorkReply::Ack
        );
        assert_eq!(sh.train_episodes_done, 4);
    }

    #[test]
    fn a_remote_learner_takes_one_turn_per_incarnation_and_learns_when_it_is_over() {
        let mut sh = Ledger::new(3, Duration::from_secs(60), LeaseKey::random().unwrap());
        let ask = |serving| LearnerJoin { host: "h/1".into(), serving };
        let other = LearnerJoin { host: "g/2".into(), serving: None };
        assert_eq!(
            handle_join(&mut sh, ask(None)),
            LearnerAssignment::Local,
            "a run with a local learner sends joiners away"
        );
        let checkpoint = vec![FileHash { path: "learner/stage-1/state.json".into(), sha256: "ab".into(), size: 2 }];
        sh.learner_slot = LearnerSlot::Open(Turn { resume_stage: 1, checkpoint: checkpoint.clone() });
        let turn = LearnerAssignment::Assigned {
            epoch: 3,
            id: "learner-3".into(),
            resume_stage: 1,
            checkpoint,
            lease_key: sh.lease_key.bytes().to_vec(),
        };
        assert_eq!(handle_join(&mut sh, ask(None)), turn);
        assert_eq!(handle_join(&mut sh, ask(None)), turn, "an answer that was lost is given again to the same learner");
        assert_eq!(handle_join(&mut sh, other), LearnerAssignment::Busy { epoch: 3 }, "a second learner stands by");
        assert_eq!(handle_join(&mut sh, ask(Some(3))), LearnerAssignment::Busy { epoch: 3 }, "the serving one goes on");
        assert_eq!(
            handle_join(&mut sh, ask(Some(2))),
            LearnerAssignment::Superseded { epoch: 3 },
            "an older one stops"
        );
        // Its token comes and goes: it is gone, and a new incarnation's turn is open.
        assert_eq!(sh.remote_learner_gone(), None, "not yet alive, within the grace");
        sh.learners.apply(&Change::Joined("learner-3".into()));
        assert_eq!(sh.remote_learner_gone(), None);
        sh.learners.apply(&Change::Left("learner-3".into()));
        assert!(sh.remote_learner_gone().unwrap().contains("liveliness token vanished"));
        sh.epoch = 4;
        sh.learner_slot = LearnerSlot::Open(Turn { resume_stage: 1, checkpoint: vec![] });
        assert_eq!(
            handle_join(&mut sh, ask(Some(3))),
            LearnerAssignment::Superseded { epoch: 4 },
            "the presumed-dead one learns it is over"
        );
        assert!(matches!(handle_join(&mut sh, ask(None)), LearnerAssignment::Assigned { epoch: 4, .. }));
    }

    #[test]
    fn only_results_that_answer_an_open_evaluation_episode_count() {
        let mut sh = Ledger::new(2, Duration::from_secs(60), LeaseKey::random().unwrap());
        sh.eval_open
            .insert(7, OpenEval { work_id: 3, stage: 1, task: "t".into(), init_state: 4, min_policy_version: 5 });
        sh.queue.push(WorkItem { kind: WorkKind::Eval, ..item(3, 2) });
        assert!(matches!(handle_work(&mut sh, WorkRequest::Lease { actor: "a".into() }, 4), WorkReply::Lease(_)));
        let good = EvalResult {
            episode_id: 7,
            epoch: 2,
            work_id: 3,
            stage: 1,
            task: "t".into(),
            init_state: 4,
            policy_version: 5,
            actor: "a".into(),
            success: true,
            steps: 9,
            error: None,
        };
        let refused = |f: &dyn Fn(&mut EvalResult)| {
            let mut r = good.clone();
            f(&mut r);
            r
        };
        for bad in [
            refused(&|r| r.episode_id = 8),
            refused(&|r| r.task = "u".into()),
            refused(&|r| r.init_state = 0),
            refused(&|r| r.work_id = 1),
            refused(&|r| r.stage = 2),
            refused(&|r| r.policy_version = 4),
        ] {
            sh.offer_eval(bad);
        }
        sh.offer_eval(refused(&|r| r.epoch = 1));
        // Another actor's result for the episode a holds, sent on its own key: not counted.
        sh.offer_eval(refused(&|r| r.actor = "b".into()));
        assert!(sh.eval.is_empty());
        assert_eq!((sh.refusals().refused_results, sh.refusals().stale, sh.refusals().foreign_results), (6, 1, 1));
        sh.offer_eval(good.clone());
        sh.offer_eval(refused(&|r| r.success = false));
        assert_eq!(sh.eval[&7], good, "the first answer counts");
        assert_eq!(sh.refusals().duplicate_results, 1);
    }

    #[test]
    fn adapter_versions_on_the_topic_advance_one_at_a_time() {
        let mut sh = Ledger::new(2, Duration::from_secs(60), LeaseKey::random().unwrap());
        let a = |epoch, version| AdapterVersion {
            epoch,
            version,
            stage: 1,
            slot: "default".into(),
            safetensors: Default::default(),
            config_json: String::new(),
            base_delta: Default::default(),
        };
        sh.offer_adapter(&a(2, 40));
        assert_eq!(
            (sh.version, sh.refusals().refused_adapters),
            (0, 0),
            "not taken before the learner tells its version"
        );
        sh.learner_says(2, 0);
        sh.offer_adapter(&a(2, 1));
        sh.offer_adapter(&a(2, 1));
        sh.offer_adapter(&a(1, 2));
        assert_eq!((sh.version, sh.refusals().refused_adapters, sh.version_unsure), (1, 0, false));
        sh.offer_adapter(&a(2, u64::MAX));
        assert_eq!((sh.version, sh.refusals().refused_adapters, sh.version_unsure), (1, 1, true));
        sh.offer_adapter(&a(2, 2));
        assert_eq!(sh.version, 2);
        // The next version on the topic moves what the queue leases on, not the learner's word.
        assert_eq!(sh.learner_version, 0, "only the learner's own answers move learner_version");
        sh.learner_says(1, 7);
        assert_eq!(sh.learner_version, 0, "an answer of another incarnation is not this one's");
        sh.learner_says(2, 2);
        assert_eq!((sh.version, sh.learner_version), (2, 2));
    }

    #[test]
    fn completed_work_that_was_never_heard_of_runs_again() {
        let mut sh = Ledger::new(1, Duration::from_secs(60), LeaseKey::random().unwrap());
        let mut train = item(1, 1);
        train.episodes = (0..4).map(|k| EpisodeSpec { episode_id: 10 + k, init_state: 0, seed: k }).collect();
        sh.queue.push(train);
        sh.queue.push(WorkItem { kind: WorkKind::Eval, ..item(2, 1) });
        for _ in 0..2 {
            let WorkReply::Lease(l) = handle_work(&mut sh, WorkRequest::Lease { actor: "a".into() }, 4) else {
                panic!("no lease")
            };
            assert_eq!(
                handle_work(&mut sh, WorkRequest::Complete { actor: "a".into(), lease_id: l.lease_id, epoch: 1 }, 4),
                WorkReply::Ack
            );
        }
        assert_eq!((sh.completed.len(), sh.train_episodes_done), (2, 8));
        assert_eq!(sh.requeue_unheard(Duration::from_secs(60), &|_, _| false), 0, "not before the grace is over");
        assert_eq!(
            sh.requeue_unheard(Duration::ZERO, &|_, i| i.kind == WorkKind::Eval),
            1,
            "the train item's group never closed"
        );
        assert_eq!((sh.queue.pending(), sh.refusals().requeued, sh.train_episodes_done), (1, 1, 4));
        let WorkReply::Lease(again) = handle_work(&mut sh, WorkRequest::Lease { actor: "b".into() }, 4) else {
            panic!("not requeued")
        };
        assert_eq!(
            (again.item.work_id, again.item.episodes.len()),
            (1, 4),
            "the same work, so its episodes are the same"
        );
        assert_eq!(sh.requeue_unheard(Duration::ZERO, &|_, _| true), 0);
    }

    #[test]
    fn abandoning_the_queue_drops_waiting_and_leased_work() {
        let mut sh = Ledger::new(1, Duration::from_secs(60), LeaseKey::random().unwrap());
        sh.queue.push(item(1, 1));
        sh.queue.push(item(2, 1));
        let _ = handle_work(&mut sh, WorkRequest::Lease { actor: "a".into() }, 4);
        assert_eq!(sh.queue.abandon(), 2);
        assert!(sh.queue.is_drained());
    }
}
