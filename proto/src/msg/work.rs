//! The work queue's messages: episodes, work items, leases and their tags, the requests and
//! replies of the `work` queryable.

use super::Trajectory;
use serde::{Deserialize, Serialize};

/// One episode to run: which initial state of the task, with which seed.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct EpisodeSpec {
    /// Unique in the run; consumers drop duplicates by it.
    pub episode_id: u64,
    /// Index into the task's fixed set of initial states.
    pub init_state: u32,
    /// Seed of the environment and of the policy's sampling for this episode.
    pub seed: u64,
}

/// The run's incarnation: a number the coordinator raises at every start, resume and learner
/// restart, and persists before it hands anything out. Work items, leases, trajectories,
/// results and adapter versions carry the one they belong to; a receiver refuses what comes
/// from an older incarnation (and says so), so that a resumed run's actors switch to the
/// resumed learner's adapters even though their version numbers are lower.
pub type Epoch = u64;

/// What a work item asks for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum WorkKind {
    /// Sampled rollouts for GRPO: all episodes share one initial state (a group).
    Train,
    /// Greedy evaluation episodes; results go to `eval/{actor}`.
    Eval,
}

/// A unit of work the coordinator hands out: episodes of one task.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WorkItem {
    /// Unique in the run; a train item is one GRPO group.
    pub work_id: u64,
    /// The incarnation that issued it; its episodes and results carry it on.
    pub epoch: Epoch,
    /// Train or eval.
    pub kind: WorkKind,
    /// Stage index: 0 is the base model's evaluation, k ≥ 1 the k-th task of the stream.
    pub stage: u32,
    /// Suite task name.
    pub task: String,
    /// The episodes to run.
    pub episodes: Vec<EpisodeSpec>,
    /// The actor must act with at least this adapter version (on-policy bound).
    pub min_policy_version: u64,
    /// For per-task adapters (DWE): which adapter slot acts; None = the current one.
    pub adapter_slot: Option<String>,
    /// A train item: the adapter version its round's update publishes (round r of a stage
    /// that began at version f trains version f + r + 1), so that every update trains on
    /// exactly its round's groups whichever finish first; 0 for evaluation.
    pub trains_version: u64,
}

/// A leased work item with its lease id and deadline.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Lease {
    /// Identifies this lease (a re-leased item gets a new one).
    pub lease_id: u64,
    /// Milliseconds the actor has before the item goes back to the queue.
    pub deadline_ms: u64,
    /// The work.
    pub item: WorkItem,
    /// [`LeaseKey::tag`] of (incarnation, work item, its update, actor): every trajectory of the item
    /// carries it back, so that the learner takes only work the coordinator leased to its
    /// sender.
    #[serde(with = "serde_bytes")]
    pub tag: Vec<u8>,
}

/// The secret the coordinator and the learner share (never an actor): the coordinator tags
/// each lease with it, the learner checks the tag of each trajectory.
#[derive(Clone, PartialEq, Eq)]
pub struct LeaseKey(Vec<u8>);

impl std::fmt::Debug for LeaseKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("LeaseKey(…)") // a secret is never printed
    }
}

impl LeaseKey {
    /// The environment variable that hands a local learner its key (never a flag: the
    /// command line of a process is world-readable).
    pub const ENV: &'static str = "CRL_LEASE_KEY";

    /// A fresh random key (32 bytes from the kernel).
    pub fn random() -> std::io::Result<LeaseKey> {
        let mut b = vec![0u8; 32];
        std::io::Read::read_exact(&mut std::fs::File::open("/dev/urandom")?, &mut b)?;
        Ok(LeaseKey(b))
    }

    /// The key as hex (for [`LeaseKey::ENV`]).
    pub fn to_hex(&self) -> String {
        self.0.iter().map(|b| format!("{b:02x}")).collect()
    }

    /// A key from its hex form.
    pub fn from_hex(s: &str) -> Result<LeaseKey, String> {
        let s = s.trim();
        if s.len() != 64 || !s.bytes().all(|c| c.is_ascii_hexdigit()) {
            return Err(format!("{}: expected 64 hex digits", Self::ENV));
        }
        Ok(LeaseKey((0..32).map(|i| u8::from_str_radix(&s[2 * i..2 * i + 2], 16).expect("checked hex")).collect()))
    }

    /// The key's bytes (for the learner's assignment).
    pub fn bytes(&self) -> &[u8] {
        &self.0
    }

    /// From bytes received in a [`LearnerAssignment`].
    pub fn from_bytes(b: &[u8]) -> Result<LeaseKey, String> {
        (b.len() == 32)
            .then(|| LeaseKey(b.to_vec()))
            .ok_or_else(|| format!("a lease key has 32 bytes, not {}", b.len()))
    }

    fn mac(&self, epoch: Epoch, work_id: u64, trains_version: u64, actor: &str) -> hmac::Hmac<sha2::Sha256> {
        use hmac::Mac;
        let mut m = hmac::Hmac::<sha2::Sha256>::new_from_slice(&self.0).expect("HMAC takes a key of any length");
        m.update(&epoch.to_le_bytes());
        m.update(&work_id.to_le_bytes());
        m.update(&trains_version.to_le_bytes());
        m.update(actor.as_bytes());
        m
    }

    /// HMAC-SHA256 of (incarnation, work item, the version it trains, actor): what
    /// [`Lease::tag`] holds.
    pub fn tag(&self, item: &WorkItem, actor: &str) -> Vec<u8> {
        use hmac::Mac;
        self.mac(item.epoch, item.work_id, item.trains_version, actor).finalize().into_bytes().to_vec()
    }

    /// Whether `t` carries the tag of a lease of its work item to its actor (compared in
    /// constant time): neither the item nor the update it is for can be made up.
    pub fn admits(&self, t: &Trajectory) -> bool {
        use hmac::Mac;
        self.mac(t.epoch, t.work_id, t.trains_version, &t.actor).verify_slice(&t.lease_tag).is_ok()
    }
}

/// What an actor asks of the coordinator's `work` queryable.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum WorkRequest {
    /// Give me a work item.
    Lease {
        /// Asking actor's id.
        actor: String,
    },
    /// I finished this lease: every episode was published.
    Complete {
        /// Actor id.
        actor: String,
        /// The lease.
        lease_id: u64,
        /// The incarnation the lease was given in.
        epoch: Epoch,
    },
    /// I am stopping: put this lease back in the queue now.
    Release {
        /// Actor id.
        actor: String,
        /// The lease.
        lease_id: u64,
        /// The incarnation the lease was given in.
        epoch: Epoch,
    },
    /// I am still working on this lease: its deadline starts again from now.
    Renew {
        /// Actor id.
        actor: String,
        /// The lease.
        lease_id: u64,
        /// The incarnation the lease was given in.
        epoch: Epoch,
    },
}

impl WorkRequest {
    /// The actor the request speaks for (it must be the one in its key, [`crate::keys::Keys::work`]).
    pub fn actor(&self) -> &str {
        match self {
            WorkRequest::Lease { actor }
            | WorkRequest::Complete { actor, .. }
            | WorkRequest::Release { actor, .. }
            | WorkRequest::Renew { actor, .. } => actor,
        }
    }
}

/// The coordinator's answer on `work`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum WorkReply {
    /// A work item, yours until the deadline.
    Lease(Lease),
    /// Nothing to do now; ask again after `retry_ms`.
    Idle {
        /// Suggested wait.
        retry_ms: u64,
    },
    /// The run is over: stop asking.
    Finished,
    /// Acknowledges Complete/Release.
    Ack,
    /// The request was not accepted (unknown or expired lease …).
    Rejected {
        /// Why.
        reason: String,
    },
}

/// The coordinator's notice on `work-ready` that work entered its queue: an idle actor asks
/// for a lease on hearing it, rather than when its retry is due.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WorkReady {
    /// The run's incarnation.
    pub epoch: Epoch,
    /// Items waiting when the notice was sent.
    pub pending: u64,
}

#[cfg(test)]
mod tests {
    use super::super::Tensor;
    use super::*;

    fn traj(actor: &str, work_id: u64, epoch: Epoch, trains_version: u64, lease_tag: Vec<u8>) -> Trajectory {
        Trajectory {
            episode_id: 1,
            epoch,
            work_id,
            group_size: 2,
            stage: 1,
            task: "t".into(),
            instruction: String::new(),
            init_state: 0,
            seed: 0,
            policy_version: 0,
            trains_version,
            actor: actor.into(),
            obs: vec![],
            tokens: Tensor::from_f32(vec![0], &[]),
            logp: Tensor::from_f32(vec![0], &[]),
            decision_steps: vec![],
            rewards: Tensor::from_f32(vec![0], &[]),
            success: false,
            error: None,
            lease_tag,
        }
    }

    #[test]
    fn a_lease_tag_admits_only_its_own_work_item_update_actor_incarnation_and_key() {
        let key = LeaseKey::random().unwrap();
        let item = WorkItem {
            work_id: 17,
            epoch: 3,
            kind: WorkKind::Train,
            stage: 1,
            task: "t".into(),
            episodes: vec![],
            min_policy_version: 4,
            adapter_slot: None,
            trains_version: 5,
        };
        let tag = key.tag(&item, "gpu1");
        assert_eq!(tag.len(), 32);
        assert!(key.admits(&traj("gpu1", 17, 3, 5, tag.clone())));
        assert!(!key.admits(&traj("gpu2", 17, 3, 5, tag.clone())), "another actor");
        assert!(!key.admits(&traj("gpu1", 18, 3, 5, tag.clone())), "another work item");
        assert!(!key.admits(&traj("gpu1", 17, 4, 5, tag.clone())), "another incarnation");
        assert!(!key.admits(&traj("gpu1", 17, 3, 6, tag.clone())), "another update");
        assert!(!key.admits(&traj("gpu1", 17, 3, 5, vec![])), "no tag");
        assert!(!LeaseKey::random().unwrap().admits(&traj("gpu1", 17, 3, 5, tag)), "another key");
        assert_eq!(LeaseKey::from_hex(&key.to_hex()).unwrap(), key);
        assert_eq!(LeaseKey::from_bytes(key.bytes()).unwrap(), key);
        assert!(LeaseKey::from_hex("abc").is_err() && LeaseKey::from_bytes(&[1, 2]).is_err());
        assert_eq!(format!("{key:?}"), "LeaseKey(…)", "a key is never printed");
    }
}
