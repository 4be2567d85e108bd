//! Running episodes K at a time: reset each slot, one batched policy call per decision, each
//! slot then executes its decision's chunk of actions step by step (stopping inside the chunk
//! at success, termination or the horizon), and gather each episode's columns. A slot whose
//! episode ended starts the next pending one. A simulator that raises ends only its own
//! episode, reported with the error; the slot is reset for the next one.

use crate::engine::{Engine, Obs};
use anyhow::Result;
use proto::msg::{DType, EpisodeSpec, Tensor, ACTION_DIM};
use std::collections::VecDeque;

/// What one finished episode produced.
#[derive(Debug, Clone)]
pub struct Episode {
    /// Which episode.
    pub spec: EpisodeSpec,
    /// Env steps taken.
    pub steps: u32,
    /// Task achieved.
    pub success: bool,
    /// Simulator error that ended it.
    pub error: Option<String>,
    /// Observation columns `[T, ...]`, one row per env step (empty unless asked for).
    pub obs: Vec<(String, Tensor)>,
    /// What each decision sampled, `[N, ...]`.
    pub tokens: Tensor,
    /// Behaviour log-probability factors f32 `[N, L]`.
    pub logp: Tensor,
    /// Env steps each decision executed.
    pub decision_steps: Vec<u32>,
    /// The executed actions f32 `[T, D]`, one per env step.
    pub actions: Tensor,
    /// Rewards, f32 `[T]`.
    pub rewards: Vec<f32>,
}

/// The observation each decision saw, `[N, ...]`, from an episode's observation columns
/// `[T, ...]`: the rows where a decision started. When every decision executed one step they
/// are all of them, handed back without a copy.
pub fn decision_obs(obs: Vec<(String, Tensor)>, decision_steps: &[u32]) -> Vec<(String, Tensor)> {
    if decision_steps.iter().all(|&s| s == 1) {
        return obs;
    }
    let mut starts = Vec::with_capacity(decision_steps.len());
    let mut t = 0usize;
    for &s in decision_steps {
        starts.push(t);
        t += s as usize;
    }
    obs.into_iter()
        .map(|(k, col)| {
            let rows = col.shape.first().copied().unwrap_or(0) as usize;
            let row_bytes = col.data.len().checked_div(rows).unwrap_or(0);
            let mut data = Vec::with_capacity(starts.len() * row_bytes);
            for &r in starts.iter().filter(|&&r| r < rows) {
                data.extend_from_slice(&col.data[r * row_bytes..(r + 1) * row_bytes]);
            }
            let mut shape = col.shape;
            shape[0] = (data.len() / row_bytes.max(1)) as u32;
            (k, Tensor { dtype: col.dtype, shape, data })
        })
        .collect()
}

/// Appends rows to a time-major column.
#[derive(Default)]
struct Column {
    dtype: Option<DType>,
    row_shape: Vec<u32>,
    rows: u32,
    data: Vec<u8>,
}

impl Column {
    /// Appends row `index` of `t` viewed as `[n, row...]` where `row` is `t`'s shape after its
    /// first `lead` dimensions (`lead` 0: the whole tensor is one row).
    fn push(&mut self, t: &Tensor, lead: usize, index: usize) {
        let row_shape: Vec<u32> = t.shape[lead.min(t.shape.len())..].to_vec();
        let row_bytes = row_shape.iter().map(|&d| d as usize).product::<usize>() * t.dtype.size();
        let start = index * row_bytes;
        self.data.extend_from_slice(&t.data[start..start + row_bytes]);
        self.dtype = Some(t.dtype);
        self.row_shape = row_shape;
        self.rows += 1;
    }
    fn finish(self, empty_dtype: DType, empty_row: Vec<u32>) -> Tensor {
        let mut shape = vec![self.rows];
        shape.extend(if self.rows == 0 { empty_row } else { self.row_shape });
        Tensor { dtype: self.dtype.unwrap_or(empty_dtype), shape, data: self.data }
    }
}

/// An episode in flight in one slot.
struct Live {
    spec: EpisodeSpec,
    obs: Obs,
    cols: Vec<(String, Column)>,
    tokens: Column,
    logp: Column,
    decision_steps: Vec<u32>,
    actions: Column,
    rewards: Vec<f32>,
    steps: u32,
}

impl Live {
    /// The seed of this episode's next decision: its spec's seed and the decision's index,
    /// so that the episode's samples are its own whatever shares the policy call.
    fn sampling_seed(&self) -> u64 {
        self.spec.seed.wrapping_mul(1_000_003).wrapping_add(self.decision_steps.len() as u64)
    }
}

/// Options of a batch run.
#[derive(Debug, Clone, Copy)]
pub struct RunOptions {
    /// Argmax instead of sampling.
    pub greedy: bool,
    /// Keep observation columns (training needs them; evaluation does not).
    pub keep_obs: bool,
    /// Simulator slots (K).
    pub slots: usize,
}

/// What a batch run did with its slots.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct RunStats {
    /// Batched policy calls.
    pub decisions: u64,
    /// Slots with a live episode, summed over the decisions.
    pub live_slots: u64,
    /// Slots the run had.
    pub slots: u64,
}

impl RunStats {
    /// The share of slot-decisions that had a live episode: below 1 where slots sat empty
    /// once no spec was pending (the run's tail) or while the specs were fewer than the slots.
    pub fn occupancy(&self) -> f64 {
        self.live_slots as f64 / (self.decisions * self.slots).max(1) as f64
    }
}

/// Runs `specs` on `task`, at most `opts.slots` at a time: a slot whose episode ended starts
/// the next pending one at once, so the policy's batch stays full until the specs run out (as
/// a bare loop that resets each env when it is done). Once they have, a slot that empties
/// asks `refill` for more (the next work item's specs, when the actor fills its tail; none
/// otherwise). `stop` is polled between steps: when it returns true the run is abandoned
/// (`Ok(None)`) so that the leases can be released; else the run's [`RunStats`].
/// `on_episode` receives each episode as it finishes. Each episode samples from a stream of
/// its own (its spec's seed and its decision's index), in a batch padded to the slot count, so
/// its actions do not depend on which episodes share its policy calls: the same specs give
/// the same episodes however the slots were filled, and a tail filled from the next lease
/// changes none of them.
pub fn run(
    engine: &Engine,
    task: &str,
    specs: &[EpisodeSpec],
    opts: RunOptions,
    stop: &dyn Fn() -> bool,
    on_episode: &mut dyn FnMut(Episode) -> Result<()>,
    refill: &mut dyn FnMut() -> Result<Vec<EpisodeSpec>>,
) -> Result<Option<RunStats>> {
    let horizon = engine.horizon(task)?;
    let mut pending: VecDeque<EpisodeSpec> = specs.iter().cloned().collect();
    let slots = opts.slots.max(1);
    let mut live: Vec<Option<Live>> = Vec::with_capacity(slots);
    for slot in 0..slots {
        if pending.is_empty() {
            pending.extend(refill()?);
        }
        live.push(start(engine, task, slot, &mut pending, on_episode)?);
    }
    let mut stats = RunStats { slots: opts.slots.max(1) as u64, ..RunStats::default() };
    loop {
        if stop() {
            return Ok(None);
        }
        let slots: Vec<usize> = (0..live.len()).filter(|&i| live[i].is_some()).collect();
        if slots.is_empty() {
            break;
        }
        let obs: Vec<&Obs> = slots.iter().map(|&i| &live[i].as_ref().unwrap().obs).collect();
        let seeds: Vec<u64> = slots.iter().map(|&i| live[i].as_ref().unwrap().sampling_seed()).collect();
        let act = engine.act(&slots, &obs, opts.greedy, &seeds, opts.slots.max(1))?;
        stats.decisions += 1;
        stats.live_slots += slots.len() as u64;
        let chunk = act.chunk();
        for (row, &slot) in slots.iter().enumerate() {
            let ep = live[slot].as_mut().unwrap();
            ep.tokens.push(&act.tokens, 1, row);
            ep.logp.push(&act.logp, 1, row);
            let mut executed = 0u32;
            let mut ended = None;
            for h in 0..chunk {
                if opts.keep_obs {
                    let arrays = ep.obs.arrays()?;
                    if ep.cols.is_empty() {
                        ep.cols = arrays.iter().map(|(k, _)| (k.clone(), Column::default())).collect();
                    }
                    for ((_, col), (_, a)) in ep.cols.iter_mut().zip(arrays.iter()) {
                        col.push(a, 0, 0);
                    }
                }
                ep.actions.push(&act.executed, 2, row * chunk + h);
                match engine.step(slot, &act.actions, row, h) {
                    Ok(out) => {
                        ep.rewards.push(out.reward);
                        ep.steps += 1;
                        executed += 1;
                        ep.obs = out.obs;
                        if out.done || out.success || ep.steps >= horizon {
                            ended = Some(Ok(out.success));
                            break;
                        }
                    }
                    Err(e) => {
                        tracing::error!(task, episode = ep.spec.episode_id, step = ep.steps, error = %e, "simulator raised in step; episode reported and slot reset");
                        ended = Some(Err(format!("step {}: {e}", ep.steps)));
                        break;
                    }
                }
            }
            ep.decision_steps.push(executed);
            if let Some(outcome) = ended {
                let ep = live[slot].take().unwrap();
                on_episode(match outcome {
                    Ok(success) => finish(ep, success, None, opts.keep_obs),
                    Err(why) => failed(ep.spec, ep.steps, why),
                })?;
                if pending.is_empty() {
                    pending.extend(refill()?);
                }
                live[slot] = start(engine, task, slot, &mut pending, on_episode)?;
            }
        }
        // A slot left empty earlier (no spec then) takes what a refill brought since.
        for (slot, l) in live.iter_mut().enumerate() {
            if l.is_none() && !pending.is_empty() {
                *l = start(engine, task, slot, &mut pending, on_episode)?;
            }
        }
    }
    Ok(Some(stats))
}

/// Resets `slot` for the next pending spec. A spec whose reset raises is reported as a failed
/// episode and the one after it is tried; `None` when no spec is left.
fn start(
    engine: &Engine,
    task: &str,
    slot: usize,
    pending: &mut VecDeque<EpisodeSpec>,
    on_episode: &mut dyn FnMut(Episode) -> Result<()>,
) -> Result<Option<Live>> {
    while let Some(spec) = pending.pop_front() {
        match engine.reset(slot, task, spec.seed, spec.init_state) {
            Ok(obs) => {
                return Ok(Some(Live {
                    spec,
                    obs,
                    cols: vec![],
                    tokens: Column::default(),
                    logp: Column::default(),
                    decision_steps: vec![],
                    actions: Column::default(),
                    rewards: vec![],
                    steps: 0,
                }))
            }
            Err(e) => {
                tracing::error!(task, episode = spec.episode_id, init_state = spec.init_state, error = %e, "simulator failed in reset");
                on_episode(failed(spec, 0, format!("reset: {e}")))?;
            }
        }
    }
    Ok(None)
}

fn finish(ep: Live, success: bool, error: Option<String>, keep_obs: bool) -> Episode {
    let obs =
        if keep_obs { ep.cols.into_iter().map(|(k, c)| (k, c.finish(DType::U8, vec![]))).collect() } else { vec![] };
    Episode {
        spec: ep.spec,
        steps: ep.steps,
        success,
        error,
        obs,
        tokens: ep.tokens.finish(DType::I64, vec![ACTION_DIM]),
        logp: ep.logp.finish(DType::F32, vec![ACTION_DIM]),
        decision_steps: ep.decision_steps,
        actions: ep.actions.finish(DType::F32, vec![ACTION_DIM]),
        rewards: ep.rewards,
    }
}

fn failed(spec: EpisodeSpec, steps: u32, error: String) -> Episode {
    Episode {
        spec,
        steps,
        success: false,
        error: Some(error),
        obs: vec![],
        tokens: Tensor { dtype: DType::I64, shape: vec![0, ACTION_DIM], data: vec![] },
        logp: Tensor { dtype: DType::F32, shape: vec![0, ACTION_DIM], data: vec![] },
        decision_steps: vec![],
        actions: Tensor { dtype: DType::F32, shape: vec![0, ACTION_DIM], data: vec![] },
        rewards: vec![],
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_decisions_observation_is_the_step_where_its_chunk_started() {
        let spec = EpisodeSpec { episode_id: 1, init_state: 0, seed: 0 };
        let mut ep = failed(spec, 0, String::new());
        // 6 env steps of a 1-value observation (the step index), decided in chunks of 3, 2, 1
        ep.obs = vec![("proprio".into(), Tensor::from_f32(vec![6, 1], &[0.0, 1.0, 2.0, 3.0, 4.0, 5.0]))];
        let d = decision_obs(ep.obs.clone(), &[3, 2, 1]);
        assert_eq!(d[0].1.shape, vec![3, 1]);
        assert_eq!(d[0].1.to_f32().unwrap(), vec![0.0, 3.0, 5.0]);
        // one step per decision: every observation, as it was
        assert_eq!(decision_obs(ep.obs.clone(), &[1; 6]), ep.obs);
    }
}
