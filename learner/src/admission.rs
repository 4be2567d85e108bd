//! Which episodes the learner takes, as one pure function: a trajectory that arrived on
//! `traj/{sender}` is refused unless it is in its sender's own name, from an actor whose access
//! stands, of the stage and tasks being trained, under a lease the coordinator gave its actor
//! for its work item, and well formed. A malformed member of a group is kept as an errored
//! member (its group still completes without it); everything else refused is dropped whole.

use proto::msg::{Epoch, LeaseKey, Trajectory};
use std::collections::BTreeSet;

/// What the learner knows when an episode arrives.
pub struct Gate<'a> {
    /// The incarnation this learner serves.
    pub epoch: Epoch,
    /// The stage being trained.
    pub stage: u32,
    /// Its tasks.
    pub tasks: &'a [String],
    /// The coordinator's lease key (None: leases are not checked).
    pub lease_key: Option<&'a LeaseKey>,
    /// Actors whose access was revoked.
    pub revoked: &'a BTreeSet<String>,
    /// `grpo.group_size`.
    pub group_size: u32,
}

/// Why an episode is refused, in the words the learner logs.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Refusal {
    /// Put on another actor's key.
    OtherName,
    /// Its actor's access was revoked.
    Revoked,
    /// Of a stage or task this incarnation is not training.
    NotTrained,
    /// No lease of its work item to its actor covers it.
    NoLease,
    /// Malformed; `kept` when it stays in its group as an errored member.
    Malformed { why: String, kept: bool },
}

impl Refusal {
    /// The log line's message.
    pub fn message(&self) -> String {
        match self {
            Refusal::OtherName => "refused an episode in another actor's name".into(),
            Refusal::Revoked => "refused an episode from an actor whose access was revoked".into(),
            Refusal::NotTrained => "refused an episode of a stage or task not being trained".into(),
            Refusal::NoLease => "refused an episode that no lease of its work item to its actor covers".into(),
            Refusal::Malformed { why, .. } => format!("refused a malformed episode: {why}"),
        }
    }
}

/// Whether the learner takes `t`, which arrived on `traj/{sender}`. Episodes of another
/// incarnation pass here: the groups drop and count them.
pub fn admit(t: &Trajectory, sender: &str, gate: &Gate) -> Result<(), Refusal> {
    if t.actor != sender {
        // Only the sender's own key is its to put on (the router's access control, with
        // `zenoh.security = "tls"`): an episode in another's name is nobody's.
        return Err(Refusal::OtherName);
    }
    if gate.revoked.contains(&t.actor) {
        return Err(Refusal::Revoked);
    }
    let current = t.epoch == gate.epoch;
    if current && (t.stage != gate.stage || !gate.tasks.contains(&t.task)) {
        // No work item of this incarnation asks for it: nonsense from a buggy or hostile peer.
        return Err(Refusal::NotTrained);
    }
    if current && gate.lease_key.is_some_and(|k| !k.admits(t)) {
        // Not work the coordinator leased to this actor (a made-up work item, or another's).
        return Err(Refusal::NoLease);
    }
    t.check(gate.group_size).map_err(|why| Refusal::Malformed { why, kept: t.group_size == gate.group_size })
}

#[cfg(test)]
mod tests {
    use super::*;
    use proto::msg::{DType, Tensor, WorkItem, WorkKind};

    fn episode(actor: &str) -> Trajectory {
        Trajectory {
            episode_id: 1,
            epoch: 3,
            work_id: 9,
            group_size: 2,
            stage: 1,
            task: "left".into(),
            instruction: "i".into(),
            init_state: 0,
            seed: 0,
            policy_version: 0,
            trains_version: 1,
            actor: actor.into(),
            obs: vec![],
            tokens: Tensor { dtype: DType::I64, shape: vec![1, 7], data: vec![0; 56] },
            logp: Tensor::from_f32(vec![1, 7], &[0.0; 7]),
            decision_steps: vec![1],
            rewards: Tensor::from_f32(vec![1], &[1.0]),
            success: true,
            error: None,
            lease_tag: vec![],
        }
    }

    fn tagged(key: &LeaseKey, mut t: Trajectory) -> Trajectory {
        let item = WorkItem {
            work_id: t.work_id,
            epoch: t.epoch,
            kind: WorkKind::Train,
            stage: t.stage,
            task: t.task.clone(),
            episodes: vec![],
            min_policy_version: 0,
            adapter_slot: None,
            trains_version: t.trains_version,
        };
        t.lease_tag = key.tag(&item, &t.actor);
        t
    }

    #[test]
    fn an_episode_passes_only_in_its_own_name_for_its_own_lease_of_the_stage_being_trained() {
        let key = LeaseKey::random().unwrap();
        let (tasks, revoked) = (vec!["left".to_string()], BTreeSet::from(["gone".to_string()]));
        let gate = Gate { epoch: 3, stage: 1, tasks: &tasks, lease_key: Some(&key), revoked: &revoked, group_size: 2 };
        let good = tagged(&key, episode("a"));
        assert_eq!(admit(&good, "a", &gate), Ok(()));
        assert_eq!(admit(&good, "b", &gate), Err(Refusal::OtherName));
        assert_eq!(admit(&tagged(&key, episode("gone")), "gone", &gate), Err(Refusal::Revoked));
        let mut other_task = good.clone();
        other_task.task = "right".into();
        assert_eq!(admit(&other_task, "a", &gate), Err(Refusal::NotTrained));
        let mut other_stage = good.clone();
        other_stage.stage = 2;
        assert_eq!(admit(&other_stage, "a", &gate), Err(Refusal::NotTrained));
        assert_eq!(admit(&episode("a"), "a", &gate), Err(Refusal::NoLease), "no tag");
        let mut moved = good.clone();
        moved.work_id = 10;
        assert_eq!(admit(&moved, "a", &gate), Err(Refusal::NoLease), "a tag covers its own work item only");
        // Another incarnation's episode passes here: the groups drop and count it.
        let mut old = episode("a");
        old.epoch = 2;
        assert_eq!(admit(&old, "a", &gate), Ok(()));
    }

    #[test]
    fn a_malformed_member_stays_in_its_group_and_a_misgrouped_one_does_not() {
        let (tasks, revoked) = (vec!["left".to_string()], BTreeSet::new());
        let gate = Gate { epoch: 3, stage: 1, tasks: &tasks, lease_key: None, revoked: &revoked, group_size: 2 };
        let mut short = episode("a");
        short.decision_steps = vec![1, 1];
        assert!(matches!(admit(&short, "a", &gate), Err(Refusal::Malformed { kept: true, .. })));
        let mut misgrouped = episode("a");
        misgrouped.group_size = 3;
        assert!(matches!(admit(&misgrouped, "a", &gate), Err(Refusal::Malformed { kept: false, .. })));
        assert!(Refusal::NoLease.message().contains("no lease"));
    }
}
