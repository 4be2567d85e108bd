//! Work leasing, pure logic: a FIFO of work items, the leases out, and what goes back.
//!
//! Work is pulled: whoever asks first gets the next item, so fast actors take more. A lease
//! not completed by its deadline, released by its actor, or held by an actor whose liveliness
//! token vanished goes back to the front of the queue. Consumers drop duplicates by episode
//! id, so a re-run never counts twice.

use proto::msg::{Lease, WorkItem};
use std::collections::{BTreeMap, VecDeque};
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio::sync::Notify;

/// A lease out with an actor.
#[derive(Debug, Clone)]
struct Out {
    item: WorkItem,
    actor: String,
    deadline: Instant,
}

/// The queue.
#[derive(Debug)]
pub struct WorkQueue {
    pending: VecDeque<WorkItem>,
    out: BTreeMap<u64, Out>,
    next_lease: u64,
    timeout: Duration,
    finished: bool,
    /// Who was last leased each work item: only that actor's results for it count.
    holders: BTreeMap<u64, String>,
    /// Notified whenever work enters the queue (pushed, released, taken back), so that idle
    /// actors are told at once instead of polling.
    ready: Arc<Notify>,
}

impl WorkQueue {
    /// A queue whose leases last `timeout`.
    pub fn new(timeout: Duration) -> Self {
        WorkQueue {
            pending: VecDeque::new(),
            out: BTreeMap::new(),
            next_lease: 1,
            timeout,
            finished: false,
            holders: BTreeMap::new(),
            ready: Arc::new(Notify::new()),
        }
    }

    /// Adds work at the back.
    pub fn push(&mut self, item: WorkItem) {
        self.pending.push_back(item);
        self.ready.notify_one();
    }

    /// What is notified when work enters the queue (one stored permit when nobody waits).
    pub fn ready(&self) -> Arc<Notify> {
        self.ready.clone()
    }

    /// Leases the next item to `actor`, unless it already holds `cap` leases (a role is
    /// bounded to the work it can do: one actor cannot take the whole queue).
    pub fn lease(&mut self, actor: &str, now: Instant, cap: usize) -> Option<Lease> {
        if self.held_by(actor) >= cap {
            return None;
        }
        let item = self.pending.pop_front()?;
        let lease_id = self.next_lease;
        self.next_lease += 1;
        self.holders.insert(item.work_id, actor.to_string());
        self.out.insert(lease_id, Out { item: item.clone(), actor: actor.to_string(), deadline: now + self.timeout });
        Some(Lease { lease_id, deadline_ms: self.timeout.as_millis() as u64, item, tag: vec![] })
    }

    /// Marks a lease done and gives its item back; None when it is not out with that actor
    /// (expired and re-leased).
    pub fn complete(&mut self, actor: &str, lease_id: u64) -> Option<WorkItem> {
        match self.out.get(&lease_id) {
            Some(o) if o.actor == actor => self.out.remove(&lease_id).map(|o| o.item),
            _ => None,
        }
    }

    /// Puts a lease back at the front; false when it is not out with that actor.
    pub fn release(&mut self, actor: &str, lease_id: u64) -> bool {
        match self.out.get(&lease_id) {
            Some(o) if o.actor == actor => {
                let o = self.out.remove(&lease_id).unwrap();
                self.pending.push_front(o.item);
                self.ready.notify_one();
                true
            }
            _ => false,
        }
    }

    /// Gives a lease a full timeout again from `now` (long work renews before its deadline);
    /// false when it is not out with that actor.
    pub fn renew(&mut self, actor: &str, lease_id: u64, now: Instant) -> bool {
        match self.out.get_mut(&lease_id) {
            Some(o) if o.actor == actor => {
                o.deadline = now + self.timeout;
                true
            }
            _ => false,
        }
    }

    /// Takes back every lease past its deadline; returns (lease, work id, actor).
    pub fn expire(&mut self, now: Instant) -> Vec<(u64, u64, String)> {
        let late: Vec<u64> = self.out.iter().filter(|(_, o)| o.deadline <= now).map(|(&id, _)| id).collect();
        self.requeue(late)
    }

    /// Takes back every lease of `actor` (its token vanished).
    pub fn actor_left(&mut self, actor: &str) -> Vec<(u64, u64, String)> {
        let theirs: Vec<u64> = self.out.iter().filter(|(_, o)| o.actor == actor).map(|(&id, _)| id).collect();
        self.requeue(theirs)
    }

    fn requeue(&mut self, ids: Vec<u64>) -> Vec<(u64, u64, String)> {
        let mut back = vec![];
        for id in ids.into_iter().rev() {
            let o = self.out.remove(&id).unwrap();
            back.push((id, o.item.work_id, o.actor.clone()));
            self.pending.push_front(o.item);
        }
        if !back.is_empty() {
            self.ready.notify_one();
        }
        back
    }

    /// How many leases `actor` holds.
    pub fn held_by(&self, actor: &str) -> usize {
        self.out.values().filter(|o| o.actor == actor).count()
    }

    /// The actor work item `work_id` was last leased to (it may have completed it since):
    /// the one whose results for it count.
    pub fn holder(&self, work_id: u64) -> Option<&str> {
        self.holders.get(&work_id).map(String::as_str)
    }

    /// Nothing pending and nothing out.
    pub fn is_drained(&self) -> bool {
        self.pending.is_empty() && self.out.is_empty()
    }

    /// Items waiting.
    pub fn pending(&self) -> usize {
        self.pending.len()
    }

    /// Leases out.
    pub fn out(&self) -> usize {
        self.out.len()
    }

    /// Drops every item, waiting or out, and returns how many: a new incarnation issues its
    /// own work, and what the old one leased is refused when it comes back.
    pub fn abandon(&mut self) -> usize {
        let n = self.pending.len() + self.out.len();
        self.pending.clear();
        self.out.clear();
        self.holders.clear();
        n
    }

    /// Drops everything (the run is over) and answers Finished from now on.
    pub fn finish(&mut self) {
        self.pending.clear();
        self.out.clear();
        self.holders.clear();
        self.finished = true;
    }

    /// Whether the run is over.
    pub fn is_finished(&self) -> bool {
        self.finished
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proto::msg::{EpisodeSpec, WorkKind};

    fn item(work_id: u64) -> WorkItem {
        WorkItem {
            work_id,
            epoch: 1,
            kind: WorkKind::Train,
            stage: 1,
            task: "t".into(),
            episodes: vec![EpisodeSpec { episode_id: work_id * 10, init_state: 0, seed: 0 }],
            min_policy_version: 0,
            adapter_slot: None,
            trains_version: 1,
        }
    }

    #[test]
    fn a_renewed_lease_outlives_its_first_deadline_and_only_its_holder_renews() {
        let mut q = WorkQueue::new(Duration::from_secs(10));
        q.push(item(1));
        let t0 = Instant::now();
        let l = q.lease("a", t0, 8).unwrap();
        assert!(!q.renew("b", l.lease_id, t0 + Duration::from_secs(8)), "another actor cannot renew it");
        assert!(q.renew("a", l.lease_id, t0 + Duration::from_secs(8)));
        assert!(q.expire(t0 + Duration::from_secs(12)).is_empty(), "renewed at 8 s: due at 18 s");
        assert_eq!(q.expire(t0 + Duration::from_secs(18)).len(), 1);
        assert!(!q.renew("a", l.lease_id, t0 + Duration::from_secs(19)), "an expired lease is gone");
    }

    #[tokio::test]
    async fn work_entering_the_queue_is_notified() {
        let mut q = WorkQueue::new(Duration::from_secs(10));
        let ready = q.ready();
        let notified = |r: &Arc<Notify>| {
            let r = r.clone();
            async move { tokio::time::timeout(Duration::from_millis(50), r.notified()).await.is_ok() }
        };
        assert!(!notified(&ready).await, "nothing pushed yet");
        q.push(item(1));
        assert!(notified(&ready).await, "pushed");
        let t0 = Instant::now();
        let l = q.lease("a", t0, 8).unwrap();
        assert!(!notified(&ready).await, "a lease takes work out: nothing to tell");
        assert!(q.release("a", l.lease_id) && notified(&ready).await, "released");
        let l = q.lease("a", t0, 8).unwrap();
        assert_eq!(q.expire(t0 + Duration::from_secs(11)).len(), 1);
        assert!(notified(&ready).await, "expired: back in the queue");
        let _ = (q.lease("a", t0, 8).unwrap(), l);
        assert_eq!(q.actor_left("a").len(), 1);
        assert!(notified(&ready).await, "its actor left: back in the queue");
    }

    #[test]
    fn fast_actors_take_more() {
        let mut q = WorkQueue::new(Duration::from_secs(60));
        for i in 0..4 {
            q.push(item(i));
        }
        let now = Instant::now();
        let a1 = q.lease("fast", now, 8).unwrap();
        assert!(q.complete("fast", a1.lease_id).is_some());
        let a2 = q.lease("fast", now, 8).unwrap();
        let b1 = q.lease("slow", now, 8).unwrap();
        assert!(q.complete("fast", a2.lease_id).is_some());
        let a3 = q.lease("fast", now, 8).unwrap();
        assert_eq!((a1.item.work_id, a2.item.work_id, b1.item.work_id, a3.item.work_id), (0, 1, 2, 3));
        assert!(q.lease("fast", now, 8).is_none());
        assert!(!q.is_drained());
    }

    #[test]
    fn expired_leases_go_back_first() {
        let mut q = WorkQueue::new(Duration::from_secs(10));
        q.push(item(1));
        q.push(item(2));
        let t0 = Instant::now();
        let l = q.lease("a", t0, 8).unwrap();
        assert!(q.expire(t0 + Duration::from_secs(5)).is_empty());
        let back = q.expire(t0 + Duration::from_secs(11));
        assert_eq!(back, vec![(l.lease_id, 1, "a".to_string())]);
        // The late completion of an expired lease is refused; the re-lease gets a new id.
        assert!(q.complete("a", l.lease_id).is_none());
        let again = q.lease("b", t0, 8).unwrap();
        assert_eq!(again.item.work_id, 1);
        assert_ne!(again.lease_id, l.lease_id);
    }

    #[test]
    fn a_dead_actors_work_is_requeued() {
        let mut q = WorkQueue::new(Duration::from_secs(60));
        for i in 0..3 {
            q.push(item(i));
        }
        let now = Instant::now();
        q.lease("dead", now, 8).unwrap();
        q.lease("dead", now, 8).unwrap();
        let alive = q.lease("alive", now, 8).unwrap();
        let back = q.actor_left("dead");
        assert_eq!(back.len(), 2);
        assert_eq!(q.pending(), 2);
        assert!(q.complete("alive", alive.lease_id).is_some());
        let ids: Vec<u64> = (0..2).map(|_| q.lease("alive", now, 8).unwrap().item.work_id).collect();
        assert_eq!(ids, vec![0, 1], "requeued in their original order");
    }

    #[test]
    fn an_actor_holds_at_most_its_cap_and_the_last_holder_is_known() {
        let mut q = WorkQueue::new(Duration::from_secs(60));
        for i in 0..4 {
            q.push(item(i));
        }
        let now = Instant::now();
        let a = [q.lease("greedy", now, 2).unwrap(), q.lease("greedy", now, 2).unwrap()];
        assert!(q.lease("greedy", now, 2).is_none(), "a third lease is over its cap");
        assert_eq!(q.held_by("greedy"), 2);
        let b = q.lease("other", now, 2).unwrap();
        assert_eq!((q.holder(0), q.holder(2), q.holder(3)), (Some("greedy"), Some("other"), None));
        assert!(q.complete("greedy", a[0].lease_id).is_some());
        assert_eq!(q.holder(0), Some("greedy"), "completed work keeps its holder: its results may come after");
        assert!(q.lease("greedy", now, 2).is_some(), "below its cap again");
        q.actor_left("other");
        let again = q.lease("third", now, 2).unwrap();
        assert_eq!((again.item.work_id, q.holder(2)), (b.item.work_id, Some("third")), "a re-lease moves it");
    }

    #[test]
    fn release_only_by_the_holder() {
        let mut q = WorkQueue::new(Duration::from_secs(60));
        q.push(item(1));
        let l = q.lease("a", Instant::now(), 8).unwrap();
        assert!(!q.release("b", l.lease_id));
        assert!(q.release("a", l.lease_id));
        assert_eq!(q.pending(), 1);
        q.finish();
        assert!(q.is_finished() && q.is_drained());
    }

    #[test]
    fn only_the_holder_completes_a_lease() {
        let mut q = WorkQueue::new(Duration::from_secs(60));
        q.push(item(1));
        q.push(item(2));
        assert_eq!(q.out(), 0);
        let l = q.lease("a", Instant::now(), 8).unwrap();
        q.lease("c", Instant::now(), 8).unwrap();
        assert_eq!(q.out(), 2);
        assert!(q.complete("b", l.lease_id).is_none(), "another actor's completion is refused");
        assert_eq!(q.out(), 2, "and the lease is still out with its holder");
        assert_eq!(q.complete("a", l.lease_id).map(|i| i.work_id), Some(1));
        assert!(q.complete("a", l.lease_id).is_none(), "a lease completes once");
    }
}
