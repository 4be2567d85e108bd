//! `[methods.*]`: each continual-learning method's hyperparameters (the paper's "Method Hyperparameters").

use serde::{Deserialize, Serialize};

/// `[methods.*]`: the paper's Table "Algorithm-specific hyperparameters".
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct MethodsSection {
    /// EWC.
    pub ewc: EwcConfig,
    /// Expert replay.
    pub er: ReplayConfig,
    /// Dark experience replay.
    pub der: ReplayConfig,
    /// SLCA.
    pub slca: SlcaConfig,
    /// RETAIN.
    pub retain: RetainConfig,
    /// The `sft` ablation.
    pub sft: SftConfig,
}

/// `[methods.sft]`: the paper's ablation setup table (432 demos, 600 steps, batch 256 for
/// five libero-spatial tasks).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SftConfig {
    /// Expert demonstrations per task (432 / 5 tasks).
    pub demos_per_task: u32,
    /// Behaviour-cloning steps per task, spread over the stage's rounds.
    pub steps: u32,
    /// Demonstration steps per behaviour-cloning step.
    pub batch: u32,
    /// Std of the noise added to the executed expert actions (as in pretraining).
    pub noise: f64,
}
impl Default for SftConfig {
    fn default() -> Self {
        SftConfig { demos_per_task: 86, steps: 600, batch: 256, noise: 0.1 }
    }
}

/// `[methods.ewc]`
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EwcConfig {
    /// Regularisation coefficient λ.
    pub lambda: f64,
    /// Samples for the diagonal Fisher estimate.
    pub fisher_samples: u32,
}
impl Default for EwcConfig {
    fn default() -> Self {
        EwcConfig { lambda: 1e6, fisher_samples: 65536 }
    }
}

/// `[methods.er]` and `[methods.der]`
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ReplayConfig {
    /// Replay loss weight λ_replay.
    pub weight: f64,
    /// Trajectories kept per task.
    pub trajectories: u32,
    /// Replay batch size (steps).
    pub batch: u32,
}
impl Default for ReplayConfig {
    fn default() -> Self {
        ReplayConfig { weight: 0.03, trajectories: 10, batch: 8192 }
    }
}

/// `[methods.slca]`
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SlcaConfig {
    /// Learning rate of the trunk.
    pub slow_lr: f64,
    /// Learning rate of the action head.
    pub fast_lr: f64,
}
impl Default for SlcaConfig {
    fn default() -> Self {
        SlcaConfig { slow_lr: 4e-6, fast_lr: 4e-5 }
    }
}

/// `[methods.retain]`
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RetainConfig {
    /// Merge coefficient λ.
    pub merge: f64,
}
impl Default for RetainConfig {
    fn default() -> Self {
        RetainConfig { merge: 0.5 }
    }
}
