//! One GRPO update of the embedded trainer on a round of groups, its metrics, and the adapter
//! version it publishes (through shared memory to this host's actors).

use super::*;
use runtime::net::IntoAnyhow;

impl Service {
    pub(super) fn update(&mut self, groups: &[crate::groups::Group]) -> Result<()> {
        let batch = Batch::from_groups(groups);
        let degenerate = groups.iter().filter(|g| g.is_degenerate()).count();
        let n_episodes = groups.iter().map(|g| g.episodes.len()).sum::<usize>().max(1);
        let mean_return =
            groups.iter().flat_map(|g| g.episodes.iter().map(|(t, _)| t.ret())).sum::<f32>() / n_episodes as f32;
        let success_rate =
            groups.iter().flat_map(|g| g.episodes.iter()).filter(|(t, _)| t.success).count() as f64 / n_episodes as f64;
        // Per task (a multitask stage trains several at once): episodes' mean return and success.
        let mut per_task: BTreeMap<&str, (f64, f64, f64)> = BTreeMap::new();
        for (t, _) in groups.iter().flat_map(|g| g.episodes.iter()) {
            let e = per_task.entry(t.task.as_str()).or_default();
            *e = (e.0 + 1.0, e.1 + t.ret() as f64, e.2 + f64::from(u8::from(t.success)));
        }
        let tasks: serde_json::Map<String, serde_json::Value> = per_task
            .iter()
            .map(|(task, (n, ret, ok))| {
                (task.to_string(), serde_json::json!({"mean_return": ret / n, "success_rate": ok / n}))
            })
            .collect();
        // Versions between the adapter an episode acted with and the one this update trains
        // (at most grpo.max_policy_lag; 0 throughout for on-policy rounds).
        let policy_lag = groups
            .iter()
            .flat_map(|g| g.episodes.iter())
            .map(|(t, _)| self.state.version.saturating_sub(t.policy_version))
            .max()
            .unwrap_or(0);
        let start = std::time::Instant::now();
        // The `sft` ablation learns from demonstrations, not from these rewards: every round updates.
        let stats = if batch.is_empty() && self.cfg.run.method != proto::config::Method::Sft {
            serde_json::json!({"skipped": true, "reason": "every group had equal rewards (no gradient)"})
        } else {
            self.trainer.update(&batch)?
        };
        let skipped = stats.get("skipped").and_then(|v| v.as_bool()).unwrap_or(false);
        if skipped {
            let reason = stats.get("reason").and_then(|v| v.as_str()).unwrap_or("");
            if reason.to_lowercase().contains("nan") || reason.to_lowercase().contains("inf") {
                tracing::error!(
                    reason,
                    version = self.state.version,
                    "update skipped: non-finite loss; the adapter is unchanged"
                );
            } else {
                tracing::info!(reason, "update skipped");
            }
        }
        // The round advances either way so that the coordinator's next round can start; a
        // skipped update republishes the unchanged adapter.
        self.state.version += 1;
        self.publish_adapter()?;
        let line = serde_json::json!({
            "event": "update", "version": self.state.version, "stage": self.state.stage,
            "groups": groups.len(), "degenerate_groups": degenerate, "decisions": batch.len(), "steps": batch.env_steps,
            "mean_return": mean_return, "success_rate": success_rate, "policy_lag": policy_lag, "seconds": start.elapsed().as_secs_f64(),
            "samples_per_s": batch.len() as f64 / start.elapsed().as_secs_f64().max(1e-9),
            "episodes": self.groups.counts.accepted, "tasks": tasks, "stats": stats, "time_ms": runtime::now_ms(),
        });
        writeln!(self.metrics_log, "{line}")?;
        self.session.put(self.keys.metrics(proto::keys::METRICS_LEARNER), line.to_string()).wait().anyhow()?;
        tracing::info!(
            version = self.state.version,
            decisions = batch.len(),
            steps = batch.env_steps,
            groups = groups.len(),
            degenerate,
            mean_return,
            "update"
        );
        Ok(())
    }

    pub(super) fn publish_adapter(&mut self) -> Result<()> {
        let (safetensors, config_json) = self.trainer.adapter_state()?;
        let (slot, base_delta) = self.trainer.adapter_meta()?;
        let a = AdapterVersion {
            epoch: self.epoch,
            version: self.state.version,
            stage: self.state.stage,
            slot: slot.clone(),
            safetensors,
            config_json,
            base_delta,
        };
        // Late joiners get the same payload on adapter/latest: kept, not copied.
        let (route, payload) =
            self.shm.put_frame(&self.session, &self.keys.adapter(), &a).context("publishing adapter")?;
        self.latest.lock().unwrap().insert(slot, payload);
        tracing::debug!(version = self.state.version, ?route, "adapter published");
        Ok(())
    }
}
