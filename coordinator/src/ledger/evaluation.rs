//! The ledger's evaluation bookkeeping: the episodes an evaluation issued and the admission
//! rule for their results (the holder of the episode's lease, this incarnation, the issued
//! work, stage, task, state and adapter version, the first answer only).

use super::Ledger;
use crate::refusals::Refused;
use proto::msg::*;
use std::collections::BTreeMap;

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

impl Ledger {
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
}

#[cfg(test)]
mod tests {
    use super::super::tests::item;
    use super::*;
    use crate::handlers::work::handle_work;
    use std::time::Duration;

    #[test]
    fn only_results_that_answer_an_open_evaluation_episode_count() {
        let mut ledger = Ledger::new(2, Duration::from_secs(60), LeaseKey::random().unwrap());
        ledger
            .eval_open
            .insert(7, OpenEval { work_id: 3, stage: 1, task: "t".into(), init_state: 4, min_policy_version: 5 });
        ledger.queue.push(WorkItem { kind: WorkKind::Eval, ..item(3, 2) });
        assert!(matches!(handle_work(&mut ledger, WorkRequest::Lease { actor: "a".into() }, 4), WorkReply::Lease(_)));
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
            ledger.offer_eval(bad);
        }
        ledger.offer_eval(refused(&|r| r.epoch = 1));
        // Another actor's result for the episode a holds, sent on its own key: not counted.
        ledger.offer_eval(refused(&|r| r.actor = "b".into()));
        assert!(ledger.eval.is_empty());
        assert_eq!(
            (ledger.refusals().refused_results, ledger.refusals().stale, ledger.refusals().foreign_results),
            (6, 1, 1)
        );
        ledger.offer_eval(good.clone());
        ledger.offer_eval(refused(&|r| r.success = false));
        assert_eq!(ledger.eval[&7], good, "the first answer counts");
        assert_eq!(ledger.refusals().duplicate_results, 1);
    }

    #[test]
    fn an_evaluation_opens_its_episodes_counts_their_results_and_refuses_late_ones_once_closed() {
        let mut ledger = Ledger::new(2, Duration::from_secs(60), LeaseKey::random().unwrap());
        let spec = |episode_id, init_state| EpisodeSpec { episode_id, init_state, seed: 0 };
        let eval = |work_id, task: &str, episodes| WorkItem {
            kind: WorkKind::Eval,
            task: task.into(),
            episodes,
            min_policy_version: 5,
            ..item(work_id, 2)
        };
        let expected = ledger.open_evaluation(
            1,
            5,
            vec![eval(3, "t", vec![spec(10, 0), spec(11, 1)]), eval(4, "u", vec![spec(12, 0)])],
        );
        assert_eq!(expected, BTreeMap::from([("t".to_string(), vec![10, 11]), ("u".to_string(), vec![12])]));
        assert_eq!(ledger.pending(), 2, "the evaluation's items are queued");
        let WorkReply::Lease(l) = handle_work(&mut ledger, WorkRequest::Lease { actor: "a".into() }, 4) else {
            panic!("the evaluation's first item was not leased")
        };
        assert_eq!(l.item.work_id, 3);
        let r = EvalResult {
            episode_id: 10,
            epoch: 2,
            work_id: 3,
            stage: 1,
            task: "t".into(),
            init_state: 0,
            policy_version: 5,
            actor: "a".into(),
            success: true,
            steps: 9,
            error: None,
        };
        ledger.offer_eval(r.clone());
        assert_eq!(ledger.result(10), Some(&r));
        assert_eq!(ledger.result(11), None);
        ledger.close_evaluation();
        assert_eq!(ledger.result(10), None, "a closed evaluation's results are recorded, not kept");
        ledger.offer_eval(EvalResult { episode_id: 11, init_state: 1, ..r });
        assert_eq!((ledger.result(11), ledger.refusals().refused_results), (None, 1), "a late answer is refused");
    }
}
