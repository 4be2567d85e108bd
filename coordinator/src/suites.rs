//! The task catalogue, asked of the suite's own venv (`python -m crl.engine suites --out FILE`),
//! so that a config naming an unknown suite or task fails before anything starts.

use anyhow::{anyhow, bail, Context, Result};
use proto::config::RunConfig;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use std::collections::BTreeMap;

/// What a run trains and evaluates on.
#[derive(Debug, Clone, PartialEq)]
pub struct Plan {
    /// Training tasks in stream order.
    pub train: Vec<String>,
    /// Held-out tasks.
    pub held_out: Vec<String>,
    /// Initial states per task.
    pub n_init: BTreeMap<String, u32>,
}

/// The catalogue of every suite the config's venv (`actors.python`) has, plus the config's
/// suite when it is an entry point (`module:function`). Simulators may print while they
/// import, so the JSON travels through a file of its own.
pub fn catalogue(cfg: &RunConfig) -> Result<serde_json::Value> {
    let venv = runtime::venv::resolve(Some(cfg.actors.python.as_str()));
    let out = std::env::temp_dir().join(format!("crl-catalogue-{}-{}.json", std::process::id(), runtime::now_ms()));
    let mut cmd = runtime::venv::python_module(&venv, "crl.engine");
    cmd.arg("suites").arg("--out").arg(&out);
    if cfg.suite.name.contains(':') {
        cmd.args(["--include", cfg.suite.name.as_str()]);
    }
    let run =
        cmd.stdin(std::process::Stdio::null()).stdout(std::process::Stdio::null()).output().with_context(|| {
            format!("asking {} for the suite catalogue (is the venv built? `make setup`)", venv.display())
        })?;
    let text = std::fs::read_to_string(&out);
    let _ = std::fs::remove_file(&out);
    if !run.status.success() {
        bail!(
            "listing the suites in {} failed ({}): {}",
            venv.display(),
            run.status,
            String::from_utf8_lossy(&run.stderr).trim()
        );
    }
    serde_json::from_str(&text.context("the suite catalogue was not written")?)
        .context("the suite catalogue is not JSON")
}

/// Resolves the config's suite and tasks against the catalogue: defaults from the suite,
/// every name checked, the order shuffled by `order_seed` if set.
pub fn plan(cfg: &RunConfig, catalogue: &serde_json::Value) -> Result<Plan> {
    let names: Vec<&String> = catalogue.as_object().map(|o| o.keys().collect()).unwrap_or_default();
    let suite = catalogue.get(&cfg.suite.name).ok_or_else(|| {
        anyhow!(
            "unknown suite {:?} (suite.name); suites: {}",
            cfg.suite.name,
            names.iter().map(|s| s.as_str()).collect::<Vec<_>>().join(", ")
        )
    })?;
    if let Some(e) = suite.get("error").and_then(|e| e.as_str()) {
        bail!("suite {:?} is not usable here: {e} (docs/simulators.md)", cfg.suite.name);
    }
    let list = |k: &str| -> Vec<String> {
        suite[k].as_array().into_iter().flatten().filter_map(|v| v.as_str().map(String::from)).collect()
    };
    let tasks = suite["tasks"].as_object().cloned().unwrap_or_default();
    let known: Vec<&str> = tasks.keys().map(|s| s.as_str()).collect();
    let check = |section: &str, names: &[String]| -> Result<()> {
        for n in names {
            if !tasks.contains_key(n) {
                bail!(
                    "unknown task {n:?} in suite.{section} of suite {:?}; its tasks: {}",
                    cfg.suite.name,
                    known.join(", ")
                );
            }
        }
        Ok(())
    };
    let mut train = if cfg.suite.train.is_empty() { list("train") } else { cfg.suite.train.clone() };
    let held_out = if cfg.suite.held_out.is_empty() { list("held_out") } else { cfg.suite.held_out.clone() };
    check("train", &train)?;
    check("held_out", &held_out)?;
    if let Some(t) = train.iter().find(|t| held_out.contains(t)) {
        bail!("task {t:?} is both in suite.train and suite.held_out: a held-out task must never be trained on");
    }
    for task in cfg.suite.perturbations.keys().chain(cfg.stage.extra_episodes.keys()) {
        if !tasks.contains_key(task) {
            bail!("unknown task {task:?} in suite.perturbations / stage.extra_episodes; tasks: {}", known.join(", "));
        }
    }
    if let Some(seed) = cfg.suite.order_seed {
        train.shuffle(&mut rand::rngs::StdRng::seed_from_u64(seed));
    }
    let n_init =
        tasks.iter().map(|(k, v)| (k.clone(), v["n_init_states"].as_u64().unwrap_or(1).max(1) as u32)).collect();
    Ok(Plan { train, held_out, n_init })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cat() -> serde_json::Value {
        serde_json::json!({
            "toy": {"train": ["a", "b"], "held_out": ["h"], "tasks": {
                "a": {"n_init_states": 5}, "b": {"n_init_states": 5}, "h": {"n_init_states": 3}}},
            "broken": {"error": "ModuleNotFoundError: robosuite"}
        })
    }

    fn cfg(extra: &str) -> RunConfig {
        RunConfig::parse(&format!("[suite]\nname = \"toy\"\n{extra}"), "t", &[]).unwrap()
    }

    #[test]
    fn defaults_come_from_the_suite() {
        let p = plan(&cfg(""), &cat()).unwrap();
        assert_eq!(p.train, vec!["a", "b"]);
        assert_eq!(p.held_out, vec!["h"]);
        assert_eq!(p.n_init["h"], 3);
    }

    #[test]
    fn unknown_names_fail_listing_what_exists() {
        let e = plan(&cfg("train = [\"a\", \"zz\"]"), &cat()).unwrap_err().to_string();
        assert!(e.contains("\"zz\"") && e.contains("a, b, h"), "{e}");
        let mut c = cfg("");
        c.suite.name = "nope".into();
        let e = plan(&c, &cat()).unwrap_err().to_string();
        assert!(e.contains("nope") && e.contains("toy"), "{e}");
        let mut c = cfg("");
        c.suite.name = "broken".into();
        assert!(plan(&c, &cat()).unwrap_err().to_string().contains("robosuite"));
        let e = plan(&cfg("train = [\"h\"]"), &cat()).unwrap_err().to_string();
        assert!(e.contains("held-out"), "{e}");
    }

    #[test]
    fn order_seed_shuffles_reproducibly() {
        let a = plan(&cfg("train = [\"a\", \"b\"]\norder_seed = 3"), &cat()).unwrap();
        let b = plan(&cfg("train = [\"a\", \"b\"]\norder_seed = 3"), &cat()).unwrap();
        assert_eq!(a.train, b.train);
        let mut sorted = a.train.clone();
        sorted.sort();
        assert_eq!(sorted, vec!["a", "b"]);
    }
}
