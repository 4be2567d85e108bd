//! The leases one batch run holds (`actors.fill_tail`): the item it started with and those it
//! leased to fill envs that went idle at its tail, each renewed while its episodes run and
//! completed once its last episode is published; whatever is left is handed back together when
//! the run stops or fails, so that no episode is lost or doubled.

use proto::msg::{Lease, WorkItem};
use runtime::shutdown::Tasks;
use std::collections::BTreeSet;

/// Whether `next`'s episodes may join a run of `run`'s items: the same task, kind,
/// incarnation and adapter slot, an adapter version the run acts with (`acting`) that `next`
/// accepts, and (`obs_kept`) the run keeps observations wherever `next` needs them. Then each
/// episode of `next` is what a run of its own would give, but for the rows it shares the
/// policy's batch with.
pub fn joins(run: &WorkItem, acting: u64, next: &WorkItem, obs_kept: bool) -> bool {
    next.task == run.task
        && next.kind == run.kind
        && next.epoch == run.epoch
        && next.adapter_slot == run.adapter_slot
        && next.min_policy_version <= acting
        && obs_kept
}

/// One lease of the run and the episodes of it not yet published.
pub struct Held {
    /// The lease, as the coordinator gave it.
    pub lease: Lease,
    left: BTreeSet<u64>,
    renewals: Option<Tasks>,
}

impl Held {
    /// `lease` with all its episodes to run, renewed by `renewals` until it is closed.
    pub fn new(lease: Lease, renewals: Option<Tasks>) -> Self {
        let left = lease.item.episodes.iter().map(|e| e.episode_id).collect();
        Held { lease, left, renewals }
    }

    /// The lease renewed from now on by the tasks `start` spawns, unless it is already.
    pub fn renewed(mut self, start: impl FnOnce(&Lease) -> Tasks) -> Self {
        if self.renewals.is_none() {
            self.renewals = Some(start(&self.lease));
        }
        self
    }

    /// Stops the renewals: the lease is then completed or handed back.
    pub async fn close(mut self) -> Lease {
        if let Some(mut r) = self.renewals.take() {
            r.shutdown().await;
        }
        self.lease
    }
}

/// The leases a run holds, at most `max` at once.
pub struct Holding {
    held: Vec<Held>,
    max: usize,
}

impl Holding {
    /// A run that may hold `max` leases (1: no tail is filled).
    pub fn new(max: usize) -> Self {
        Holding { held: vec![], max: max.max(1) }
    }

    /// Takes `h` on.
    pub fn hold(&mut self, h: Held) {
        self.held.push(h);
    }

    /// Whether another lease may join.
    pub fn room(&self) -> bool {
        self.held.len() < self.max
    }

    /// The lease whose episode `episode` is, among those not yet published.
    pub fn lease_of(&self, episode: u64) -> Option<&Lease> {
        self.held.iter().find(|h| h.left.contains(&episode)).map(|h| &h.lease)
    }

    /// Marks `episode` published: the lease it belonged to when it was that lease's last, to
    /// be completed.
    pub fn published(&mut self, episode: u64) -> Option<Held> {
        let i = self.held.iter().position(|h| h.left.contains(&episode))?;
        self.held[i].left.remove(&episode);
        self.held[i].left.is_empty().then(|| self.held.remove(i))
    }

    /// Every lease still held (the run stopped or failed: each goes back to the queue).
    pub fn rest(self) -> Vec<Held> {
        self.held
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proto::msg::{EpisodeSpec, WorkKind};

    fn item(work_id: u64, episodes: &[u64]) -> WorkItem {
        WorkItem {
            work_id,
            epoch: 1,
            kind: WorkKind::Eval,
            stage: 0,
            task: "a".into(),
            episodes: episodes.iter().map(|&id| EpisodeSpec { episode_id: id, init_state: 0, seed: 0 }).collect(),
            min_policy_version: 2,
            adapter_slot: None,
            trains_version: 0,
        }
    }

    fn lease(id: u64, episodes: &[u64]) -> Lease {
        Lease { lease_id: id, deadline_ms: 1000, item: item(id, episodes), tag: vec![] }
    }

    #[test]
    fn each_lease_completes_with_its_own_last_episode_in_any_order() {
        let mut h = Holding::new(2);
        h.hold(Held::new(lease(1, &[10, 11]), None));
        assert!(h.room());
        h.hold(Held::new(lease(2, &[20, 21]), None));
        assert!(!h.room(), "two leases are the bound");
        assert_eq!(h.lease_of(20).map(|l| l.lease_id), Some(2));
        assert!(h.published(20).is_none());
        assert!(h.published(10).is_none());
        assert_eq!(h.published(21).map(|d| d.lease.lease_id), Some(2), "the second item ends first");
        assert!(h.room());
        assert!(h.lease_of(21).is_none(), "a published episode belongs to no lease held");
        assert!(h.published(21).is_none(), "published twice: nothing completes twice");
        assert_eq!(h.published(11).map(|d| d.lease.lease_id), Some(1));
        assert!(h.rest().is_empty());
    }

    #[test]
    fn what_is_left_when_a_run_stops_is_every_lease_with_an_episode_unpublished() {
        let mut h = Holding::new(2);
        h.hold(Held::new(lease(1, &[10]), None));
        h.hold(Held::new(lease(2, &[20]), None));
        h.published(10);
        let rest: Vec<u64> = h.rest().iter().map(|d| d.lease.lease_id).collect();
        assert_eq!(rest, vec![2]);
        let mut one = Holding::new(0);
        one.hold(Held::new(lease(3, &[30]), None));
        assert!(!one.room(), "a bound of 0 holds one lease: the run's own");
    }

    #[test]
    fn only_an_item_a_run_of_its_own_would_run_the_same_way_joins() {
        let run = item(1, &[1]);
        assert!(joins(&run, 2, &item(2, &[2]), true));
        assert!(!joins(&run, 2, &item(2, &[2]), false), "it needs observations the run does not keep");
        assert!(!joins(&run, 1, &item(2, &[2]), true), "it needs a newer adapter than the run acts with");
        let other = |f: &dyn Fn(&mut WorkItem)| {
            let mut n = item(2, &[2]);
            f(&mut n);
            joins(&run, 2, &n, true)
        };
        assert!(!other(&|n| n.task = "b".into()));
        assert!(!other(&|n| n.kind = WorkKind::Train));
        assert!(!other(&|n| n.epoch = 2));
        assert!(!other(&|n| n.adapter_slot = Some("a".into())));
        assert!(other(&|n| n.stage = 3), "a later stage of the same task and adapter runs the same way");
    }
}
