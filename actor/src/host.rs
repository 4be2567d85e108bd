//! The Rust face of `crl.host.ActorHost`: typed calls across the Python boundary.

use anyhow::{anyhow, Result};
use proto::msg::Tensor;
use pyo3::prelude::*;
use pyo3::types::{PyBytes, PyDict, PyList};
use runtime::python::{array_to_tensor, format_err};

/// One observation as it came out of a simulator: a Python dict kept on the Python side,
/// plus the instruction.
pub struct Obs(pub Py<PyAny>);

/// A step's outcome.
pub struct StepOut {
    /// Next observation.
    pub obs: Obs,
    /// Reward.
    pub reward: f32,
    /// Episode over.
    pub done: bool,
    /// Task achieved.
    pub success: bool,
}

/// The policy's answer for a batch: rows follow the slots asked.
pub struct ActOut {
    /// i64 [B, D].
    pub tokens: Tensor,
    /// f32 [B, D].
    pub logp: Tensor,
    /// Python array of actions, f32 [B, D], indexed per row when stepping.
    pub actions: Py<PyAny>,
}

/// The embedded `ActorHost`.
pub struct Host {
    obj: Py<PyAny>,
}

fn err(e: PyErr) -> anyhow::Error {
    anyhow!(format_err(&e))
}

impl Host {
    /// Builds simulators and the policy from the resolved config (JSON). `kind`: model, expert
    /// or random.
    pub fn new(config_json: &str, kind: &str) -> Result<Self> {
        Python::attach(|py| {
            let m = py.import("crl.host").map_err(err)?;
            let obj = m.getattr("ActorHost").map_err(err)?.call1((config_json, kind)).map_err(err)?;
            Ok(Host { obj: obj.unbind() })
        })
    }

    /// The instruction of `task`.
    pub fn instruction(&self, task: &str) -> Result<String> {
        Python::attach(|py| self.obj.bind(py).call_method1("instruction", (task,)).and_then(|v| v.extract()).map_err(err))
    }

    /// The horizon of `task`.
    pub fn horizon(&self, task: &str) -> Result<u32> {
        Python::attach(|py| self.obj.bind(py).call_method1("horizon", (task,)).and_then(|v| v.extract()).map_err(err))
    }

    /// Resets slot `slot` to initial state `init_state` of `task`. A simulator exception is an
    /// `Err` carrying its message and traceback.
    pub fn reset(&self, slot: usize, task: &str, seed: u64, init_state: u32) -> Result<Obs> {
        Python::attach(|py| {
            let o = self.obj.bind(py).call_method1("reset", (slot, task, seed, init_state)).map_err(err)?;
            Ok(Obs(o.unbind()))
        })
    }

    /// Steps slot `slot` with row `row` of `actions`.
    pub fn step(&self, slot: usize, actions: &Py<PyAny>, row: usize) -> Result<StepOut> {
        Python::attach(|py| {
            let a = actions.bind(py).get_item(row).map_err(err)?;
            let r = self.obj.bind(py).call_method1("step", (slot, a)).map_err(err)?;
            let (obs, reward, done, success): (Bound<PyAny>, f32, bool, bool) = r.extract().map_err(err)?;
            Ok(StepOut { obs: Obs(obs.unbind()), reward, done, success })
        })
    }

    /// One batched policy call over the observations of `slots`.
    pub fn act(&self, slots: &[usize], obs: &[&Obs], greedy: bool, seed: u64) -> Result<ActOut> {
        Python::attach(|py| {
            let list = PyList::new(py, obs.iter().map(|o| o.0.bind(py))).map_err(err)?;
            let r = self.obj.bind(py).call_method1("act", (slots.to_vec(), list, greedy, seed)).map_err(err)?;
            let (tokens, logp, actions): (Bound<PyAny>, Bound<PyAny>, Bound<PyAny>) = r.extract().map_err(err)?;
            Ok(ActOut { tokens: array_to_tensor(&tokens)?, logp: array_to_tensor(&logp)?, actions: actions.unbind() })
        })
    }

    /// Hot-swaps the weights of adapter slot `slot` (and the merged base deltas, if any).
    pub fn set_adapter(&self, safetensors: &[u8], config_json: &str, slot: &str, base_delta: &[u8]) -> Result<()> {
        Python::attach(|py| {
            let b = PyBytes::new(py, safetensors);
            let d = PyBytes::new(py, base_delta);
            self.obj.bind(py).call_method1("set_adapter", (b, config_json, slot, d)).map_err(err)?;
            Ok(())
        })
    }

    /// Acts with adapter slot `slot` ("base": no adapter) from now on.
    pub fn use_slot(&self, slot: &str) -> Result<()> {
        Python::attach(|py| self.obj.bind(py).call_method1("use_slot", (slot,)).map(|_| ()).map_err(err))
    }

    /// Frees the simulators.
    pub fn close(&self) {
        Python::attach(|py| {
            if let Err(e) = self.obj.bind(py).call_method0("close") {
                tracing::warn!(error = %format_err(&e), "closing simulators");
            }
        })
    }
}

impl Obs {
    /// The observation's arrays (`rgb`, `proprio`, …) as tensors, sorted by key; strings and
    /// other values are skipped.
    pub fn arrays(&self) -> Result<Vec<(String, Tensor)>> {
        Python::attach(|py| {
            let d = self.0.bind(py).cast::<PyDict>().map_err(|e| anyhow!("an observation must be a dict: {e}"))?;
            let mut out = Vec::new();
            for (k, v) in d.iter() {
                if v.hasattr("dtype").unwrap_or(false) {
                    let key: String = k.extract().map_err(err)?;
                    let t = array_to_tensor(&v).map_err(|e| anyhow!("observation[{key:?}]: {e}"))?;
                    out.push((key, t));
                }
            }
            out.sort_by(|a, b| a.0.cmp(&b.0));
            Ok(out)
        })
    }
}

/// `crl.host.suites_json(extra)` parsed: every registered suite, plus suites named by entry
/// point (`module:function`).
pub fn suites_json_with(extra: &[String]) -> Result<serde_json::Value> {
    let text: String = Python::attach(|py| {
        py.import("crl.host").and_then(|m| m.getattr("suites_json")?.call1((extra.to_vec(),))?.extract()).map_err(err)
    })?;
    Ok(serde_json::from_str(&text)?)
}

/// `crl.host.suites_json()` parsed.
pub fn suites_json() -> Result<serde_json::Value> {
    let text: String = Python::attach(|py| {
        py.import("crl.host").and_then(|m| m.getattr("suites_json")?.call0()?.extract()).map_err(err)
    })?;
    Ok(serde_json::from_str(&text)?)
}
