//! `[suite]`: the simulator suite, its task stream and held-out tasks, image size, perturbations.

use serde::{Deserialize, Serialize};

/// `[suite]`
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SuiteSection {
    /// Registered suite name (`actor suites` lists them).
    pub name: String,
    /// Training tasks in stream order; empty = the suite's own training list.
    pub train: Vec<String>,
    /// Held-out tasks; empty = the suite's own held-out list.
    pub held_out: Vec<String>,
    /// Shuffle the training order with this seed (None keeps `train`'s order).
    pub order_seed: Option<u64>,
    /// Camera image side in pixels.
    pub image_size: u32,
    /// Episode horizon; 0 = the suite's default.
    pub horizon: u32,
    /// Per-task perturbations: `{ task = { camera = .., lighting = .., base = .. } }`.
    pub perturbations: toml::Table,
    /// Demonstrations from files instead of the scripted expert (for the base's pretraining,
    /// ER, sft, Fisher energy): a LeRobotDataset v3.0 directory, or LIBERO's HDF5
    /// demonstration files (one file or a directory of them); empty = the scripted expert.
    pub demos: String,
}

impl Default for SuiteSection {
    fn default() -> Self {
        SuiteSection {
            name: "tabletop".into(),
            train: vec![],
            held_out: vec![],
            order_seed: None,
            image_size: 64,
            horizon: 0,
            perturbations: toml::Table::new(),
            demos: String::new(),
        }
    }
}
