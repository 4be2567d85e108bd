//! `[logging]`: TensorBoard and Weights & Biases.

use serde::{Deserialize, Serialize};

/// `[logging]`: the tools a run's metrics are also written for. The coordinator runs
/// `python -m crl.loggers` beside the run, which follows `metrics.jsonl` (the learner's
/// updates, the stages' rows) into each backend.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LoggingSection {
    /// "tensorboard" (event files under `runs/{run}/tb/`) and/or "wandb" (under
    /// `runs/{run}/wandb/`; offline unless `WANDB_API_KEY` is set, `wandb sync` uploads later).
    /// Default: none beyond the run's own files.
    pub backends: Vec<LogBackend>,
    /// The W&B project the run is logged to.
    pub wandb_project: String,
}

impl Default for LoggingSection {
    fn default() -> Self {
        LoggingSection { backends: vec![], wandb_project: "crl".into() }
    }
}

/// One `logging.backends` entry.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LogBackend {
    /// TensorBoard event files.
    Tensorboard,
    /// Weights & Biases.
    Wandb,
}
