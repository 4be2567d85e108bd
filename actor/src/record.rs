//! MCAP recordings of episodes: camera frames with Foxglove's `foxglove.RawImage` schema (so
//! Foxglove Studio plays an episode back), per-step actions and rewards, and one summary per
//! episode. JSON message encoding, so any MCAP reader decodes it without our code.

use anyhow::{Context, Result};
use base64::Engine;
use proto::msg::{DType, Tensor, ACTION_DIM};
use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

/// Simulated time between two control steps in the recording's clock.
const STEP_NS: u64 = 50_000_000;

const RAW_IMAGE_SCHEMA: &str = r#"{"title":"foxglove.RawImage","type":"object","properties":{"timestamp":{"type":"object","properties":{"sec":{"type":"integer"},"nsec":{"type":"integer"}}},"frame_id":{"type":"string"},"width":{"type":"integer"},"height":{"type":"integer"},"encoding":{"type":"string"},"step":{"type":"integer"},"data":{"type":"string","contentEncoding":"base64"}}}"#;
const STEP_SCHEMA: &str = r#"{"title":"crl.Step","type":"object","properties":{"episode_id":{"type":"integer"},"t":{"type":"integer"},"decision":{"type":"integer"},"tokens":{"type":"array"},"logp":{"type":"array"},"action":{"type":"array"},"reward":{"type":"number"},"proprio":{"type":"array"}}}"#;
const EPISODE_SCHEMA: &str = r#"{"title":"crl.Episode","type":"object","properties":{"episode_id":{"type":"integer"},"task":{"type":"string"},"instruction":{"type":"string"},"init_state":{"type":"integer"},"seed":{"type":"integer"},"policy_version":{"type":"integer"},"stage":{"type":"integer"},"kind":{"type":"string"},"success":{"type":"boolean"},"steps":{"type":"integer"},"error":{"type":["string","null"]}}}"#;

/// One episode as the recorder needs it.
pub struct RecordedEpisode<'a> {
    /// Episode id.
    pub episode_id: u64,
    /// Task.
    pub task: &'a str,
    /// Instruction.
    pub instruction: &'a str,
    /// Initial state.
    pub init_state: u32,
    /// Seed.
    pub seed: u64,
    /// Adapter version.
    pub policy_version: u64,
    /// The stage it belongs to (0 outside a run).
    pub stage: u32,
    /// "train", "eval", or "rollout" (`actor rollout`, outside a run).
    pub kind: &'a str,
    /// Success.
    pub success: bool,
    /// Error, if any.
    pub error: Option<&'a str>,
    /// Observation columns.
    pub obs: &'a [(String, Tensor)],
    /// What each decision sampled, [N, ...].
    pub tokens: &'a Tensor,
    /// Log-probability factors per decision, [N, L].
    pub logp: &'a Tensor,
    /// Env steps per decision.
    pub decision_steps: &'a [u32],
    /// The executed actions, f32 [T, D].
    pub actions: &'a Tensor,
    /// Rewards.
    pub rewards: &'a [f32],
}

impl<'a> RecordedEpisode<'a> {
    /// The recording of an episode the actor ran.
    pub fn of(
        ep: &'a crate::episodes::Episode,
        task: &'a str,
        instruction: &'a str,
        policy_version: u64,
        stage: u32,
        kind: &'a str,
    ) -> Self {
        RecordedEpisode {
            episode_id: ep.spec.episode_id,
            task,
            instruction,
            init_state: ep.spec.init_state,
            seed: ep.spec.seed,
            policy_version,
            stage,
            kind,
            success: ep.success,
            error: ep.error.as_deref(),
            obs: &ep.obs,
            tokens: &ep.tokens,
            logp: &ep.logp,
            decision_steps: &ep.decision_steps,
            actions: &ep.actions,
            rewards: &ep.rewards,
        }
    }
}

/// An open MCAP file.
pub struct Recorder {
    /// Which episodes it takes: every one (`actors.record`), or only evaluation episodes of
    /// initial states below `actors.videos_per_eval` (what the videos need).
    pub scope: RecordScope,
    writer: mcap::Writer<BufWriter<File>>,
    schemas: HashMap<&'static str, u16>,
    channels: HashMap<String, u16>,
    sequence: u32,
    clock_ns: u64,
}

/// Which episodes a run's recorder takes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RecordScope {
    /// Every episode (`actors.record = true`, and `actor rollout --record`).
    All,
    /// Evaluation episodes of initial states below this (`actors.videos_per_eval`).
    EvalStatesBelow(u32),
}

impl RecordScope {
    /// The scope of a run's config; None when it records nothing.
    pub fn of(a: &proto::config::ActorsSection) -> Option<Self> {
        if a.record {
            Some(RecordScope::All)
        } else {
            (a.videos_per_eval > 0).then_some(RecordScope::EvalStatesBelow(a.videos_per_eval))
        }
    }

    /// Whether an episode of initial state `init_state` in work of kind `eval` is recorded.
    pub fn takes(&self, eval: bool, init_state: u32) -> bool {
        match *self {
            RecordScope::All => true,
            RecordScope::EvalStatesBelow(n) => eval && init_state < n,
        }
    }
}

impl Recorder {
    /// Creates `path` (and its directory), replacing a file there.
    pub fn create(path: &Path) -> Result<Self> {
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        }
        let file = File::create(path).with_context(|| format!("creating recording {}", path.display()))?;
        Self::start(file)
    }

    /// Starts the next segment of the recording `{stem}` in `dir`: `{stem}.mcap`, else the
    /// first free `{stem}.{n}.mcap`. An actor started again (after a crash, or in a resumed
    /// run) continues the recording in a new file and never overwrites what was recorded.
    pub fn create_segment(dir: &Path, stem: &str) -> Result<(Self, PathBuf)> {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        for n in 0u32.. {
            let path = if n == 0 { dir.join(format!("{stem}.mcap")) } else { dir.join(format!("{stem}.{n}.mcap")) };
            match std::fs::OpenOptions::new().write(true).create_new(true).open(&path) {
                Ok(file) => return Ok((Self::start(file)?, path)),
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => continue,
                Err(e) => return Err(e).with_context(|| format!("creating recording {}", path.display())),
            }
        }
        unreachable!("u32 segments exhausted")
    }

    fn start(file: File) -> Result<Self> {
        let mut writer = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Zstd))
            .profile("crl")
            .create(BufWriter::new(file))?;
        let mut schemas = HashMap::new();
        for (name, data) in
            [("foxglove.RawImage", RAW_IMAGE_SCHEMA), ("crl.Step", STEP_SCHEMA), ("crl.Episode", EPISODE_SCHEMA)]
        {
            schemas.insert(name, writer.add_schema(name, "jsonschema", data.as_bytes())?);
        }
        Ok(Recorder {
            scope: RecordScope::All,
            writer,
            schemas,
            channels: HashMap::new(),
            sequence: 0,
            clock_ns: runtime::now_ms() * 1_000_000,
        })
    }

    fn channel(&mut self, topic: &str, schema: &'static str) -> Result<u16> {
        if let Some(&id) = self.channels.get(topic) {
            return Ok(id);
        }
        let id = self.writer.add_channel(self.schemas[schema], topic, "json", &BTreeMap::new())?;
        self.channels.insert(topic.to_string(), id);
        Ok(id)
    }

    fn write(&mut self, channel_id: u16, t_ns: u64, msg: &serde_json::Value) -> Result<()> {
        self.sequence += 1;
        let header =
            mcap::records::MessageHeader { channel_id, sequence: self.sequence, log_time: t_ns, publish_time: t_ns };
        self.writer.write_to_known_channel(&header, &serde_json::to_vec(msg)?)?;
        Ok(())
    }

    /// Appends an episode: a frame per step per camera, a step record per step, a summary.
    pub fn episode(&mut self, ep: &RecordedEpisode) -> Result<()> {
        let start = self.clock_ns;
        let steps = ep.rewards.len();
        // Step t belongs to decision i at chunk position h; a token sample's row holds the
        // chunk's tokens in order, so step t's tokens are its h-th slice of ACTION_DIM.
        let mut at = Vec::with_capacity(steps);
        for (i, &s) in ep.decision_steps.iter().enumerate() {
            at.extend((0..s as usize).map(|h| (i, h)));
        }
        let d = ACTION_DIM as usize;
        let tokens: Vec<i64> = if ep.tokens.dtype == DType::I64 {
            ep.tokens.data.chunks_exact(8).map(|c| i64::from_le_bytes(c.try_into().unwrap())).collect()
        } else {
            vec![]
        };
        let decisions = ep.decision_steps.len().max(1);
        let tok_row = tokens.len() / decisions;
        let logp = ep.logp.to_f32().unwrap_or_default();
        let logp_row = logp.len() / decisions;
        let actions = ep.actions.to_f32().unwrap_or_default();

        let proprio = ep
            .obs
            .iter()
            .find(|(k, _)| k == "proprio")
            .and_then(|(_, t)| t.to_f32().map(|v| (v, t.shape.get(1).copied().unwrap_or(0) as usize)));
        for t in 0..steps {
            let t_ns = start + t as u64 * STEP_NS;
            for (name, col) in ep.obs {
                if col.dtype == DType::U8 && col.shape.len() == 4 && col.shape[3] == 3 {
                    let (h, w) = (col.shape[1] as usize, col.shape[2] as usize);
                    let frame = &col.data[t * h * w * 3..(t + 1) * h * w * 3];
                    let topic = format!("/{}/camera/{name}", ep.task);
                    let ch = self.channel(&topic, "foxglove.RawImage")?;
                    let msg = serde_json::json!({
                        "timestamp": {"sec": t_ns / 1_000_000_000, "nsec": t_ns % 1_000_000_000},
                        "frame_id": name, "width": w, "height": h, "encoding": "rgb8", "step": w * 3,
                        "data": base64::engine::general_purpose::STANDARD.encode(frame),
                    });
                    self.write(ch, t_ns, &msg)?;
                }
            }
            let ch = self.channel(&format!("/{}/step", ep.task), "crl.Step")?;
            let p = proprio.as_ref().map(|(v, n)| v[t * n..(t + 1) * n].to_vec()).unwrap_or_default();
            let (i, h) = at.get(t).copied().unwrap_or((0, 0));
            let part = |row: usize| i * row + h * d..i * row + (h + 1) * d;
            let step_tokens: &[i64] = if tok_row >= (h + 1) * d { &tokens[part(tok_row)] } else { &[] };
            // per-token log-probs (token heads) follow their tokens; a chain's are per decision
            let step_logp: &[f32] =
                if logp_row == tok_row && tok_row >= (h + 1) * d { &logp[part(logp_row)] } else { &[] };
            let msg = serde_json::json!({
                "episode_id": ep.episode_id, "t": t, "decision": i,
                "tokens": step_tokens,
                "logp": step_logp,
                "action": actions.get(t * d..(t + 1) * d).unwrap_or(&[]),
                "reward": ep.rewards[t], "proprio": p,
            });
            self.write(ch, t_ns, &msg)?;
        }
        let end = start + steps as u64 * STEP_NS;
        let ch = self.channel("/episodes", "crl.Episode")?;
        let msg = serde_json::json!({
            "episode_id": ep.episode_id, "task": ep.task, "instruction": ep.instruction, "init_state": ep.init_state,
            "seed": ep.seed, "policy_version": ep.policy_version, "stage": ep.stage, "kind": ep.kind,
            "success": ep.success, "steps": steps, "error": ep.error,
        });
        self.write(ch, end, &msg)?;
        self.clock_ns = end + STEP_NS;
        Ok(())
    }

    /// Writes the summary section and closes the file.
    pub fn finish(mut self) -> Result<()> {
        self.writer.finish()?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_restarted_recorder_continues_in_a_new_segment_and_keeps_the_old_one() {
        let dir = std::env::temp_dir().join(format!("crl-record-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let (first, p0) = Recorder::create_segment(&dir, "local-0").unwrap();
        first.finish().unwrap();
        let before = std::fs::read(&p0).unwrap();
        let (second, p1) = Recorder::create_segment(&dir, "local-0").unwrap();
        second.finish().unwrap();
        let (_third, p2) = Recorder::create_segment(&dir, "local-0").unwrap(); // killed: never finished
        assert_eq!(p0.file_name().unwrap(), "local-0.mcap");
        assert_eq!(p1.file_name().unwrap(), "local-0.1.mcap");
        assert_eq!(p2.file_name().unwrap(), "local-0.2.mcap");
        assert_eq!(std::fs::read(&p0).unwrap(), before, "the first segment was not touched");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
