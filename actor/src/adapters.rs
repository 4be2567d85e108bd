//! The adapters an actor knows and what its policy holds, pure bookkeeping.
//!
//! Adapters are ordered by (epoch, version): a newer incarnation's adapter replaces an older
//! one's even when its version number is lower (a resumed learner), and an older
//! incarnation's is refused. Any peer of an unsecured run can put an adapter on the topic, so
//! an actor follows the versions the coordinator's leases vouch for (the learner's own word,
//! as the coordinator takes it): an adapter beyond them waits aside until a lease reaches it,
//! and one that never is (version 2⁶⁴−1, a future epoch) can neither pin the policy nor make
//! the learner's next adapters look old.

use proto::msg::{AdapterVersion, Epoch};
use std::collections::BTreeMap;

/// Slots an actor keeps adapters for (DWE: one per task of the stream); a new slot past it
/// is refused, so that slot names cannot fill the actor's memory.
pub const MAX_SLOTS: usize = 256;

/// Adapters per slot kept aside beyond what leases vouched for (the lowest are kept: the
/// learner's next one is among them, a forged huge version is dropped first).
pub const AHEAD_PER_SLOT: usize = 4;

/// The adapters this actor knows (newest per slot) and what its policy holds.
#[derive(Default)]
pub struct Adapters {
    /// Newest adapter seen per slot (from the topic or `adapter/latest`), within what leases
    /// vouched for.
    pub seen: BTreeMap<String, AdapterVersion>,
    /// (epoch, version) loaded into the policy per slot.
    pub loaded: BTreeMap<String, (Epoch, u64)>,
    /// Adapters that did not load, or were refused on arrival (bad slot, too many slots).
    pub refused: u64,
    /// The newest (epoch, version) a lease has named (None: no lease yet).
    vouched: Option<(Epoch, u64)>,
    /// Adapters beyond `vouched`, per slot, lowest first.
    ahead: BTreeMap<String, Vec<AdapterVersion>>,
}

impl Adapters {
    /// Takes an adapter heard on the topic or from `adapter/latest`.
    pub fn offer(&mut self, a: AdapterVersion) {
        if let Err(why) = proto::names::name("adapter slot", &a.slot) {
            self.refused += 1;
            tracing::warn!(epoch = a.epoch, version = a.version, refused = self.refused, "refused an adapter: {why}");
            return;
        }
        let beyond = self.vouched.is_some_and(|v| (a.epoch, a.version) > v);
        // Slots aside and slots that act are bounded apart: forged slots beyond the leases
        // cannot take the places of the learner's.
        let (known, count) = if beyond {
            (self.ahead.contains_key(&a.slot), self.ahead.len())
        } else {
            (self.seen.contains_key(&a.slot), self.seen.len())
        };
        if !known && count >= MAX_SLOTS {
            self.refused += 1;
            tracing::warn!(slot = %a.slot, refused = self.refused, "refused an adapter of a new slot: this actor keeps {MAX_SLOTS} slots at most");
            return;
        }
        if beyond {
            self.set_aside(a);
            return;
        }
        match self.seen.get(&a.slot) {
            Some(c) if a.epoch < c.epoch => {
                tracing::info!(
                    epoch = a.epoch,
                    version = a.version,
                    current = c.epoch,
                    "refused an adapter of an older incarnation of the run"
                );
            }
            Some(c) if (a.epoch, a.version) <= (c.epoch, c.version) => {}
            _ => {
                self.seen.insert(a.slot.clone(), a);
            }
        }
    }

    /// A lease named incarnation `epoch` and adapter `version`: adapters up to it may act.
    /// Those seen beyond it go aside; those aside within it come forward.
    pub fn vouch(&mut self, epoch: Epoch, version: u64) {
        let v = self.vouched.map_or((epoch, version), |old| old.max((epoch, version)));
        self.vouched = Some(v);
        let beyond: Vec<String> =
            self.seen.iter().filter(|(_, a)| (a.epoch, a.version) > v).map(|(s, _)| s.clone()).collect();
        for slot in beyond {
            let a = self.seen.remove(&slot).expect("listed above");
            self.set_aside(a);
        }
        let ahead = std::mem::take(&mut self.ahead);
        for a in ahead.into_values().flatten() {
            self.offer(a);
        }
    }

    fn set_aside(&mut self, a: AdapterVersion) {
        let list = self.ahead.entry(a.slot.clone()).or_default();
        if list.iter().any(|b| (b.epoch, b.version) == (a.epoch, a.version)) {
            return;
        }
        tracing::debug!(epoch = a.epoch, version = a.version, slot = %a.slot, "an adapter beyond what leases name waits aside");
        list.push(a);
        list.sort_by_key(|b| (b.epoch, b.version));
        list.truncate(AHEAD_PER_SLOT);
    }

    /// Forgets `a`, which did not load (its slot falls back to what the learner serves);
    /// the number refused so far.
    pub fn refuse(&mut self, a: &AdapterVersion) -> u64 {
        if self.seen.get(&a.slot).is_some_and(|s| (s.epoch, s.version) == (a.epoch, a.version)) {
            self.seen.remove(&a.slot);
        }
        self.refused += 1;
        self.refused
    }
    /// Highest version of incarnation `epoch` loaded into the policy.
    pub fn version(&self, epoch: Epoch) -> Option<u64> {
        self.loaded.values().filter(|(e, _)| *e == epoch).map(|(_, v)| *v).max()
    }
    /// Highest version of `epoch` seen.
    pub fn known(&self, epoch: Epoch) -> Option<u64> {
        self.seen.values().filter(|a| a.epoch == epoch).map(|a| a.version).max()
    }
    /// Whether `a` is newer than what its slot holds.
    pub fn is_pending(&self, a: &AdapterVersion) -> bool {
        self.loaded.get(&a.slot).is_none_or(|&l| (a.epoch, a.version) > l)
    }
    /// The seen adapters newer than what their slot holds.
    pub fn pending(&self) -> Vec<AdapterVersion> {
        self.seen.values().filter(|a| self.is_pending(a)).cloned().collect()
    }
    /// Whether a newer adapter than loaded is waiting (asked on every idle reply: no copies).
    pub fn newer(&self) -> bool {
        self.seen.values().any(|a| self.is_pending(a))
    }
    /// The slot of the newest adapter: what acts when a work item names none.
    pub fn current_slot(&self) -> String {
        self.seen
            .values()
            .max_by_key(|a| (a.epoch, a.version))
            .map(|a| a.slot.clone())
            .unwrap_or_else(|| "default".into())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn adapter(epoch: Epoch, version: u64, slot: &str) -> AdapterVersion {
        AdapterVersion {
            epoch,
            version,
            stage: 1,
            slot: slot.into(),
            safetensors: Default::default(),
            config_json: String::new(),
            base_delta: Default::default(),
        }
    }

    #[test]
    fn a_resumed_learners_lower_versions_replace_the_old_incarnations_and_old_ones_are_refused() {
        let mut a = Adapters::default();
        a.offer(adapter(1, 9, "default"));
        a.loaded.insert("default".into(), (1, 9));
        assert!(!a.newer());
        // The run resumed: incarnation 2's learner starts again from its checkpoint at 4.
        a.offer(adapter(2, 4, "default"));
        assert!(a.newer(), "a newer incarnation's version 4 must replace incarnation 1's 9");
        assert_eq!(a.known(2), Some(4));
        assert_eq!(a.version(2), None, "not loaded yet");
        a.loaded.insert("default".into(), (2, 4));
        assert_eq!(a.version(2), Some(4));
        // The old learner's last words arrive late: refused.
        a.offer(adapter(1, 10, "default"));
        assert_eq!(a.seen["default"].epoch, 2);
        assert!(!a.newer());
        // Within an incarnation, versions only go up.
        a.offer(adapter(2, 3, "default"));
        assert_eq!(a.seen["default"].version, 4);
        a.offer(adapter(2, 5, "task-b"));
        assert_eq!(a.current_slot(), "task-b");
        // What swaps in next: each slot's adapter newer than the one it holds, and no other.
        let next: Vec<(String, u64)> = a.pending().into_iter().map(|p| (p.slot, p.version)).collect();
        assert_eq!(next, [("task-b".to_string(), 5)]);
    }

    #[test]
    fn an_adapter_that_does_not_load_is_forgotten_and_the_loaded_one_stays() {
        let mut a = Adapters::default();
        a.offer(adapter(2, 4, "default"));
        a.loaded.insert("default".into(), (2, 4));
        let forged = adapter(2, u64::MAX, "default");
        a.offer(forged.clone());
        assert!(a.newer());
        assert_eq!(a.refuse(&forged), 1);
        assert!(!a.newer(), "nothing left to load");
        assert_eq!(
            (a.version(2), a.known(2)),
            (Some(4), None),
            "the loaded version stands; the learner is asked again"
        );
        a.offer(adapter(2, 5, "default"));
        assert!(a.newer(), "the learner's next version loads as usual");
    }

    #[test]
    fn a_forged_version_or_epoch_beyond_the_leases_neither_pins_nor_blocks_the_learners_adapters() {
        let mut a = Adapters::default();
        // Forged before any lease: taken at first, then set aside by the first lease.
        a.offer(adapter(1, u64::MAX, "default"));
        a.offer(adapter(9, 1, "default"));
        a.vouch(1, 1);
        assert_eq!(a.known(1), None, "nothing the lease names yet");
        a.offer(adapter(1, 1, "default"));
        assert_eq!((a.known(1), a.current_slot().as_str()), (Some(1), "default"), "the learner's version 1 acts");
        a.loaded.insert("default".into(), (1, 1));
        // The learner's version 2 comes before the lease that names it: it waits aside, then acts.
        a.offer(adapter(1, 2, "default"));
        assert!(!a.newer(), "beyond the leases: not loaded yet");
        a.vouch(1, 2);
        assert_eq!(a.known(1), Some(2));
        assert!(a.newer());
        // The forged ones never come forward, whatever the leases name later in epoch 1.
        a.vouch(1, 1_000);
        assert_eq!(a.known(1), Some(2));
        assert!(a.seen.values().all(|s| s.epoch == 1 && s.version == 2));
        // A resumed run's next incarnation comes forward when a lease names it.
        a.offer(adapter(2, 2, "default"));
        assert_eq!(a.known(2), None);
        a.vouch(2, 2);
        assert_eq!(a.known(2), Some(2));
    }

    #[test]
    fn slot_names_are_checked_and_bounded_in_number() {
        let mut a = Adapters::default();
        a.offer(adapter(1, 1, "../x"));
        assert_eq!((a.refused, a.seen.len()), (1, 0));
        for i in 0..MAX_SLOTS + 10 {
            a.offer(adapter(1, 1, &format!("slot-{i}")));
        }
        assert_eq!(a.seen.len(), MAX_SLOTS);
        assert_eq!(a.refused, 11);
        a.offer(adapter(1, 2, "slot-0"));
        assert_eq!(a.seen["slot-0"].version, 2, "a known slot still takes new versions");
        // Forged slots beyond what leases name fill only the places aside.
        let mut b = Adapters::default();
        b.vouch(1, 1);
        for i in 0..MAX_SLOTS + 10 {
            b.offer(adapter(9, 1, &format!("forged-{i}")));
        }
        b.offer(adapter(1, 1, "task-a"));
        assert_eq!(b.known(1), Some(1), "the learner's new slot still acts");
    }
}
