//! Running episodes K at a time: reset each slot, one batched policy call per step, step each
//! slot, and gather each episode's columns. A simulator that raises ends only its own
//! episode, reported with the error; the slot is reset for the next one.

use crate::host::{Host, Obs};
use anyhow::Result;
use proto::msg::{DType, EpisodeSpec, Tensor, ACTION_DIM};

/// What one finished episode produced.
#[derive(Debug, Clone)]
pub struct Episode {
    /// Which episode.
    pub spec: EpisodeSpec,
    /// Steps taken.
    pub steps: u32,
    /// Task achieved.
    pub success: bool,
    /// Simulator error that ended it.
    pub error: Option<String>,
    /// Observation columns `[T, ...]` (empty unless asked for).
    pub obs: Vec<(String, Tensor)>,
    /// Tokens i64 [T, D].
    pub tokens: Tensor,
    /// Behaviour log-probs f32 [T, D].
    pub logp: Tensor,
    /// Rewards f32 [T].
    pub rewards: Vec<f32>,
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
    fn push(&mut self, t: &Tensor, row: Option<usize>) {
        let row_shape: Vec<u32> = if row.is_some() { t.shape[1..].to_vec() } else { t.shape.clone() };
        let row_bytes = row_shape.iter().map(|&d| d as usize).product::<usize>() * t.dtype.size();
        let start = row.unwrap_or(0) * row_bytes;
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
    rewards: Vec<f32>,
    steps: u32,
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

/// Runs `specs` on `task`, at most `opts.slots` at a time. `stop` is polled between steps:
/// when it returns true the run is abandoned (`Ok(None)`) so that the lease can be released.
/// `on_episode` receives each episode as it finishes.
pub fn run(
    host: &Host,
    task: &str,
    specs: &[EpisodeSpec],
    opts: RunOptions,
    stop: &dyn Fn() -> bool,
    on_episode: &mut dyn FnMut(Episode) -> Result<()>,
) -> Result<Option<()>> {
    let horizon = host.horizon(task)?;
    for wave in specs.chunks(opts.slots.max(1)) {
        let mut live: Vec<Option<Live>> = Vec::with_capacity(wave.len());
        for (slot, spec) in wave.iter().enumerate() {
            match host.reset(slot, task, spec.seed, spec.init_state) {
                Ok(obs) => live.push(Some(Live {
                    spec: spec.clone(),
                    obs,
                    cols: vec![],
                    tokens: Column::default(),
                    logp: Column::default(),
                    rewards: vec![],
                    steps: 0,
                })),
                Err(e) => {
                    tracing::error!(task, episode = spec.episode_id, init_state = spec.init_state, error = %e, "simulator failed in reset");
                    on_episode(failed(spec.clone(), 0, format!("reset: {e}")))?;
                    live.push(None);
                }
            }
        }
        let wave_seed = wave.first().map(|s| s.seed).unwrap_or(0);
        for t in 0..horizon {
            if stop() {
                return Ok(None);
            }
            let slots: Vec<usize> = (0..live.len()).filter(|&i| live[i].is_some()).collect();
            if slots.is_empty() {
                break;
            }
            let obs: Vec<&Obs> = slots.iter().map(|&i| &live[i].as_ref().unwrap().obs).collect();
            let act = host.act(&slots, &obs, opts.greedy, wave_seed.wrapping_mul(1_000_003).wrapping_add(t as u64))?;
            for (row, &slot) in slots.iter().enumerate() {
                let ep = live[slot].as_mut().unwrap();
                if opts.keep_obs {
                    let arrays = ep.obs.arrays()?;
                    if ep.cols.is_empty() {
                        ep.cols = arrays.iter().map(|(k, _)| (k.clone(), Column::default())).collect();
                    }
                    for ((_, col), (_, a)) in ep.cols.iter_mut().zip(arrays.iter()) {
                        col.push(a, None);
                    }
                }
                ep.tokens.push(&act.tokens, Some(row));
                ep.logp.push(&act.logp, Some(row));
                match host.step(slot, &act.actions, row) {
                    Ok(out) => {
                        ep.rewards.push(out.reward);
                        ep.steps += 1;
                        ep.obs = out.obs;
                        if out.done || out.success || ep.steps >= horizon {
                            let ep = live[slot].take().unwrap();
                            on_episode(finish(ep, out.success, None, opts.keep_obs))?;
                        }
                    }
                    Err(e) => {
                        tracing::error!(task, episode = ep.spec.episode_id, step = ep.steps, error = %e, "simulator raised in step; episode reported and slot reset");
                        let ep = live[slot].take().unwrap();
                        let steps = ep.steps;
                        let spec = ep.spec.clone();
                        on_episode(failed(spec, steps, format!("step {steps}: {e}")))?;
                    }
                }
            }
        }
        // Episodes still running at the horizon end unsuccessful.
        for ep in live.into_iter().flatten() {
            on_episode(finish(ep, false, None, opts.keep_obs))?;
        }
    }
    Ok(Some(()))
}

fn finish(ep: Live, success: bool, error: Option<String>, keep_obs: bool) -> Episode {
    let obs = if keep_obs {
        ep.cols.into_iter().map(|(k, c)| (k, c.finish(DType::U8, vec![]))).collect()
    } else {
        vec![]
    };
    // Tokens and log-probs include the step whose action ended the episode; the trailing
    // observation after it is not part of any (s, a) pair. Align the columns to the steps.
    let mut tokens = ep.tokens.finish(DType::I64, vec![ACTION_DIM]);
    let mut logp = ep.logp.finish(DType::F32, vec![ACTION_DIM]);
    truncate(&mut tokens, ep.steps);
    truncate(&mut logp, ep.steps);
    Episode { spec: ep.spec, steps: ep.steps, success, error, obs, tokens, logp, rewards: ep.rewards }
}

fn truncate(t: &mut Tensor, rows: u32) {
    if t.shape[0] > rows {
        let row_bytes = t.data.len() / t.shape[0] as usize;
        t.data.truncate(rows as usize * row_bytes);
        t.shape[0] = rows;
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
        rewards: vec![],
    }
}
