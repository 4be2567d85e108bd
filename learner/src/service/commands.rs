//! The coordinator's commands (begin and end a stage, shut down, ping), the checkpoints they
//! write, and the learner's summary.

use super::*;

impl Service {
    /// Carries out `cmd`; the files it wrote (relative to the run directory), now served.
    pub(super) fn on_command(&mut self, cmd: LearnerCommand) -> Result<Vec<FileHash>> {
        match cmd {
            LearnerCommand::BeginStage { stage, tasks } => {
                // A task name becomes an adapter's name and directory (DWE): checked here,
                // where it arrives.
                for t in &tasks {
                    proto::names::name("a task of BeginStage", t).map_err(anyhow::Error::msg)?;
                }
                self.state.stage = stage;
                self.stage_tasks = tasks.clone();
                let dropped = self.groups.clear_pending();
                if dropped > 0 {
                    tracing::warn!(dropped, "partial groups of the previous stage dropped");
                }
                self.trainer.begin_stage(stage, &tasks)?;
                // A method may start a new adapter slot here (DWE): actors learn of it now.
                self.publish_adapter()?;
                tracing::info!(stage, ?tasks, "stage begins");
            }
            LearnerCommand::EndStage { stage } => {
                let adapter = format!("adapters/stage-{stage}");
                self.trainer.end_stage(stage, &self.run_dir.join(&adapter).to_string_lossy())?;
                self.checkpoint(&format!("stage-{stage}"))?;
                let mut files = artefact::manifest(&self.run_dir, &adapter)?;
                files.extend(artefact::manifest(&self.run_dir, &format!("learner/stage-{stage}"))?);
                artefact::offer(&self.blobs, &self.run_dir, &files)?;
                tracing::info!(stage, dir = %self.run_dir.join(&adapter).display(), files = files.len(), version = self.state.version, "stage adapter and checkpoint saved");
                return Ok(files);
            }
            LearnerCommand::Shutdown | LearnerCommand::Ping => {}
        }
        Ok(vec![])
    }

    /// Saves the trainer (adapter, optimiser) and this state under `learner/{name}/`.
    pub(super) fn checkpoint(&mut self, name: &str) -> Result<()> {
        let dir = self.run_dir.join("learner").join(name);
        std::fs::create_dir_all(&dir)?;
        self.trainer.save_checkpoint(&dir.join("trainer").to_string_lossy())?;
        self.state.counts = self.groups.counts.clone();
        self.state.accepted = self.groups.seen().clone();
        runtime::files::write_atomic(&dir.join("state.json"), &serde_json::to_vec(&self.state)?)
    }

    pub(super) fn write_summary(&mut self) -> Result<()> {
        let c = &self.groups.counts;
        let s = serde_json::json!({
            "version": self.state.version, "episodes_accepted": c.accepted, "duplicates": c.duplicates,
            "stale": c.stale, "other_incarnation": c.other_incarnation, "episode_errors": c.errors, "refused": c.refused, "groups": c.groups, "degenerate_groups": c.degenerate_groups,
            "bad_frames": self.bad_frames,
        });
        runtime::files::write_atomic(
            &self.run_dir.join("learner").join("summary.json"),
            &serde_json::to_vec_pretty(&s)?,
        )
    }
}
