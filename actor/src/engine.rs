//! The Rust face of `crl.engine.ActorEngine`: typed calls across the Python boundary.

use anyhow::{anyhow, Result};
use proto::msg::Tensor;
use pyo3::prelude::*;
use pyo3::types::{PyBytes, PyDict, PyList};
use runtime::python::{array_to_tensor, format_err, py_err};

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
    /// What each decision sampled, [B, ...] (i64 tokens or an f32 denoising chain).
    pub tokens: Tensor,
    /// Behaviour log-probability factors, f32 [B, L].
    pub logp: Tensor,
    /// The actions to execute, f32 [B, H, D]: a chunk of H env steps per decision (H = 1 for
    /// a single-action head).
    pub executed: Tensor,
    /// The same actions as the Python array, indexed per row and chunk step when stepping.
    pub actions: Py<PyAny>,
}

impl ActOut {
    /// H: env steps each decision of this batch asks for (≥ 1, checked by [`Engine::act`]).
    pub fn chunk(&self) -> usize {
        self.executed.shape[1] as usize
    }
}

/// The embedded `ActorEngine`.
pub struct Engine {
    obj: Py<PyAny>,
}

impl Engine {
    /// Builds simulators and the policy from the resolved config (JSON). `kind`: model, expert
    /// or random.
    pub fn new(config_json: &str, kind: &str) -> Result<Self> {
        Python::attach(|py| {
            let m = py.import("crl.engine").map_err(py_err)?;
            let obj = m.getattr("ActorEngine").map_err(py_err)?.call1((config_json, kind)).map_err(py_err)?;
            Ok(Engine { obj: obj.unbind() })
        })
    }

    /// Threads of the policy's torch pool (0 without torch).
    pub fn torch_threads(&self) -> Result<u32> {
        Python::attach(|py| self.obj.bind(py).call_method0("torch_threads").and_then(|v| v.extract()).map_err(py_err))
    }

    /// Whether an episode's decisions are the same whichever batch row it runs in, which
    /// filling a work item's tail from the next lease needs to keep a seeded run's episodes;
    /// None until the policy's first call has been probed (`ActorEngine.rows_independent`).
    pub fn rows_independent(&self) -> Result<Option<bool>> {
        Python::attach(|py| {
            self.obj.bind(py).call_method0("rows_independent").and_then(|v| v.extract()).map_err(py_err)
        })
    }

    /// The instruction of `task`.
    pub fn instruction(&self, task: &str) -> Result<String> {
        Python::attach(|py| {
            self.obj.bind(py).call_method1("instruction", (task,)).and_then(|v| v.extract()).map_err(py_err)
        })
    }

    /// The horizon of `task`.
    pub fn horizon(&self, task: &str) -> Result<u32> {
        Python::attach(|py| {
            self.obj.bind(py).call_method1("horizon", (task,)).and_then(|v| v.extract()).map_err(py_err)
        })
    }

    /// How many fixed initial states `task` has.
    pub fn n_init_states(&self, task: &str) -> Result<u32> {
        Python::attach(|py| {
            self.obj.bind(py).call_method1("n_init_states", (task,)).and_then(|v| v.extract()).map_err(py_err)
        })
    }

    /// Resets slot `slot` to initial state `init_state` of `task`. A simulator exception is an
    /// `Err` carrying its message and traceback.
    pub fn reset(&self, slot: usize, task: &str, seed: u64, init_state: u32) -> Result<Obs> {
        Python::attach(|py| {
            let o = self.obj.bind(py).call_method1("reset", (slot, task, seed, init_state)).map_err(py_err)?;
            Ok(Obs(o.unbind()))
        })
    }

    /// Steps slot `slot` with action `h` of the chunk in row `row` of `actions` [B, H, D].
    pub fn step(&self, slot: usize, actions: &Py<PyAny>, row: usize, h: usize) -> Result<StepOut> {
        Python::attach(|py| {
            let a = actions.bind(py).get_item(row).and_then(|r| r.get_item(h)).map_err(py_err)?;
            let r = self.obj.bind(py).call_method1("step", (slot, a)).map_err(py_err)?;
            let (obs, reward, done, success): (Bound<PyAny>, f32, bool, bool) = r.extract().map_err(py_err)?;
            Ok(StepOut { obs: Obs(obs.unbind()), reward, done, success })
        })
    }

    /// One batched policy call over the observations of `slots`, row `i` sampled from
    /// `seeds[i]`'s stream, the batch padded to `rows` (`crl.engine.ActorEngine.act`).
    pub fn act(&self, slots: &[usize], obs: &[&Obs], greedy: bool, seeds: &[u64], rows: usize) -> Result<ActOut> {
        Python::attach(|py| {
            let list = PyList::new(py, obs.iter().map(|o| o.0.bind(py))).map_err(py_err)?;
            let args = (slots.to_vec(), list, greedy, seeds.to_vec(), rows);
            let r = self.obj.bind(py).call_method1("act", args).map_err(py_err)?;
            let (tokens, logp, actions): (Bound<PyAny>, Bound<PyAny>, Bound<PyAny>) = r.extract().map_err(py_err)?;
            let executed = array_to_tensor(&actions)?;
            if executed.shape.len() != 3 || executed.shape[0] as usize != slots.len() || executed.shape[1] == 0 {
                return Err(anyhow!(
                    "the policy's actions have shape {:?}: expected [{}, H, D] (a chunk of H ≥ 1 actions per decision)",
                    executed.shape,
                    slots.len()
                ));
            }
            Ok(ActOut {
                tokens: array_to_tensor(&tokens)?,
                logp: array_to_tensor(&logp)?,
                executed,
                actions: actions.unbind(),
            })
        })
    }

    /// Hot-swaps the weights of adapter slot `slot` (and the merged base deltas, if any).
    pub fn set_adapter(&self, safetensors: &[u8], config_json: &str, slot: &str, base_delta: &[u8]) -> Result<()> {
        Python::attach(|py| {
            let b = PyBytes::new(py, safetensors);
            let d = PyBytes::new(py, base_delta);
            self.obj.bind(py).call_method1("set_adapter", (b, config_json, slot, d)).map_err(py_err)?;
            Ok(())
        })
    }

    /// Acts with adapter slot `slot` ("base": no adapter) from now on.
    pub fn use_slot(&self, slot: &str) -> Result<()> {
        Python::attach(|py| self.obj.bind(py).call_method1("use_slot", (slot,)).map(|_| ()).map_err(py_err))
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
                    let key: String = k.extract().map_err(py_err)?;
                    let t = array_to_tensor(&v).map_err(|e| anyhow!("observation[{key:?}]: {e}"))?;
                    out.push((key, t));
                }
            }
            out.sort_by(|a, b| a.0.cmp(&b.0));
            Ok(out)
        })
    }
}

/// `crl.engine.suites_json(extra)` parsed: every registered suite, plus suites named by entry
/// point (`module:function`).
pub fn suites_json(extra: &[String]) -> Result<serde_json::Value> {
    let text: String = Python::attach(|py| {
        py.import("crl.engine")
            .and_then(|m| m.getattr("suites_json")?.call1((extra.to_vec(),))?.extract())
            .map_err(py_err)
    })?;
    Ok(serde_json::from_str(&text)?)
}

/// `actor suites`' output: the catalogue as JSON (`full`: with every task's instruction,
/// initial states and horizon) or as a list a person reads.
pub fn describe_suites(catalogue: &serde_json::Value, json: bool, full: bool) -> String {
    if json && full {
        return catalogue.to_string();
    }
    if json {
        let slim: serde_json::Map<String, serde_json::Value> = catalogue
            .as_object()
            .into_iter()
            .flatten()
            .map(|(k, v)| (k.clone(), serde_json::json!({"train": v.get("train"), "held_out": v.get("held_out"), "error": v.get("error")})))
            .collect();
        return serde_json::Value::Object(slim).to_string();
    }
    let mut out = String::new();
    for (name, v) in catalogue.as_object().into_iter().flatten() {
        if let Some(e) = v.get("error") {
            out += &format!("{name}: unavailable here ({})\n", e.as_str().unwrap_or(""));
            continue;
        }
        out += &format!("{name}\n");
        for (label, key) in [("train", "train"), ("held-out", "held_out")] {
            let tasks: Vec<&str> = v[key].as_array().into_iter().flatten().filter_map(|t| t.as_str()).collect();
            out += &format!("  {label:9} {}\n", tasks.join(", "));
        }
    }
    out.trim_end().to_string()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn suites_are_listed_for_people_and_for_programs() {
        let c = serde_json::json!({
            "toy": {"train": ["a", "b"], "held_out": ["h"], "tasks": {"a": {"horizon": 5}}},
            "robosuite": {"error": "ModuleNotFoundError: robosuite"}
        });
        let text = describe_suites(&c, false, false);
        assert!(text.contains("toy\n  train     a, b\n  held-out  h"), "{text}");
        assert!(text.contains("robosuite: unavailable here (ModuleNotFoundError: robosuite)"), "{text}");
        let slim: serde_json::Value = serde_json::from_str(&describe_suites(&c, true, false)).unwrap();
        assert_eq!(slim["toy"]["train"], serde_json::json!(["a", "b"]));
        assert!(slim["toy"].get("tasks").is_none());
        let full: serde_json::Value = serde_json::from_str(&describe_suites(&c, true, true)).unwrap();
        assert_eq!(full, c);
    }
}
