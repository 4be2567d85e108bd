//! The task catalogue, asked of the actor binary (`actor suites --json --full`), so that a
//! config naming an unknown suite or task fails before anything starts.

use anyhow::{anyhow, bail, Context, Result};
use proto::config::RunConfig;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use std::collections::BTreeMap;
use std::path::Path;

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

/// Asks `actor_bin` for the catalogue (with `suite` too when it is an entry point).
pub fn catalogue(actor_bin: &Path, python: &str, suite: &str) -> Result<serde_json::Value> {
    let mut cmd = std::process::Command::new(actor_bin);
    if !python.is_empty() {
        cmd.args(["--python", python]);
    }
    cmd.args(["suites", "--json", "--full"]);
    if suite.contains(':') {
        cmd.args(["--include", suite]);
    }
    let out = cmd.output().with_context(|| format!("running {} suites", actor_bin.display()))?;
    if !out.status.success() {
        bail!("`actor suites` failed: {}", String::from_utf8_lossy(&out.stderr));
    }
    // Simulators may print to stdout while importing (LIBERO does): the JSON is the last line.
    let text = String::from_utf8_lossy(&out.stdout);
    let line = text.lines().rev().find(|l| l.starts_with('{')).unwrap_or("");
    serde_json::from_str(line).context("`actor suites --json` printed no JSON")
}

/// Resolves the config's suite and tasks against the catalogue: defaults from the suite,
/// every name checked, the order shuffled by `order_seed` if set.
pub fn plan(cfg: &RunConfig, catalogue: &serde_json::Value) -> Result<Plan> {
    let names: Vec<&String> = catalogue.as_object().map(|o| o.keys().collect()).unwrap_or_default();
    let suite = catalogue.get(&cfg.suite.name).ok_or_else(|| {
        anyhow!("unknown suite {:?} (suite.name); suites: {}", cfg.suite.name, names.iter().map(|s| s.as_str()).collect::<Vec<_>>().join(", "))
    })?;
    if let Some(e) = suite.get("error").and_then(|e| e.as_str()) {
        bail!("suite {:?} is not usable here: {e}; install it (see README, `make setup-*`)", cfg.suite.name);
    }
    let list = |k: &str| -> Vec<String> {
        suite[k].as_array().into_iter().flatten().filter_map(|v| v.as_str().map(String::from)).collect()
    };
    let tasks = suite["tasks"].as_object().cloned().unwrap_or_default();
    let known: Vec<&str> = tasks.keys().map(|s| s.as_str()).collect();
    let check = |section: &str, names: &[String]| -> Result<()> {
        for n in names {
            if !tasks.contains_key(n) {
                bail!("unknown task {n:?} in suite.{section} of suite {:?}; its tasks: {}", cfg.suite.name, known.join(", "));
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
    let n_init = tasks
        .iter()
        .map(|(k, v)| (k.clone(), v["n_init_states"].as_u64().unwrap_or(1).max(1) as u32))
        .collect();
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
