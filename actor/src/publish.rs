//! Publishing what an actor ran: each finished episode as a trajectory (training, with the
//! lease's tag) or an evaluation result, put so that it blocks rather than drops, and
//! recorded to MCAP when the run asks.

use crate::episodes::Episode;
use crate::record::{RecordedEpisode, Recorder};
use anyhow::{anyhow, Result};
use proto::encode;
use proto::keys::Keys;
use proto::msg::*;
use zenoh::Wait;

/// Where and as whom an actor publishes its episodes.
pub struct Publisher<'a> {
    /// The actor's session.
    pub session: &'a zenoh::Session,
    /// The run's keys.
    pub keys: &'a Keys,
    /// The actor's id (its keys `traj/{id}`, `eval/{id}`).
    pub id: &'a str,
    /// `grpo.group_size`: a trajectory's group is at most this.
    pub group_size: u32,
}

impl Publisher<'_> {
    /// Publishes one finished episode of `lease`, acted with adapter `policy_version`: a
    /// trajectory on `traj/{id}` (training) or a result on `eval/{id}` (evaluation), recorded
    /// first when the recorder's scope takes it.
    pub fn episode(
        &self,
        lease: &Lease,
        instruction: &str,
        policy_version: u64,
        ep: Episode,
        recorder: &mut Option<Recorder>,
    ) -> Result<()> {
        let (session, keys, id, group_size) = (self.session, self.keys, self.id, self.group_size);
        let item = &lease.item;
        let eval = item.kind == WorkKind::Eval;
        if let Some(r) = recorder.as_mut().filter(|r| r.scope.takes(eval, ep.spec.init_state)) {
            r.episode(&RecordedEpisode::of(
                &ep,
                &item.task,
                instruction,
                policy_version,
                item.stage,
                if eval { "eval" } else { "train" },
            ))?;
        }
        let (key, bytes) = match item.kind {
            WorkKind::Train => {
                let rewards = Tensor::from_f32(vec![ep.rewards.len() as u32], &ep.rewards);
                let t = Trajectory {
                    episode_id: ep.spec.episode_id,
                    epoch: item.epoch,
                    work_id: item.work_id,
                    group_size: group_size.min(item.episodes.len() as u32),
                    stage: item.stage,
                    task: item.task.clone(),
                    instruction: instruction.to_string(),
                    init_state: ep.spec.init_state,
                    seed: ep.spec.seed,
                    policy_version,
                    trains_version: item.trains_version,
                    actor: id.to_string(),
                    obs: crate::episodes::decision_obs(ep.obs, &ep.decision_steps),
                    tokens: ep.tokens,
                    logp: ep.logp,
                    decision_steps: ep.decision_steps,
                    rewards,
                    success: ep.success,
                    error: ep.error,
                    lease_tag: lease.tag.clone(),
                };
                (keys.traj(id), encode(&t))
            }
            WorkKind::Eval => {
                let r = EvalResult {
                    episode_id: ep.spec.episode_id,
                    epoch: item.epoch,
                    work_id: item.work_id,
                    stage: item.stage,
                    task: item.task.clone(),
                    init_state: ep.spec.init_state,
                    policy_version,
                    actor: id.to_string(),
                    success: ep.success,
                    steps: ep.steps,
                    error: ep.error,
                };
                (keys.eval(id), encode(&r))
            }
        };
        session
            .put(key, bytes)
            .congestion_control(zenoh::qos::CongestionControl::Block)
            .wait()
            .map_err(|e| anyhow!("publishing episode: {e}"))
    }
}
