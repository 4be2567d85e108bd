//! The message types: one type per fact that crosses the wire.

use bytes::Bytes;
use serde::{Deserialize, Serialize};

/// Element type of a [`Tensor`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum DType {
    /// 8-bit unsigned (camera frames).
    U8,
    /// 32-bit float (proprioception, log-probs, rewards).
    F32,
    /// 64-bit signed (action tokens).
    I64,
}

impl DType {
    /// Bytes per element.
    pub fn size(self) -> usize {
        match self {
            DType::U8 => 1,
            DType::F32 => 4,
            DType::I64 => 8,
        }
    }
    /// numpy's name for it, for the Python side.
    pub fn numpy(self) -> &'static str {
        match self {
            DType::U8 => "uint8",
            DType::F32 => "float32",
            DType::I64 => "int64",
        }
    }
}

/// A dense array as raw little-endian bytes with its shape: how observations and other
/// columns of a trajectory travel (one memcpy in, one out; never element by element).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Tensor {
    /// Element type.
    pub dtype: DType,
    /// Shape, outermost first (time first for trajectory columns).
    pub shape: Vec<u32>,
    /// `product(shape) * dtype.size()` bytes, C order, little-endian.
    #[serde(with = "serde_bytes")]
    pub data: Vec<u8>,
}

impl Default for Tensor {
    /// An empty column (no rows), to append to.
    fn default() -> Self {
        Tensor { dtype: DType::F32, shape: vec![0], data: vec![] }
    }
}

impl Tensor {
    /// Number of elements the shape says; `usize::MAX` for a shape no memory holds (a forged
    /// frame) instead of an overflow.
    pub fn numel(&self) -> usize {
        self.shape.iter().try_fold(1usize, |n, &d| n.checked_mul(d as usize)).unwrap_or(usize::MAX)
    }
    /// Whether the data length agrees with shape and dtype.
    pub fn is_consistent(&self) -> bool {
        self.numel().checked_mul(self.dtype.size()) == Some(self.data.len())
    }
    /// A float32 tensor from values.
    pub fn from_f32(shape: Vec<u32>, values: &[f32]) -> Self {
        let mut data = Vec::with_capacity(values.len() * 4);
        for v in values {
            data.extend_from_slice(&v.to_le_bytes());
        }
        Tensor { dtype: DType::F32, shape, data }
    }
    /// The values of a float32 tensor (None for another dtype).
    pub fn to_f32(&self) -> Option<Vec<f32>> {
        (self.dtype == DType::F32)
            .then(|| self.data.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect())
    }
}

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

/// An adapter version published by the learner: PEFT-format weights and config.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AdapterVersion {
    /// The learner's incarnation: a newer one replaces every version of an older one.
    pub epoch: Epoch,
    /// Monotonic within an epoch; 0 is the base policy's (untrained) adapter.
    pub version: u64,
    /// Stage it was trained in.
    pub stage: u32,
    /// Adapter slot: DWE trains one per task (the task's name); otherwise "default".
    pub slot: String,
    /// `adapter_model.safetensors` bytes. Shared, not owned: decoded with
    /// [`crate::frame::decode_adapter`], they stay in the received buffer (on one host, the
    /// learner's shared-memory pages), and a clone is a reference count.
    pub safetensors: Bytes,
    /// `adapter_config.json` text.
    pub config_json: String,
    /// Deltas merged into the base weights so far (RETAIN), as safetensors keyed by parameter
    /// name; empty when the base is unchanged. Shared like `safetensors`.
    pub base_delta: Bytes,
}

/// Asks an artefact's owner for up to `len` bytes from `offset` of the blob named by its
/// SHA-256 (lower-case hex): how a spare machine gets what is not in its checkout (the base
/// checkpoint), in chunks, resuming where a cut link left off.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BlobRequest {
    /// The blob's SHA-256, lower-case hex.
    pub sha256: String,
    /// First byte wanted.
    pub offset: u64,
    /// Bytes wanted (the owner may send fewer).
    pub len: u32,
}

/// The owner's answer to a [`BlobRequest`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum BlobReply {
    /// Bytes `offset..offset + data.len()` of a blob of `total` bytes.
    Chunk {
        /// The blob's size.
        total: u64,
        /// Where `data` starts.
        offset: u64,
        /// The bytes.
        #[serde(with = "serde_bytes")]
        data: Vec<u8>,
    },
    /// The owner does not have it (or the range is past its end), and why.
    Missing {
        /// Why.
        reason: String,
    },
}

/// What the coordinator tells the learner on `learner/control`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum LearnerCommand {
    /// Stage `stage` trains on `tasks` (one task; all of them for multitask).
    BeginStage {
        /// Stage index (1-based).
        stage: u32,
        /// Tasks trained in this stage.
        tasks: Vec<String>,
    },
    /// Stage `stage` is over: save its adapter under the learner's `adapters/stage-{k}` and
    /// its checkpoint under `learner/stage-{k}`, run end-of-task method hooks, and answer with
    /// the files written (the coordinator fetches those it lacks).
    EndStage {
        /// Stage index.
        stage: u32,
    },
    /// The run is over: checkpoint and exit.
    Shutdown,
    /// Liveness and progress question.
    Ping,
}

/// The learner's answer.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum LearnerReply {
    /// Done; the learner's current adapter version and episodes accepted so far.
    Ok {
        /// The incarnation the learner was started in.
        epoch: Epoch,
        /// Current version.
        version: u64,
        /// Unique episodes accepted.
        episodes: u64,
        /// Files the command wrote, relative to the learner's run directory and served by it
        /// as artefacts (EndStage: the stage's adapter and checkpoint; otherwise none).
        files: Vec<FileHash>,
        /// The work ids of every group it has closed in the stage being trained: the
        /// coordinator runs again completed work that is not among them.
        closed: Vec<u64>,
    },
    /// Failed, with why.
    Error {
        /// Why.
        reason: String,
    },
    /// The learner is stopping (signalled) and will not carry the command out: a learner
    /// started again, or another host's, takes over.
    Stopping,
}

/// One file of a run directory named by its content: how a stage's adapter and checkpoint
/// travel between a learner on its own host and the coordinator that keeps the run.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
pub struct FileHash {
    /// Path relative to the run directory, `/`-separated (`learner/stage-1/state.json`).
    pub path: String,
    /// SHA-256 of its bytes, lower-case hex.
    pub sha256: String,
    /// Size in bytes.
    pub size: u64,
}

/// A learner asks the coordinator on `learner/join` which incarnation it serves; a serving
/// learner asks again now and then to learn whether it still does.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LearnerJoin {
    /// Where the learner runs (host name and process id), for the coordinator's log.
    pub host: String,
    /// The incarnation this learner serves, once it was assigned one.
    pub serving: Option<Epoch>,
}

/// The coordinator's answer to a [`LearnerJoin`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum LearnerAssignment {
    /// Serve incarnation `epoch` as `id`, starting from the checkpoint of stage
    /// `resume_stage` (0: from the base policy), whose files are `checkpoint`.
    Assigned {
        /// The run's incarnation.
        epoch: Epoch,
        /// The learner id (`learner-{epoch}`).
        id: String,
        /// Stages recorded so far.
        resume_stage: u32,
        /// `learner/stage-{resume_stage}/…`, served by the coordinator.
        checkpoint: Vec<FileHash>,
        /// The incarnation's [`LeaseKey`] bytes, to check trajectories with.
        #[serde(with = "serde_bytes")]
        lease_key: Vec<u8>,
    },
    /// Incarnation `epoch` is being served: by another learner, to one that asks for a turn
    /// (it stands by and asks again; it takes over when that one dies), or by the asker, to a
    /// serving learner that checks.
    Busy {
        /// The incarnation being served.
        epoch: Epoch,
    },
    /// The incarnation this learner serves is over (it was presumed dead, or the coordinator
    /// restarted): it must stop, and may join again.
    Superseded {
        /// The run's current incarnation.
        epoch: Epoch,
    },
    /// This run's coordinator starts its own learner (`learner.remote = false`).
    Local,
}

#[cfg(test)]
mod tests {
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
