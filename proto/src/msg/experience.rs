//! What actors send back: trajectories for the learner, evaluation results for the coordinator.

use super::{DType, Epoch, Tensor};
use serde::{Deserialize, Serialize};

/// The paper's action: 7 dimensions (end-effector delta pose and gripper). A decision's
/// sample is built of rows of this width: 7 tokens, a chunk of 7-token actions, or a chain of
/// continuous chunks.
pub const ACTION_DIM: u32 = 7;

/// One episode of sampled experience, columnar. The policy decides `N` times; decision `i`
/// executed `decision_steps[i]` env steps (1 for a single-action head, up to the chunk size
/// for a chunked or flow head, fewer when the episode ended inside the chunk). Observation
/// and decision columns hold one row per decision, `rewards` one value per env step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Trajectory {
    /// Unique in the run.
    pub episode_id: u64,
    /// The incarnation of the work item it ran for.
    pub epoch: Epoch,
    /// The work item (GRPO group) it belongs to.
    pub work_id: u64,
    /// Episodes in that group.
    pub group_size: u32,
    /// Stage it was collected in.
    pub stage: u32,
    /// Task name.
    pub task: String,
    /// The natural-language instruction the policy saw.
    pub instruction: String,
    /// Initial state index.
    pub init_state: u32,
    /// Seed.
    pub seed: u64,
    /// Adapter version the actor acted with.
    pub policy_version: u64,
    /// The work item's [`WorkItem::trains_version`]: the update that trains this episode.
    pub trains_version: u64,
    /// Actor id.
    pub actor: String,
    /// Observation columns by name, the observation each decision saw (`rgb`: u8 [N,H,W,3];
    /// `proprio`: f32 [N,P]).
    pub obs: Vec<(String, Tensor)>,
    /// What each decision sampled, [N, ...]: action tokens i64 (`[N, 7]`, or `[N, H, 7]` for
    /// a chunk), or the f32 denoising chain of a flow head (`[N, S+1, H, 7]`).
    pub tokens: Tensor,
    /// Behaviour log-probability factors of each sample, f32 [N, L]: one per token, per chunk
    /// token or per denoising transition; the learner recomputes exactly these.
    pub logp: Tensor,
    /// Env steps each decision executed (each ≥ 1; they add up to the rewards' length).
    pub decision_steps: Vec<u32>,
    /// Rewards, f32 [T], one per env step.
    pub rewards: Tensor,
    /// Whether the task was achieved.
    pub success: bool,
    /// A simulator error that ended the episode early; such episodes are not trained on.
    pub error: Option<String>,
    /// The tag of the lease it ran under ([`Lease::tag`]).
    #[serde(with = "serde_bytes")]
    pub lease_tag: Vec<u8>,
}

impl Trajectory {
    /// Number of env steps.
    pub fn len(&self) -> usize {
        self.rewards.numel()
    }
    /// Whether it has no steps.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// Number of policy decisions (rows of the observation and decision columns).
    pub fn decisions(&self) -> usize {
        self.decision_steps.len()
    }
    /// Episodic return.
    pub fn ret(&self) -> f32 {
        self.rewards.to_f32().map(|r| r.iter().sum()).unwrap_or(0.0)
    }

    /// Why this decodable trajectory cannot be trained on, if it cannot: a group size other
    /// than the run's `group_size`, a column whose bytes disagree with its shape or whose rows
    /// are not the episode's decisions, decision steps that are 0 or do not add up to the
    /// rewards, log-probs not `[N, L]`, tokens neither i64 nor f32, a negative token, a token
    /// log-probability above 0, or a reward, log-probability or continuous sample that is not
    /// finite.
    pub fn check(&self, group_size: u32) -> Result<(), String> {
        if self.group_size != group_size {
            return Err(format!("group_size {} where the run's is {group_size}", self.group_size));
        }
        if self.error.is_some() {
            return Ok(()); // not trained on: its columns may be partial
        }
        let steps = self.rewards.numel();
        let decisions = self.decisions();
        let column = |name: &str, t: &Tensor, dtype: DType, rows: usize| -> Result<(), String> {
            if t.dtype != dtype || !t.is_consistent() {
                return Err(format!(
                    "{name}: {:?} {:?} with {} bytes is not a {dtype:?} array of that shape",
                    t.dtype,
                    t.shape,
                    t.data.len()
                ));
            }
            if t.shape.first().map(|&n| n as usize) != Some(rows) {
                return Err(format!("{name}: shape {:?} does not start with the episode's {rows} rows", t.shape));
            }
            Ok(())
        };
        column("rewards", &self.rewards, DType::F32, steps)?;
        if self.rewards.shape.len() != 1 {
            return Err(format!("rewards: shape {:?} is not [T]", self.rewards.shape));
        }
        if self.decision_steps.contains(&0) {
            return Err("a decision of 0 env steps".into());
        }
        let executed: u64 = self.decision_steps.iter().map(|&s| s as u64).sum();
        if executed != steps as u64 {
            return Err(format!("decision_steps add up to {executed} env steps, the rewards to {steps}"));
        }
        if !matches!(self.tokens.dtype, DType::I64 | DType::F32) {
            return Err(format!("tokens: {:?} is neither i64 tokens nor an f32 chain", self.tokens.dtype));
        }
        column("tokens", &self.tokens, self.tokens.dtype, decisions)?;
        if self.tokens.shape.len() < 2 {
            return Err(format!("tokens: shape {:?} is not [N, ...]", self.tokens.shape));
        }
        column("logp", &self.logp, DType::F32, decisions)?;
        if self.logp.shape.len() != 2 || self.logp.shape[1] == 0 {
            return Err(format!("logp: shape {:?} is not [{decisions}, L]", self.logp.shape));
        }
        for (name, t) in &self.obs {
            column(&format!("obs {name}"), t, t.dtype, decisions)?;
        }
        if self.rewards.to_f32().unwrap_or_default().iter().any(|r| !r.is_finite()) {
            return Err("a reward is not finite".into());
        }
        let logp = self.logp.to_f32().unwrap_or_default();
        if logp.iter().any(|l| !l.is_finite()) {
            return Err("a log-probability is not finite".into());
        }
        match self.tokens.dtype {
            DType::I64 => {
                if logp.iter().any(|l| *l > 1e-4) {
                    return Err("a token's log-probability is above 0".into());
                }
                if self.tokens.data.chunks_exact(8).any(|c| i64::from_le_bytes(c.try_into().unwrap()) < 0) {
                    return Err("a negative action token".into());
                }
            }
            _ => {
                if self.tokens.to_f32().unwrap_or_default().iter().any(|x| !x.is_finite()) {
                    return Err("a continuous sample is not finite".into());
                }
            }
        }
        Ok(())
    }
}

/// The outcome of one evaluation episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalResult {
    /// Unique in the run.
    pub episode_id: u64,
    /// The incarnation of the work item it ran for.
    pub epoch: Epoch,
    /// Work item.
    pub work_id: u64,
    /// Stage whose evaluation this is.
    pub stage: u32,
    /// Task name.
    pub task: String,
    /// Initial state index.
    pub init_state: u32,
    /// Adapter version used.
    pub policy_version: u64,
    /// Actor id.
    pub actor: String,
    /// Task achieved.
    pub success: bool,
    /// Steps taken.
    pub steps: u32,
    /// A simulator error, if the episode could not be run (counts as a failure, and is reported).
    pub error: Option<String>,
}
