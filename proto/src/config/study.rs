//! Study files (`coordinator study`): methods × seeds of one run config, and named variants.

use super::{ConfigError, Method};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// A study: methods × seeds over one run config (`coordinator study STUDY`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StudyConfig {
    /// `[study]`
    pub study: StudySection,
}

/// `[study]`
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StudySection {
    /// Study name: runs go to `runs/{name}/{method}-s{seed}/`.
    pub name: String,
    /// The run config every run starts from, relative to the study file.
    pub config: String,
    /// Methods compared.
    pub methods: Vec<Method>,
    /// Seeds per method.
    #[serde(default = "default_seeds")]
    pub seeds: Vec<u64>,
    /// `section.key=value` overrides applied to every run.
    #[serde(default)]
    pub set: Vec<String>,
    /// Named variations, one table row each (the paper's ablations and study variations):
    /// `name = ["section.key=value", ...]` applied on top of `set` (they may set
    /// `run.method`). Each runs with every seed, after the `methods` rows.
    #[serde(default)]
    pub variants: std::collections::BTreeMap<String, Vec<String>>,
    /// Overrides `coordinator study --miniature` adds to its defaults (after every row's
    /// own), for what a row needs to stay small (a long stream cut short, a bigger base).
    #[serde(default)]
    pub miniature: Vec<String>,
    /// Run `coordinator analyze` on every run (ΔW's effective rank and nuclear norm, the
    /// Fisher energy: the paper's Table 4) and put its figures in the report.
    #[serde(default)]
    pub analyze: bool,
}

fn default_seeds() -> Vec<u64> {
    vec![0]
}

impl StudyConfig {
    /// Reads a study file.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let origin = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Io { path: origin.clone(), source })?;
        let s: StudyConfig =
            toml::from_str(&text).map_err(|e| ConfigError::Invalid { path: origin.clone(), message: e.to_string() })?;
        crate::keys::validate_chunk("study.name", &s.study.name)
            .map_err(|message| ConfigError::Value { path: origin.clone(), message })?;
        if (s.study.methods.is_empty() && s.study.variants.is_empty()) || s.study.seeds.is_empty() {
            return Err(ConfigError::Value {
                path: origin,
                message: "a study needs study.seeds and study.methods or study.variants".into(),
            });
        }
        for name in s.study.variants.keys() {
            crate::keys::validate_chunk("study.variants", name)
                .map_err(|message| ConfigError::Value { path: origin.clone(), message })?;
            if s.study.methods.iter().any(|m| m.as_str() == name) {
                return Err(ConfigError::Value {
                    path: origin,
                    message: format!(
                        "study.variants.{name} has the name of a method in study.methods; rename the variant"
                    ),
                });
            }
        }
        Ok(s)
    }
}
