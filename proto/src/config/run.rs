//! `[run]`: the run's name, seed and continual-learning method.

use serde::{Deserialize, Serialize};

/// `[run]`
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RunSection {
    /// Run name: the `{run}` of every key and of `runs/{run}/`.
    pub name: String,
    /// Seed of everything the run draws (initial states, sampling, init).
    pub seed: u64,
    /// The continual-learning method.
    pub method: Method,
    /// The ablation or variation this run belongs to (a study's `[study.variants]` name);
    /// `coordinator report` groups runs by it, else by method. Empty for plain runs.
    pub variant: String,
}

impl Default for RunSection {
    fn default() -> Self {
        RunSection { name: "crl".into(), seed: 0, method: Method::Seqft, variant: String::new() }
    }
}

impl RunSection {
    /// The row a run belongs to in a study table: its variant, else its method.
    pub fn label(&self) -> String {
        if self.variant.is_empty() {
            self.method.as_str().to_string()
        } else {
            self.variant.clone()
        }
    }
}

/// The continual-learning methods of the paper (appendix, "Evaluation Algorithms").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Method {
    /// Sequential fine-tuning: train each task in turn, nothing else.
    Seqft,
    /// Multitask oracle: all training tasks in one stage.
    Multitask,
    /// Elastic weight consolidation.
    Ewc,
    /// Expert replay (behaviour cloning on earlier tasks' demonstrations).
    Er,
    /// Dark experience replay (logit matching on earlier interactions).
    Der,
    /// Dynamic weight expansion: one adapter per task.
    Dwe,
    /// Slow learner with classifier alignment: layerwise learning rates.
    Slca,
    /// RETAIN: discounted merging of each task's delta into the base.
    Retain,
    /// Ablation: supervised fine-tuning on demonstrations instead of RL.
    Sft,
}

impl Method {
    /// The config spelling (`seqft`, `ewc`, …).
    pub fn as_str(self) -> &'static str {
        match self {
            Method::Seqft => "seqft",
            Method::Multitask => "multitask",
            Method::Ewc => "ewc",
            Method::Er => "er",
            Method::Der => "der",
            Method::Dwe => "dwe",
            Method::Slca => "slca",
            Method::Retain => "retain",
            Method::Sft => "sft",
        }
    }
}
