//! The Rust face of `crl.trainer.Trainer`: builds the update batch from groups (columns
//! concatenated in Rust, handed over as whole numpy arrays) and reads back the stats.

use crate::groups::Group;
use anyhow::{anyhow, Result};
use proto::msg::Tensor;
use pyo3::prelude::*;
use pyo3::types::{PyBytes, PyDict};
use runtime::python::{json_loads, py_err, tensor_to_array};
use std::collections::BTreeMap;

/// The embedded trainer.
pub struct Trainer {
    obj: Py<PyAny>,
}

/// One update's batch: every decision of every trained episode, columnar (a row is one
/// policy decision: one env step, or a chunk of them).
#[derive(Debug, Default)]
pub struct Batch {
    /// Observation columns, concatenated over episodes.
    pub obs: BTreeMap<String, Tensor>,
    /// Instruction per decision.
    pub instruction: Vec<String>,
    /// Task per decision.
    pub task: Vec<String>,
    /// The decisions' samples [N, ...].
    pub tokens: Tensor,
    /// Behaviour log-probability factors, f32 [N, L].
    pub logp: Tensor,
    /// Per decision: its episode's group advantage.
    pub advantages: Vec<f32>,
    /// Per decision: index of its episode in the batch.
    pub episode: Vec<i64>,
    /// Env steps the batch's decisions executed (its decisions, for a single-action head).
    pub env_steps: usize,
}

fn append(dst: &mut Tensor, src: &Tensor) {
    if dst.data.is_empty() && dst.shape.first().copied().unwrap_or(0) == 0 {
        *dst = src.clone();
        return;
    }
    dst.data.extend_from_slice(&src.data);
    dst.shape[0] += src.shape[0];
}

/// Whether `src`'s rows can follow `dst`'s (same dtype and row shape, or `dst` still empty).
fn same_rows(dst: &Tensor, src: &Tensor) -> bool {
    dst.shape.first().copied().unwrap_or(0) == 0 || (dst.dtype == src.dtype && dst.shape.get(1..) == src.shape.get(1..))
}

impl Batch {
    /// The batch of `groups`, leaving out degenerate groups (zero advantage: no gradient).
    pub fn from_groups(groups: &[Group]) -> Batch {
        let mut b = Batch::default();
        let mut n_ep = 0i64;
        for g in groups.iter().filter(|g| !g.is_degenerate()) {
            for (t, adv) in &g.episodes {
                let steps = t.decisions();
                if steps == 0 {
                    continue;
                }
                if !same_rows(&b.tokens, &t.tokens) || !same_rows(&b.logp, &t.logp) {
                    tracing::warn!(episode = t.episode_id, actor = %t.actor, tokens = ?t.tokens.shape, logp = ?t.logp.shape, batch_tokens = ?b.tokens.shape, "episode left out of the update: its decisions are shaped unlike the batch's (another policy head?)");
                    continue;
                }
                for (k, col) in &t.obs {
                    append(b.obs.entry(k.clone()).or_default(), col);
                }
                append(&mut b.tokens, &t.tokens);
                append(&mut b.logp, &t.logp);
                b.instruction.extend(std::iter::repeat_n(t.instruction.clone(), steps));
                b.task.extend(std::iter::repeat_n(t.task.clone(), steps));
                b.advantages.extend(std::iter::repeat_n(*adv, steps));
                b.episode.extend(std::iter::repeat_n(n_ep, steps));
                b.env_steps += t.len();
                n_ep += 1;
            }
        }
        b
    }

    /// Decisions in the batch.
    pub fn len(&self) -> usize {
        self.advantages.len()
    }

    /// Whether there is nothing to train on.
    pub fn is_empty(&self) -> bool {
        self.advantages.is_empty()
    }
}

impl Trainer {
    /// `crl.trainer.Trainer(config, run_dir)`. The base checkpoint must exist ([`pretrain`]
    /// builds it; the coordinator runs `learner pretrain` before it starts the learner).
    pub fn new(config_json: &str, run_dir: &str) -> Result<Self> {
        Python::attach(|py| {
            let cfg = json_loads(py, config_json)?;
            let obj =
                py.import("crl.trainer").and_then(|m| m.getattr("Trainer")?.call1((cfg, run_dir))).map_err(py_err)?;
            Ok(Trainer { obj: obj.unbind() })
        })
    }

    fn call(
        &self,
        name: &str,
        args: impl for<'py> FnOnce(Python<'py>) -> PyResult<Bound<'py, pyo3::types::PyTuple>>,
    ) -> Result<Py<PyAny>> {
        Python::attach(|py| {
            let a = args(py).map_err(py_err)?;
            self.obj.bind(py).call_method1(name, a).map(|v| v.unbind()).map_err(py_err)
        })
    }

    /// Stage `stage` trains on `tasks`.
    pub fn begin_stage(&self, stage: u32, tasks: &[String]) -> Result<()> {
        self.call("begin_stage", |py| {
            pyo3::types::PyTuple::new(py, [stage.into_pyobject(py)?.into_any(), tasks.to_vec().into_pyobject(py)?])
        })?;
        Ok(())
    }

    /// Ends stage `stage`, saving its adapter in `dir`.
    pub fn end_stage(&self, stage: u32, dir: &str) -> Result<()> {
        self.call("end_stage", |py| {
            pyo3::types::PyTuple::new(py, [stage.into_pyobject(py)?.into_any(), dir.into_pyobject(py)?.into_any()])
        })?;
        Ok(())
    }

    /// One GRPO update; returns the trainer's stats as JSON.
    pub fn update(&self, b: &Batch) -> Result<serde_json::Value> {
        Python::attach(|py| -> Result<serde_json::Value> {
            let d = batch_dict(py, b)?;
            let stats = self.obj.bind(py).call_method1("update", (d,)).map_err(py_err)?;
            let text: String =
                py.import("json").and_then(|j| j.call_method1("dumps", (stats,))?.extract()).map_err(py_err)?;
            Ok(serde_json::from_str(&text)?)
        })
    }

    /// (adapter_model.safetensors bytes, adapter_config.json).
    /// The bytes are a view of the Python object, not a copy.
    pub fn adapter_state(&self) -> Result<(proto::Bytes, String)> {
        Python::attach(|py| {
            let r = self.obj.bind(py).call_method0("adapter_state").map_err(py_err)?;
            let (b, c): (Bound<PyAny>, String) = r.extract().map_err(py_err)?;
            let bytes = runtime::python::shared_bytes(
                b.cast::<PyBytes>().map_err(|e| anyhow!("adapter_state must return bytes: {e}"))?,
            );
            Ok((bytes, c))
        })
    }

    /// (slot, base_delta) of the current adapter: `Trainer.adapter_meta()` when the trainer has
    /// it (methods with adapter slots or merged bases), else ("default", no delta).
    /// The delta is a view of the Python object, like `adapter_state`'s bytes.
    pub fn adapter_meta(&self) -> Result<(String, proto::Bytes)> {
        Python::attach(|py| {
            let t = self.obj.bind(py);
            if !t.hasattr("adapter_meta").map_err(py_err)? {
                return Ok(("default".to_string(), proto::Bytes::new()));
            }
            let (slot, delta): (String, Bound<PyAny>) =
                t.call_method0("adapter_meta").and_then(|r| r.extract()).map_err(py_err)?;
            let delta = runtime::python::shared_bytes(
                delta.cast::<PyBytes>().map_err(|e| anyhow!("adapter_meta's base_delta must be bytes: {e}"))?,
            );
            Ok((slot, delta))
        })
    }

    /// Saves adapter, optimiser and trainer state in `dir`.
    pub fn save_checkpoint(&self, dir: &str) -> Result<()> {
        self.call("save_checkpoint", |py| pyo3::types::PyTuple::new(py, [dir]))?;
        Ok(())
    }

    /// Loads a checkpoint from `dir`; false when there is none.
    pub fn load_checkpoint(&self, dir: &str) -> Result<bool> {
        let r = self.call("load_checkpoint", |py| pyo3::types::PyTuple::new(py, [dir]))?;
        Python::attach(|py| r.bind(py).extract::<bool>().map_err(py_err))
    }
}

/// Whether the configured policy is crl's own VLA, whose base `learner pretrain` builds; a
/// policy of your own (`policy.entry`) brings its own weights.
fn builds_own_base(config_json: &str) -> bool {
    serde_json::from_str::<serde_json::Value>(config_json)
        .ok()
        .and_then(|v| v["policy"]["entry"].as_str().map(|e| e.starts_with("crl.policies.vla:")))
        .unwrap_or(true)
}

/// Builds the base checkpoint if missing (`learner pretrain`): `crl.pretrain.ensure_base`.
pub fn pretrain(config_json: &str) -> Result<String> {
    if !builds_own_base(config_json) {
        tracing::info!("policy.entry is not crl's VLA: it brings its own base weights, nothing to pretrain");
        return Ok(String::new());
    }
    Python::attach(|py| {
        let cfg = json_loads(py, config_json)?;
        py.import("crl.pretrain").and_then(|m| m.getattr("ensure_base")?.call1((cfg,))?.extract()).map_err(py_err)
    })
}

/// The batch as the dict `crl.trainer.Trainer.update` takes (numpy arrays by field).
pub fn batch_dict<'py>(py: Python<'py>, b: &Batch) -> Result<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    for (k, t) in &b.obs {
        d.set_item(k, tensor_to_array(py, t)?).map_err(py_err)?;
    }
    d.set_item("tokens", tensor_to_array(py, &b.tokens)?).map_err(py_err)?;
    d.set_item("logp", tensor_to_array(py, &b.logp)?).map_err(py_err)?;
    d.set_item("advantages", numpy::PyArray1::from_vec(py, b.advantages.clone())).map_err(py_err)?;
    d.set_item("episode", numpy::PyArray1::from_vec(py, b.episode.clone())).map_err(py_err)?;
    d.set_item("instruction", b.instruction.clone()).map_err(py_err)?;
    d.set_item("task", b.task.clone()).map_err(py_err)?;
    Ok(d)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proto::msg::{DType, Trajectory};

    /// An episode of `steps` single-step decisions, each row of tokens holding `mark`.
    fn episode(id: u64, task: &str, steps: usize, mark: i64) -> Trajectory {
        let tokens: Vec<u8> = std::iter::repeat_n(mark, steps * 7).flat_map(|v| v.to_le_bytes()).collect();
        Trajectory {
            episode_id: id,
            epoch: 0,
            work_id: 1,
            group_size: 2,
            stage: 1,
            task: task.into(),
            instruction: format!("do {task}"),
            init_state: 0,
            seed: 0,
            policy_version: 0,
            trains_version: 1,
            actor: "a".into(),
            obs: vec![("proprio".into(), Tensor::from_f32(vec![steps as u32, 2], &vec![mark as f32; steps * 2]))],
            tokens: Tensor { dtype: DType::I64, shape: vec![steps as u32, 7], data: tokens },
            logp: Tensor::from_f32(vec![steps as u32, 7], &vec![-0.5; steps * 7]),
            decision_steps: vec![1; steps],
            rewards: Tensor::from_f32(vec![steps as u32], &vec![0.0; steps]),
            success: false,
            error: None,
            lease_tag: vec![],
        }
    }

    fn group(episodes: Vec<(Trajectory, f32)>) -> Group {
        Group { work_id: 1, trains_version: 1, episodes, errors: 0 }
    }

    #[test]
    fn a_batch_has_one_row_per_decision_with_its_episodes_advantage_index_and_task() {
        let g = group(vec![(episode(1, "left", 2, 11), 1.0), (episode(2, "left", 3, 22), -1.0)]);
        let h = group(vec![(episode(3, "right", 1, 33), 0.5), (episode(4, "right", 1, 44), -0.5)]);
        let b = Batch::from_groups(&[g, h]);
        assert_eq!(b.len(), 7);
        assert!(!b.is_empty());
        assert_eq!(b.advantages, vec![1.0, 1.0, -1.0, -1.0, -1.0, 0.5, -0.5]);
        assert_eq!(b.episode, vec![0, 0, 1, 1, 1, 2, 3]);
        assert_eq!(b.task, ["left", "left", "left", "left", "left", "right", "right"]);
        assert_eq!(b.instruction[6], "do right");
        assert_eq!((b.env_steps, b.tokens.shape.clone(), b.logp.shape.clone()), (7, vec![7, 7], vec![7, 7]));
        // Rows stay in episode order, columns beside them: row 2 is episode 2's first decision.
        let row = |t: &Tensor, i: usize| i64::from_le_bytes(t.data[i * 56..i * 56 + 8].try_into().unwrap());
        assert_eq!((row(&b.tokens, 0), row(&b.tokens, 2), row(&b.tokens, 6)), (11, 22, 44));
        assert_eq!(b.obs["proprio"].shape, vec![7, 2]);
        assert_eq!(b.obs["proprio"].data[2 * 8..2 * 8 + 4], 22f32.to_le_bytes());
    }

    #[test]
    fn degenerate_groups_empty_episodes_and_misshaped_ones_are_left_out() {
        let flat = group(vec![(episode(1, "t", 2, 1), 0.0), (episode(2, "t", 2, 2), 0.0)]);
        assert!(Batch::from_groups(std::slice::from_ref(&flat)).is_empty(), "equal returns carry no gradient");
        let mut chunky = episode(4, "t", 2, 4);
        chunky.tokens = Tensor { dtype: DType::I64, shape: vec![2, 14], data: vec![0; 2 * 14 * 8] };
        let mixed = group(vec![(episode(3, "t", 2, 3), 1.0), (chunky, -1.0), (episode(5, "t", 0, 5), -1.0)]);
        let b = Batch::from_groups(&[flat, mixed]);
        assert_eq!((b.len(), b.episode.clone(), b.advantages.clone()), (2, vec![0, 0], vec![1.0, 1.0]));
    }
}
