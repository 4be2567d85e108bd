//! The ledger's side of the learner: its incarnation's id and turn (a learner of its own
//! host, `learner.remote`), and its adapter version, from its own answers and from the
//! adapter topic, one version at a time.

use super::Ledger;
use crate::refusals::Refused;
use proto::msg::*;
use std::time::{Duration, Instant};

/// The id of incarnation `epoch`'s learner (its liveliness token): one per incarnation, so a
/// learner of an older one is never taken for the current one.
pub fn learner_id(epoch: Epoch) -> String {
    format!("learner-{epoch}")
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

/// How long an assigned learner may take to declare itself alive before it counts as dead.
pub const LEARNER_JOIN_GRACE: Duration = Duration::from_secs(60);

impl Ledger {
    /// Where the learner of the current incarnation stands.
    pub fn learner_slot(&self) -> &LearnerSlot {
        &self.learner_slot
    }

    /// The learner's turn moves to `slot` (opened for a learner of its own host to take, or
    /// taken by one).
    pub fn set_learner_slot(&mut self, slot: LearnerSlot) {
        self.learner_slot = slot;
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
        let alive = self.learner_alive();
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
    use crate::handlers::learner_join::handle_join;
    use runtime::alive::Change;

    #[test]
    fn a_remote_learner_takes_one_turn_per_incarnation_and_learns_when_it_is_over() {
        let mut ledger = Ledger::new(3, Duration::from_secs(60), LeaseKey::random().unwrap());
        let ask = |serving| LearnerJoin { host: "h/1".into(), serving };
        let other = LearnerJoin { host: "g/2".into(), serving: None };
        assert_eq!(
            handle_join(&mut ledger, ask(None)),
            LearnerAssignment::Local,
            "a run with a local learner sends joiners away"
        );
        let checkpoint = vec![FileHash { path: "learner/stage-1/state.json".into(), sha256: "ab".into(), size: 2 }];
        ledger.learner_slot = LearnerSlot::Open(Turn { resume_stage: 1, checkpoint: checkpoint.clone() });
        let turn = LearnerAssignment::Assigned {
            epoch: 3,
            id: "learner-3".into(),
            resume_stage: 1,
            checkpoint,
            lease_key: ledger.lease_key.bytes().to_vec(),
        };
        assert_eq!(handle_join(&mut ledger, ask(None)), turn);
        assert_eq!(
            handle_join(&mut ledger, ask(None)),
            turn,
            "an answer that was lost is given again to the same learner"
        );
        assert_eq!(handle_join(&mut ledger, other), LearnerAssignment::Busy { epoch: 3 }, "a second learner stands by");
        assert_eq!(
            handle_join(&mut ledger, ask(Some(3))),
            LearnerAssignment::Busy { epoch: 3 },
            "the serving one goes on"
        );
        assert_eq!(
            handle_join(&mut ledger, ask(Some(2))),
            LearnerAssignment::Superseded { epoch: 3 },
            "an older one stops"
        );
        // Its token comes and goes: it is gone, and a new incarnation's turn is open.
        assert_eq!(ledger.remote_learner_gone(), None, "not yet alive, within the grace");
        ledger.learners.apply(&Change::Joined("learner-3".into()));
        assert_eq!(ledger.remote_learner_gone(), None);
        ledger.learners.apply(&Change::Left("learner-3".into()));
        assert!(ledger.remote_learner_gone().unwrap().contains("liveliness token vanished"));
        ledger.epoch = 4;
        ledger.learner_slot = LearnerSlot::Open(Turn { resume_stage: 1, checkpoint: vec![] });
        assert_eq!(
            handle_join(&mut ledger, ask(Some(3))),
            LearnerAssignment::Superseded { epoch: 4 },
            "the presumed-dead one learns it is over"
        );
        assert!(matches!(handle_join(&mut ledger, ask(None)), LearnerAssignment::Assigned { epoch: 4, .. }));
    }

    #[test]
    fn adapter_versions_on_the_topic_advance_one_at_a_time() {
        let mut ledger = Ledger::new(2, Duration::from_secs(60), LeaseKey::random().unwrap());
        let a = |epoch, version| AdapterVersion {
            epoch,
            version,
            stage: 1,
            slot: "default".into(),
            safetensors: Default::default(),
            config_json: String::new(),
            base_delta: Default::default(),
        };
        ledger.offer_adapter(&a(2, 40));
        assert_eq!(
            (ledger.version, ledger.refusals().refused_adapters),
            (0, 0),
            "not taken before the learner tells its version"
        );
        ledger.learner_says(2, 0);
        ledger.offer_adapter(&a(2, 1));
        ledger.offer_adapter(&a(2, 1));
        ledger.offer_adapter(&a(1, 2));
        assert_eq!((ledger.version, ledger.refusals().refused_adapters, ledger.version_unsure), (1, 0, false));
        ledger.offer_adapter(&a(2, u64::MAX));
        assert_eq!((ledger.version, ledger.refusals().refused_adapters, ledger.version_unsure), (1, 1, true));
        ledger.offer_adapter(&a(2, 2));
        assert_eq!(ledger.version, 2);
        // The next version on the topic moves what the queue leases on, not the learner's word.
        assert_eq!(ledger.learner_version, 0, "only the learner's own answers move learner_version");
        ledger.learner_says(1, 7);
        assert_eq!(ledger.learner_version, 0, "an answer of another incarnation is not this one's");
        ledger.learner_says(2, 2);
        assert_eq!((ledger.version, ledger.learner_version), (2, 2));
    }
}
