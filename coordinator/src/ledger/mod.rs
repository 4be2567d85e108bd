//! The run's ledger: what the coordinator's handlers ([`crate::handlers`]) learn and the
//! stage loop reads — the work queue and its leases, the open evaluation episodes and their
//! results, the learner's version and turn, the actors alive, and the counters of everything
//! refused — with the admission rules for results and adapters. This file holds the
//! queue's side (leases, revocations, completed work that must be heard of, incarnations);
//! `evaluation.rs` the evaluation episodes and their results, `learner.rs` the learner's turn
//! and version.

mod evaluation;
mod learner;

pub use evaluation::OpenEval;
pub use learner::{learner_id, LearnerSlot, Turn, LEARNER_JOIN_GRACE};

use crate::queue::WorkQueue;
use crate::refusals::{Refusals, Refused};
use proto::msg::*;
use runtime::alive::{AliveSet, Change};
use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio::sync::Notify;

/// What the handlers share with the stage loop.
pub struct Ledger {
    /// Work waiting, leased and done.
    queue: WorkQueue,
    /// Actors whose liveliness token is up.
    actors: AliveSet,
    /// Learners whose liveliness token is up (one id per incarnation: `learner-{epoch}`).
    learners: AliveSet,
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

/// The wait an idle actor is told before it asks again without a work-ready notice.
pub const IDLE_RETRY_MS: u64 = 500;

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

    /// Actors whose liveliness token is up.
    pub fn actors_alive(&self) -> usize {
        self.actors.0.len()
    }

    /// An actor's liveliness token came or went; one that left hands its leases back to the
    /// queue, returned as (lease, work, actor).
    pub fn actor_changed(&mut self, c: &Change) -> Vec<(u64, u64, String)> {
        self.actors.apply(c);
        match c {
            Change::Left(id) => self.queue.actor_left(id),
            Change::Joined(_) => vec![],
        }
    }

    /// A learner's liveliness token came or went.
    pub fn learner_changed(&mut self, c: &Change) {
        self.learners.apply(c);
    }

    /// Whether the learner of this incarnation has its liveliness token up.
    pub fn learner_alive(&self) -> bool {
        self.learners.0.contains(&self.learner_id())
    }

    /// Whether any learner, of any incarnation, has its liveliness token up.
    pub fn any_learner_alive(&self) -> bool {
        !self.learners.0.is_empty()
    }

    /// Work waiting for an actor.
    pub fn pending(&self) -> usize {
        self.queue.pending()
    }

    /// Leases out with actors.
    pub fn leases_out(&self) -> usize {
        self.queue.out()
    }

    /// Notified whenever work enters the queue (the work-ready notice).
    pub fn work_ready(&self) -> Arc<Notify> {
        self.queue.ready()
    }

    /// Queues `item` for the next actor that asks.
    pub fn push_work(&mut self, item: WorkItem) {
        self.queue.push(item);
    }

    /// The run hands out no more work: every request is answered `Finished`.
    pub fn finish(&mut self) {
        self.queue.finish();
    }

    /// Whether the run has stopped handing out work.
    pub fn is_finished(&self) -> bool {
        self.queue.is_finished()
    }

    /// `actor` completed lease `lease_id`: its work item, if the lease was out with it.
    pub fn complete_lease(&mut self, actor: &str, lease_id: u64) -> Option<WorkItem> {
        self.queue.complete(actor, lease_id)
    }

    /// `actor` renews lease `lease_id`; false if it is not out with it.
    pub fn renew_lease(&mut self, actor: &str, lease_id: u64, now: Instant) -> bool {
        self.queue.renew(actor, lease_id, now)
    }

    /// `actor` hands lease `lease_id` back unfinished; false if it is not out with it.
    pub fn release_lease(&mut self, actor: &str, lease_id: u64) -> bool {
        self.queue.release(actor, lease_id)
    }

    /// Leases past their deadline go back to the queue, returned as (lease, work, actor).
    pub fn expire_leases(&mut self, now: Instant) -> Vec<(u64, u64, String)> {
        self.queue.expire(now)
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
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::handlers::work::handle_work;

    /// A training item of stage 1, task t, with no episodes.
    pub(super) fn item(work_id: u64, epoch: Epoch) -> WorkItem {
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
        let mut ledger = Ledger::new(2, Duration::from_secs(60), LeaseKey::random().unwrap());
        ledger.queue.push(item(1, 2));
        let WorkReply::Lease(l) = handle_work(&mut ledger, WorkRequest::Lease { actor: "a".into() }, 4) else {
            panic!("no lease")
        };
        assert_eq!(
            l.tag,
            ledger.lease_key.tag(&item(1, 2), "a"),
            "the lease is tagged for its actor, item and incarnation"
        );
        // A resumed coordinator's queue numbers leases from 1 again: the same lease id from
        // the old incarnation must not complete the new one's work.
        for old in [
            WorkRequest::Complete { actor: "a".into(), lease_id: l.lease_id, epoch: 1 },
            WorkRequest::Renew { actor: "a".into(), lease_id: l.lease_id, epoch: 1 },
            WorkRequest::Release { actor: "a".into(), lease_id: l.lease_id, epoch: 1 },
        ] {
            match handle_work(&mut ledger, old, 4) {
                WorkReply::Rejected { reason } => {
                    assert!(reason.contains("incarnation 1") && reason.contains("incarnation 2"), "{reason}")
                }
                other => panic!("accepted an old incarnation's request: {other:?}"),
            }
        }
        assert_eq!((ledger.refusals().stale, ledger.queue.out(), ledger.train_episodes_done), (3, 1, 0));
        assert_eq!(
            handle_work(&mut ledger, WorkRequest::Complete { actor: "a".into(), lease_id: l.lease_id, epoch: 2 }, 4),
            WorkReply::Ack
        );
        assert_eq!(ledger.train_episodes_done, 4);
    }

    #[test]
    fn completed_work_that_was_never_heard_of_runs_again() {
        let mut ledger = Ledger::new(1, Duration::from_secs(60), LeaseKey::random().unwrap());
        let mut train = item(1, 1);
        train.episodes = (0..4).map(|k| EpisodeSpec { episode_id: 10 + k, init_state: 0, seed: k }).collect();
        ledger.queue.push(train);
        ledger.queue.push(WorkItem { kind: WorkKind::Eval, ..item(2, 1) });
        for _ in 0..2 {
            let WorkReply::Lease(l) = handle_work(&mut ledger, WorkRequest::Lease { actor: "a".into() }, 4) else {
                panic!("no lease")
            };
            assert_eq!(
                handle_work(
                    &mut ledger,
                    WorkRequest::Complete { actor: "a".into(), lease_id: l.lease_id, epoch: 1 },
                    4
                ),
                WorkReply::Ack
            );
        }
        assert_eq!((ledger.completed.len(), ledger.train_episodes_done), (2, 8));
        assert_eq!(ledger.requeue_unheard(Duration::from_secs(60), &|_, _| false), 0, "not before the grace is over");
        assert_eq!(
            ledger.requeue_unheard(Duration::ZERO, &|_, i| i.kind == WorkKind::Eval),
            1,
            "the train item's group never closed"
        );
        assert_eq!((ledger.queue.pending(), ledger.refusals().requeued, ledger.train_episodes_done), (1, 1, 4));
        let WorkReply::Lease(again) = handle_work(&mut ledger, WorkRequest::Lease { actor: "b".into() }, 4) else {
            panic!("not requeued")
        };
        assert_eq!(
            (again.item.work_id, again.item.episodes.len()),
            (1, 4),
            "the same work, so its episodes are the same"
        );
        assert_eq!(ledger.requeue_unheard(Duration::ZERO, &|_, _| true), 0);
    }

    #[test]
    fn abandoning_the_queue_drops_waiting_and_leased_work() {
        let mut ledger = Ledger::new(1, Duration::from_secs(60), LeaseKey::random().unwrap());
        ledger.queue.push(item(1, 1));
        ledger.queue.push(item(2, 1));
        let _ = handle_work(&mut ledger, WorkRequest::Lease { actor: "a".into() }, 4);
        assert_eq!(ledger.queue.abandon(), 2);
        assert!(ledger.queue.is_drained());
    }
}
