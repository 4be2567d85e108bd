//! Which work a stage hands out, as pure functions of the config: the training rounds (GRPO
//! groups, each on one initial state with its own seeds) and the evaluation chunks (every
//! initial state of every task, each episode seeded by its task and state alone, so that every
//! stage evaluates the same episodes). The stage loop queues what these return.

use crate::seeds::{hash_seed, task_hash};
use crate::suites::Plan;
use anyhow::Result;
use proto::config::{Method, RunConfig};
use proto::msg::{EpisodeSpec, Epoch, WorkItem, WorkKind};

/// Hands out a work id and `n` episode ids (the run's counters, saved as they advance).
pub(super) type NextIds<'a> = dyn FnMut(usize) -> Result<(u64, Vec<u64>)> + 'a;

/// A stage's training budget in episodes (`stage.episodes_per_task` per task, plus
/// `stage.extra_episodes`) and the rounds of `groups_per_update` groups that cover it.
pub(super) fn rounds(cfg: &RunConfig, tasks: &[String]) -> (u32, u32) {
    let budget: u32 = tasks.iter().map(|t| cfg.episodes_for(t)).sum();
    (budget, budget.div_ceil(cfg.grpo.group_size * cfg.grpo.groups_per_update).max(1))
}

/// Where training round `round` stands: what it starts from and what it trains.
pub(super) struct Round {
    /// Its index in the stage.
    pub index: u32,
    /// The learner's version when the stage began.
    pub first_version: u64,
    /// The adapter version its episodes must act with at least.
    pub due: u64,
}

/// The groups of training round `round.index` of `stage`: `groups_per_update` work items of
/// `group_size` episodes, the tasks taken in turn, each group on one initial state drawn from
/// the training pool (`stage.train_init_states`, else every state), and the version its
/// update publishes.
pub(super) fn training_round(
    cfg: &RunConfig,
    plan: &Plan,
    epoch: Epoch,
    stage: u32,
    tasks: &[String],
    round: &Round,
    next_ids: &mut NextIds,
) -> Result<Vec<WorkItem>> {
    let (g, u) = (cfg.grpo.group_size, cfg.grpo.groups_per_update);
    let mut items = Vec::with_capacity(u as usize);
    for i in 0..u {
        let task = &tasks[((round.index * u + i) as usize) % tasks.len()];
        let pool = training_pool(cfg, plan, task);
        let seed = hash_seed(&[cfg.run.seed, stage as u64, round.index as u64, i as u64]);
        let init_state = (seed % pool as u64) as u32;
        let (work_id, ids) = next_ids(g as usize)?;
        let episodes = ids
            .iter()
            .enumerate()
            .map(|(k, &episode_id)| EpisodeSpec { episode_id, init_state, seed: hash_seed(&[seed, k as u64]) })
            .collect();
        items.push(WorkItem {
            work_id,
            epoch,
            kind: WorkKind::Train,
            stage,
            task: task.clone(),
            episodes,
            min_policy_version: round.due,
            // DWE trains one adapter per task; every other method trains the current one.
            adapter_slot: (cfg.run.method == Method::Dwe).then(|| task.clone()),
            trains_version: round.first_version + round.index as u64 + 1,
        });
    }
    Ok(items)
}

/// How many of `task`'s initial states training draws from: its first
/// `stage.train_init_states` (every state when 0). Evaluated states beyond them are unseen.
pub(super) fn training_pool(cfg: &RunConfig, plan: &Plan, task: &str) -> u32 {
    let n_init = plan.n_init.get(task).copied().unwrap_or(1);
    match cfg.stage.train_init_states {
        0 => n_init,
        k => k.min(n_init),
    }
}

/// The evaluation of `stage` with adapter `version`: every training and held-out task on its
/// first `stage.eval_init_states` initial states (every state when 0), in chunks of
/// `stage.eval_chunk` episodes, each episode seeded by the run seed, its task and its state.
pub(super) fn evaluation(
    cfg: &RunConfig,
    plan: &Plan,
    epoch: Epoch,
    stage: u32,
    version: u64,
    next_ids: &mut NextIds,
) -> Result<Vec<WorkItem>> {
    let mut items = vec![];
    for task in plan.train.iter().chain(plan.held_out.iter()) {
        let n_init = plan.n_init[task];
        let n = match cfg.stage.eval_init_states {
            0 => n_init,
            k => k.min(n_init),
        };
        let states: Vec<u32> = (0..n).collect();
        for chunk in states.chunks(cfg.stage.eval_chunk as usize) {
            let (work_id, ids) = next_ids(chunk.len())?;
            let episodes = chunk
                .iter()
                .zip(&ids)
                .map(|(&init_state, &episode_id)| EpisodeSpec {
                    episode_id,
                    init_state,
                    seed: hash_seed(&[cfg.run.seed, task_hash(task), init_state as u64]),
                })
                .collect();
            items.push(WorkItem {
                work_id,
                epoch,
                kind: WorkKind::Eval,
                stage,
                task: task.clone(),
                episodes,
                min_policy_version: version,
                adapter_slot: eval_slot(cfg, plan, stage, task),
                trains_version: 0,
            });
        }
    }
    Ok(items)
}

/// The adapter a DWE evaluation of `task` after `stage` uses: the task's own once it has been
/// trained, else the base's; other methods evaluate the current adapter (`None`).
pub(super) fn eval_slot(cfg: &RunConfig, plan: &Plan, stage: u32, task: &str) -> Option<String> {
    if cfg.run.method != Method::Dwe {
        return None;
    }
    let trained = plan.train.iter().take(stage as usize).any(|t| t == task);
    Some(if trained { task.to_string() } else { "base".to_string() })
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::BTreeMap;

    fn plan() -> Plan {
        Plan {
            train: vec!["a".into(), "b".into()],
            held_out: vec!["h".into()],
            n_init: BTreeMap::from([("a".into(), 16), ("b".into(), 16), ("h".into(), 5)]),
        }
    }

    /// Consecutive ids, as the run's counters hand them out.
    fn counter() -> impl FnMut(usize) -> Result<(u64, Vec<u64>)> {
        let (mut work, mut episode) = (0u64, 0u64);
        move |n| {
            work += 1;
            let ids = (episode..episode + n as u64).collect();
            episode += n as u64;
            Ok((work, ids))
        }
    }

    #[test]
    fn a_round_is_groups_of_one_state_each_with_the_version_its_update_publishes() {
        let mut cfg = RunConfig::default();
        (cfg.grpo.group_size, cfg.grpo.groups_per_update, cfg.stage.train_init_states) = (4, 3, 2);
        let tasks = vec!["a".to_string(), "b".to_string()];
        let round = Round { index: 1, first_version: 10, due: 10 };
        let items = training_round(&cfg, &plan(), 7, 2, &tasks, &round, &mut counter()).unwrap();
        assert_eq!(items.iter().map(|i| i.task.as_str()).collect::<Vec<_>>(), ["b", "a", "b"], "tasks in turn");
        for it in &items {
            assert_eq!(
                (it.kind, it.epoch, it.stage, it.trains_version, it.min_policy_version),
                (WorkKind::Train, 7, 2, 12, 10)
            );
            assert_eq!(it.episodes.len(), 4);
            assert!(it.episodes.iter().all(|e| e.init_state == it.episodes[0].init_state && e.init_state < 2));
            let seeds: std::collections::BTreeSet<u64> = it.episodes.iter().map(|e| e.seed).collect();
            assert_eq!(seeds.len(), 4, "each member of a group samples its own episode");
        }
        let again = training_round(&cfg, &plan(), 7, 2, &tasks, &round, &mut counter()).unwrap();
        assert_eq!(items, again, "the same config and round give the same work");
        cfg.run.method = Method::Dwe;
        let dwe = training_round(&cfg, &plan(), 7, 2, &tasks, &round, &mut counter()).unwrap();
        assert_eq!(dwe[0].adapter_slot.as_deref(), Some("b"));
    }

    #[test]
    fn the_budget_is_covered_by_whole_rounds() {
        let mut cfg = RunConfig::default();
        (cfg.grpo.group_size, cfg.grpo.groups_per_update, cfg.stage.episodes_per_task) = (8, 4, 100);
        assert_eq!(rounds(&cfg, &["a".into()]), (100, 4), "ceil(100 / 32)");
        assert_eq!(rounds(&cfg, &["a".into(), "b".into()]), (200, 7));
        cfg.stage.episodes_per_task = 0;
        assert_eq!(rounds(&cfg, &["a".into()]).1, 1, "at least one round");
    }

    #[test]
    fn an_evaluation_covers_every_state_of_every_task_once_with_seeds_of_its_own() {
        let mut cfg = RunConfig::default();
        (cfg.stage.eval_init_states, cfg.stage.eval_chunk) = (8, 3);
        let items = evaluation(&cfg, &plan(), 1, 1, 5, &mut counter()).unwrap();
        let states = |task: &str| -> Vec<u32> {
            items.iter().filter(|i| i.task == task).flat_map(|i| i.episodes.iter().map(|e| e.init_state)).collect()
        };
        assert_eq!(states("a"), (0..8).collect::<Vec<_>>());
        assert_eq!(states("h"), (0..5).collect::<Vec<_>>(), "a task with fewer states gives them all");
        assert!(items.iter().all(|i| i.episodes.len() <= 3 && i.kind == WorkKind::Eval && i.min_policy_version == 5));
        // Stage 2's evaluation runs the very same episodes (seeds), under new ids.
        let later = evaluation(&cfg, &plan(), 1, 2, 6, &mut counter()).unwrap();
        let seeds = |its: &[WorkItem]| its.iter().flat_map(|i| i.episodes.iter().map(|e| e.seed)).collect::<Vec<_>>();
        assert_eq!(seeds(&items), seeds(&later));
        let a0: Vec<u64> =
            items.iter().filter(|i| i.task == "a").flat_map(|i| i.episodes.iter().map(|e| e.seed)).collect();
        let b0: Vec<u64> =
            items.iter().filter(|i| i.task == "b").flat_map(|i| i.episodes.iter().map(|e| e.seed)).collect();
        assert_ne!(a0, b0, "tasks do not share seeds");
    }

    #[test]
    fn dwe_evaluates_a_trained_task_with_its_own_adapter_and_the_rest_with_the_base() {
        let mut cfg = RunConfig::default();
        assert_eq!(eval_slot(&cfg, &plan(), 1, "a"), None);
        cfg.run.method = Method::Dwe;
        assert_eq!(eval_slot(&cfg, &plan(), 1, "a").as_deref(), Some("a"));
        assert_eq!(eval_slot(&cfg, &plan(), 1, "b").as_deref(), Some("base"));
        assert_eq!(eval_slot(&cfg, &plan(), 0, "a").as_deref(), Some("base"));
    }
}
