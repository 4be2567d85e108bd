//! GRPO groups from a stream of trajectories.
//!
//! A train work item is one group: G episodes from the same initial state. Episodes arrive in
//! any order, possibly twice (a re-leased item is re-run), possibly late. This module accepts
//! each episode id once, drops what is too stale for `max_policy_lag`, and releases complete
//! groups to the update their work item names (`trains_version`: a round's groups train
//! together, whichever round's groups complete first), with their advantages (paper, appendix
//! "GRPO Training Formulation"):
//!
//!   Â_i = (R_i − μ_R) / (σ_R + ε),  μ_R, σ_R the mean and standard deviation of the group's returns.

use proto::msg::{Epoch, Trajectory};
use std::collections::btree_map::Entry;
use std::collections::BTreeMap;

/// ε in the advantage's denominator.
pub const ADV_EPS: f32 = 1e-6;

/// Group-relative advantages of returns `r` (population standard deviation, as numpy's).
pub fn group_advantages(r: &[f32]) -> Vec<f32> {
    if r.is_empty() {
        return vec![];
    }
    let n = r.len() as f32;
    let mean = r.iter().sum::<f32>() / n;
    let std = (r.iter().map(|x| (x - mean).powi(2)).sum::<f32>() / n).sqrt();
    r.iter().map(|x| (x - mean) / (std + ADV_EPS)).collect()
}

/// What happened to an offered trajectory.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Offer {
    /// New episode, kept.
    Accepted,
    /// An episode id seen before: dropped.
    Duplicate,
    /// For an update already made, or acted with a policy more than `max_policy_lag`
    /// versions older than the one its update trains: dropped.
    Stale,
    /// For an update more than `max_policy_lag + 1` versions ahead: the coordinator leases
    /// round r only once the learner is at most `max_policy_lag` versions behind it, so no
    /// work item asks for it (counted as refused).
    Ahead,
    /// Ran for a work item of another incarnation of the run: dropped.
    OtherIncarnation,
}

/// A complete group ready to train on.
#[derive(Debug, Clone)]
pub struct Group {
    /// Work item id.
    pub work_id: u64,
    /// The adapter version the update on it publishes.
    pub trains_version: u64,
    /// Episodes without simulator errors, with their advantages.
    pub episodes: Vec<(Trajectory, f32)>,
    /// Episodes that ended in a simulator error (not trained on).
    pub errors: usize,
}

impl Group {
    /// A group whose returns are all equal carries no gradient.
    pub fn is_degenerate(&self) -> bool {
        self.episodes.iter().all(|(_, a)| *a == 0.0)
    }
}

/// Counters the learner reports.
#[derive(Debug, Default, Clone, serde::Serialize, serde::Deserialize, PartialEq)]
pub struct Counts {
    /// Unique episodes accepted.
    pub accepted: u64,
    /// Duplicates dropped.
    pub duplicates: u64,
    /// Stale episodes dropped.
    pub stale: u64,
    /// Episodes of another incarnation of the run dropped.
    #[serde(default)]
    pub other_incarnation: u64,
    /// Episodes with simulator errors.
    pub errors: u64,
    /// Episodes refused as malformed (a NaN, a wrong shape): kept in their group as failed
    /// members so that the group completes, never trained on.
    #[serde(default)]
    pub refused: u64,
    /// Groups whose rewards were all equal.
    pub degenerate_groups: u64,
    /// Groups released.
    pub groups: u64,
}

/// A set of ids kept as disjoint inclusive ranges (start → end): episode ids come from
/// contiguous blocks, so the learner's memory of the ids it accepted, and the copy in each
/// checkpoint, stay a handful of ranges however long the run.
#[derive(Debug, Default, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(transparent)]
pub struct IdRanges(BTreeMap<u64, u64>);

impl IdRanges {
    /// Whether `id` is in the set.
    pub fn contains(&self, id: u64) -> bool {
        self.0.range(..=id).next_back().is_some_and(|(_, &end)| id <= end)
    }

    /// Adds `id`, merging it with the ranges it touches; false if it was there.
    pub fn insert(&mut self, id: u64) -> bool {
        if self.contains(id) {
            return false;
        }
        let (mut start, mut end) = (id, id);
        if let Some((&s, &e)) = self.0.range(..id).next_back() {
            if e.checked_add(1) == Some(id) {
                start = s;
            }
        }
        if let Some(after) = id.checked_add(1).and_then(|next| self.0.remove(&next)) {
            end = after;
        }
        self.0.insert(start, end);
        true
    }

    /// How many ids.
    pub fn len(&self) -> u64 {
        self.0.iter().map(|(s, e)| e - s + 1).sum()
    }

    /// Whether it holds no id.
    pub fn is_empty(&self) -> bool {
        self.0.is_empty()
    }

    /// How many ranges hold them.
    pub fn ranges(&self) -> usize {
        self.0.len()
    }
}

impl FromIterator<u64> for IdRanges {
    fn from_iter<I: IntoIterator<Item = u64>>(ids: I) -> Self {
        let mut set = IdRanges::default();
        for id in ids {
            set.insert(id);
        }
        set
    }
}

/// Pending groups and the set of episode ids seen.
#[derive(Debug, Default)]
pub struct Groups {
    pending: BTreeMap<u64, Vec<Trajectory>>,
    /// Complete groups by the version their update publishes.
    ready: BTreeMap<u64, Vec<Group>>,
    /// Work ids of the groups closed since the stage began (the coordinator's check that
    /// completed work reached the learner).
    closed: Vec<u64>,
    seen: IdRanges,
    /// The incarnation whose work items this learner trains on.
    epoch: Epoch,
    /// Counters.
    pub counts: Counts,
}

impl Groups {
    /// Groups for incarnation `epoch`, remembering the ids accepted before a restart.
    pub fn with_seen(epoch: Epoch, seen: IdRanges) -> Self {
        Groups { seen, epoch, ..Default::default() }
    }

    /// Every episode id accepted so far.
    pub fn seen(&self) -> &IdRanges {
        &self.seen
    }

    /// Offers a trajectory while the learner is at adapter `version`; completes its group
    /// when the last member arrives. Its update (from `t.trains_version − 1`) must be still to
    /// come, and the adapter it acted with at most `max_policy_lag` versions older than that.
    pub fn offer(&mut self, t: Trajectory, version: u64, max_policy_lag: u64) -> Offer {
        if t.epoch != self.epoch {
            self.counts.other_incarnation += 1;
            return Offer::OtherIncarnation;
        }
        if self.seen.contains(t.episode_id) {
            self.counts.duplicates += 1;
            return Offer::Duplicate;
        }
        if t.trains_version > version.saturating_add(max_policy_lag).saturating_add(1) {
            self.counts.refused += 1;
            return Offer::Ahead;
        }
        let trained_at = t.trains_version.saturating_sub(1);
        if t.trains_version <= version || t.policy_version.saturating_add(max_policy_lag) < trained_at {
            self.counts.stale += 1;
            return Offer::Stale;
        }
        self.seen.insert(t.episode_id);
        self.counts.accepted += 1;
        self.counts.errors += t.error.is_some() as u64;
        let work_id = t.work_id;
        let size = t.group_size as usize;
        let members = self.pending.entry(work_id).or_default();
        members.push(t);
        if members.len() >= size {
            let members = self.pending.remove(&work_id).unwrap();
            let group = Self::close(work_id, members);
            self.closed.push(work_id);
            self.counts.groups += 1;
            self.counts.degenerate_groups += group.is_degenerate() as u64;
            self.ready.entry(group.trains_version).or_default().push(group);
        }
        Offer::Accepted
    }

    fn close(work_id: u64, members: Vec<Trajectory>) -> Group {
        let trains_version = members[0].trains_version;
        let (ok, bad): (Vec<_>, Vec<_>) = members.into_iter().partition(|t| t.error.is_none());
        let returns: Vec<f32> = ok.iter().map(|t| t.ret()).collect();
        let adv = group_advantages(&returns);
        Group { work_id, trains_version, episodes: ok.into_iter().zip(adv).collect(), errors: bad.len() }
    }

    /// Complete groups waiting, for any update.
    pub fn ready(&self) -> usize {
        self.ready.values().map(Vec::len).sum()
    }

    /// The groups of the update from adapter `version` (those that train `version + 1`), in
    /// work-id order, once `n` (a round's `groups_per_update`) are complete: the order in which
    /// actors finish them changes neither which groups an update trains on nor their order in
    /// its batch.
    pub fn take(&mut self, n: usize, version: u64) -> Option<Vec<Group>> {
        match self.ready.entry(version + 1) {
            Entry::Occupied(e) if e.get().len() >= n => {
                let mut groups = e.remove();
                groups.sort_by_key(|g| g.work_id);
                Some(groups)
            }
            _ => None,
        }
    }

    /// Work ids of the groups closed since [`Groups::clear_pending`].
    pub fn closed(&self) -> &[u64] {
        &self.closed
    }

    /// Drops pending partial groups that can no longer be used, and forgets which groups
    /// closed (at a stage's start).
    pub fn clear_pending(&mut self) -> usize {
        let n = self.pending.len();
        self.pending.clear();
        self.closed.clear();
        n
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proto::msg::{DType, Tensor};

    /// An episode of work item `work_id` acted with adapter `version`, for the update after it.
    fn traj(episode_id: u64, work_id: u64, version: u64, reward: f32) -> Trajectory {
        Trajectory {
            episode_id,
            epoch: 0,
            work_id,
            group_size: 4,
            stage: 1,
            task: "t".into(),
            instruction: "i".into(),
            init_state: 0,
            seed: 0,
            policy_version: version,
            trains_version: version.saturating_add(1),
            actor: "a".into(),
            obs: vec![],
            tokens: Tensor { dtype: DType::I64, shape: vec![1, 7], data: vec![0; 56] },
            logp: Tensor::from_f32(vec![1, 7], &[0.0; 7]),
            decision_steps: vec![1],
            rewards: Tensor::from_f32(vec![1], &[reward]),
            success: reward > 0.0,
            error: None,
            lease_tag: vec![],
        }
    }

    #[test]
    fn advantages_match_the_vectors_python_is_tested_against() {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../python/tests/data/grpo_advantages.json");
        let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
        assert_eq!(v["eps"].as_f64().unwrap() as f32, ADV_EPS);
        for case in v["cases"].as_array().unwrap() {
            let r: Vec<f32> = case["returns"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap() as f32).collect();
            let want: Vec<f32> =
                case["advantages"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap() as f32).collect();
            let got = group_advantages(&r);
            assert!(
                got.iter().zip(&want).all(|(g, w)| (g - w).abs() < 1e-5) && got.len() == want.len(),
                "{r:?}: {got:?} vs {want:?}"
            );
        }
    }

    #[test]
    fn advantages_match_a_hand_computed_group() {
        // R = [1, 0, 0, 1]: μ = 0.5, σ = 0.5 → Â = ±1 (up to ε).
        let a = group_advantages(&[1.0, 0.0, 0.0, 1.0]);
        for (x, e) in a.iter().zip([1.0, -1.0, -1.0, 1.0]) {
            assert!((x - e).abs() < 1e-5, "{a:?}");
        }
        // R = [1, 0, 0, 0]: μ = 0.25, σ = √0.1875 = 0.4330 → Â = [1.7321, −0.5774 ×3].
        let a = group_advantages(&[1.0, 0.0, 0.0, 0.0]);
        assert!((a[0] - 1.7320508).abs() < 1e-4 && (a[1] + 0.5773503).abs() < 1e-4, "{a:?}");
        assert_eq!(group_advantages(&[1.0, 1.0, 1.0]), vec![0.0, 0.0, 0.0]);
    }

    #[test]
    fn each_episode_counts_once_and_groups_complete() {
        let mut g = Groups::default();
        for (e, r) in [(1, 1.0), (2, 0.0), (3, 0.0)] {
            assert_eq!(g.offer(traj(e, 10, 0, r), 0, 0), Offer::Accepted);
        }
        assert_eq!(g.offer(traj(2, 10, 0, 0.0), 0, 0), Offer::Duplicate);
        assert_eq!(g.ready(), 0);
        assert_eq!(g.offer(traj(4, 10, 0, 1.0), 0, 0), Offer::Accepted);
        let groups = g.take(1, 0).unwrap();
        assert_eq!(groups[0].episodes.len(), 4);
        assert_eq!(g.closed(), [10], "a closed group stays listed after it is taken");
        assert_eq!(g.counts.accepted, 4);
        assert_eq!(g.counts.duplicates, 1);
        assert!(g.take(1, 0).is_none());
    }

    /// An episode of work item `work_id` acted with adapter `acted` for the update that
    /// publishes `trains`.
    fn for_update(episode_id: u64, work_id: u64, acted: u64, trains: u64, reward: f32) -> Trajectory {
        Trajectory { trains_version: trains, ..traj(episode_id, work_id, acted, reward) }
    }

    #[test]
    fn stale_episodes_are_dropped_by_the_lag_bound_at_their_update() {
        let mut g = Groups::default();
        // The learner at 5, lag 1: the update from 5 publishes 6 and trains on episodes acted with 4 or 5.
        assert_eq!(g.offer(for_update(1, 1, 4, 6, 1.0), 5, 1), Offer::Accepted);
        assert_eq!(g.offer(for_update(2, 1, 3, 6, 1.0), 5, 1), Offer::Stale, "two versions behind its update");
        assert_eq!(g.offer(for_update(3, 2, 5, 5, 1.0), 5, 1), Offer::Stale, "its update was made");
        assert_eq!(g.offer(for_update(4, 3, 5, 7, 1.0), 5, 1), Offer::Accepted, "the next round: trained from 6");
        // An update further ahead than any round leased so far; the top of the range overflows nothing.
        assert_eq!(g.offer(for_update(5, 4, 6, 8, 1.0), 5, 1), Offer::Ahead);
        assert_eq!(g.offer(for_update(6, 4, u64::MAX, u64::MAX, 1.0), 5, 1), Offer::Ahead);
        assert_eq!(g.offer(for_update(7, 4, 6, 7, 1.0), u64::MAX, 1), Offer::Stale);
        assert_eq!((g.counts.stale, g.counts.refused, g.counts.accepted), (3, 2, 2));
    }

    #[test]
    fn an_update_trains_its_own_rounds_groups_whichever_complete_first() {
        let mut g = Groups::default();
        // Lag 1: round 1 (work 3, 4; trains 2) is acted with version 0 and completes before
        // round 0 (work 1, 2; trains 1), whose work 2 is slow.
        for (work, trains) in [(4, 2), (1, 1), (3, 2)] {
            for e in 0..4 {
                g.offer(for_update(work * 10 + e, work, 0, trains, (e % 2) as f32), 0, 1);
            }
        }
        assert_eq!(g.ready(), 3);
        assert!(g.take(2, 0).is_none(), "round 0 waits for its slow group; round 1's do not stand in");
        for e in 0..4 {
            g.offer(for_update(20 + e, 2, 0, 1, (e % 2) as f32), 0, 1);
        }
        let round0: Vec<u64> = g.take(2, 0).unwrap().iter().map(|x| x.work_id).collect();
        assert_eq!(round0, [1, 2]);
        let round1: Vec<u64> = g.take(2, 1).unwrap().iter().map(|x| x.work_id).collect();
        assert_eq!(round1, [3, 4], "in work-id order, not the order they completed in");
        assert_eq!(g.ready(), 0);
    }

    #[test]
    fn degenerate_and_errored_groups_are_reported() {
        let mut g = Groups::default();
        for e in 0..3 {
            g.offer(traj(e, 7, 0, 0.0), 0, 0);
        }
        let mut bad = traj(3, 7, 0, 0.0);
        bad.error = Some("boom".into());
        g.offer(bad, 0, 0);
        let groups = g.take(1, 0).unwrap();
        assert!(groups[0].is_degenerate());
        assert_eq!(groups[0].errors, 1);
        assert_eq!(groups[0].episodes.len(), 3);
        assert_eq!(g.counts.degenerate_groups, 1);
        assert_eq!(g.counts.errors, 1);
    }

    #[test]
    fn seen_ids_survive_a_restart() {
        let mut g = Groups::with_seen(0, [5].into_iter().collect());
        assert_eq!(g.offer(traj(5, 1, 0, 1.0), 0, 0), Offer::Duplicate);
        // What a checkpoint saves: the ids from before and every id accepted since.
        g.offer(traj(6, 1, 0, 1.0), 0, 0);
        assert!(g.seen().contains(5) && g.seen().contains(6) && !g.seen().is_empty() && g.seen().len() == 2);
        assert!(IdRanges::default().is_empty());
    }

    #[test]
    fn groups_are_counted_as_they_close_and_a_stage_start_drops_the_partial_ones() {
        let mut g = Groups::default();
        for e in 0..4 {
            g.offer(traj(e, 1, 0, (e % 2) as f32), 0, 0);
        }
        for (e, work) in [(10, 2), (11, 2), (20, 3)] {
            g.offer(traj(e, work, 0, 1.0), 0, 0);
        }
        assert_eq!((g.counts.groups, g.counts.degenerate_groups, g.closed()), (1, 0, &[1][..]));
        assert_eq!(g.clear_pending(), 2, "work items 2 and 3 were still partial");
        assert!(g.closed().is_empty() && g.clear_pending() == 0);
    }

    #[test]
    fn episodes_of_another_incarnation_are_dropped_and_counted() {
        let mut g = Groups::with_seen(3, IdRanges::default());
        let mut old = traj(1, 1, 0, 1.0);
        old.epoch = 2;
        assert_eq!(g.offer(old, 0, 0), Offer::OtherIncarnation);
        let mut current = traj(1, 1, 0, 1.0);
        current.epoch = 3;
        assert_eq!(g.offer(current, 0, 0), Offer::Accepted, "the id was not taken by the refused episode");
        assert_eq!((g.counts.other_incarnation, g.counts.accepted), (1, 1));
    }

    #[test]
    fn accepted_ids_compact_to_ranges() {
        let mut ids = IdRanges::default();
        for id in (100..200).rev().chain(0..50).chain([u64::MAX, u64::MAX - 1, 60]) {
            assert!(ids.insert(id), "{id}");
        }
        assert!(!ids.insert(150) && !ids.insert(0) && !ids.insert(u64::MAX));
        assert_eq!((ids.len(), ids.ranges()), (153, 4), "{ids:?}");
        assert!(
            ids.contains(49)
                && !ids.contains(50)
                && ids.contains(60)
                && !ids.contains(61)
                && ids.contains(199)
                && !ids.contains(200)
        );
        for id in 50..60 {
            ids.insert(id);
        }
        assert_eq!(ids.ranges(), 3, "filling the gap merges both sides: {ids:?}");
        let text = serde_json::to_string(&ids).unwrap();
        assert_eq!(serde_json::from_str::<IdRanges>(&text).unwrap(), ids, "a checkpoint keeps the ranges: {text}");
    }
}
