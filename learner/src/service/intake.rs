//! What reaches the learner from the actors and the coordinator's revocations: each
//! trajectory frame decoded, admitted ([`crate::admission`]) and offered to its group, and
//! every complete round of groups trained on.

use super::*;

impl Service {
    /// Takes the coordinator's list of revoked actors (each id checked as a name).
    pub(super) fn on_revoked(&mut self, bytes: &[u8]) {
        let Ok(ids) = serde_json::from_slice::<Vec<String>>(bytes) else {
            tracing::warn!("dropped a revocation list that is not a JSON list of actor ids");
            return;
        };
        let ids: std::collections::BTreeSet<String> =
            ids.into_iter().filter(|id| proto::names::name("actor id", id).is_ok()).collect();
        if !ids.is_subset(&self.revoked) {
            tracing::warn!(actors = ?ids, "actors revoked: their episodes are refused from now on");
        }
        self.revoked.extend(ids);
    }

    /// Takes one frame that actor `sender` put on its `traj/{sender}` key.
    pub(super) fn on_frame(&mut self, sender: &str, bytes: &[u8]) -> Result<()> {
        let t = match decode::<Trajectory>(bytes) {
            Ok(t) => t,
            Err(e) => {
                self.bad_frames += 1;
                let detail = match &e {
                    FrameError::Version { .. } => "another crl version publishes here",
                    _ => "not a trajectory frame",
                };
                if runtime::logging::sampled(self.bad_frames, 10) {
                    tracing::warn!(error = %e, bad_frames = self.bad_frames, key_actor = sender, "dropped a frame on traj/*: {detail}");
                }
                return Ok(());
            }
        };
        let mut t = t;
        let gate = crate::admission::Gate {
            epoch: self.epoch,
            stage: self.state.stage,
            tasks: &self.stage_tasks,
            lease_key: self.lease_key.as_ref(),
            revoked: &self.revoked,
            group_size: self.cfg.grpo.group_size,
        };
        if let Err(why) = crate::admission::admit(&t, sender, &gate) {
            self.groups.counts.refused += 1;
            if runtime::logging::sampled(self.groups.counts.refused, 10) {
                tracing::warn!(episode = t.episode_id, work = t.work_id, key_actor = sender, actor = %t.actor, stage = t.stage, task = %t.task, training_stage = self.state.stage, refused = self.groups.counts.refused, "{}", why.message());
            }
            match why {
                // The episode is dropped, not its group: it stays a member that is not trained on.
                crate::admission::Refusal::Malformed { why, kept: true } => {
                    t.error = Some(format!("refused by the learner: {why}"));
                    t.obs.clear();
                }
                _ => return Ok(()),
            }
        }
        let (id, work, actor, epoch) = (t.episode_id, t.work_id, t.actor.clone(), t.epoch);
        match self.groups.offer(t, self.state.version, self.cfg.grpo.max_policy_lag) {
            Offer::Accepted => {
                writeln!(self.episodes_log, "{id}")?;
                tracing::debug!(episode = id, work, actor = %actor, "episode accepted");
            }
            Offer::Duplicate => tracing::info!(episode = id, work, actor = %actor, "duplicate episode dropped"),
            Offer::Stale => {
                tracing::warn!(episode = id, work, actor = %actor, "stale episode dropped (max_policy_lag)")
            }
            Offer::Ahead => {
                tracing::warn!(episode = id, work, actor = %actor, version = self.state.version, refused = self.groups.counts.refused, "refused an episode for an update no round has been leased for")
            }
            Offer::OtherIncarnation => {
                tracing::info!(episode = id, work, actor = %actor, epoch, current = self.epoch, "episode of another incarnation of the run dropped")
            }
        }
        while let Some(groups) = self.groups.take(self.cfg.grpo.groups_per_update as usize, self.state.version) {
            self.update(&groups)?;
        }
        Ok(())
    }
}
