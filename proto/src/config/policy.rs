//! `[policy]`: the base model, its LoRA adapter and its action head.

use serde::{Deserialize, Serialize};

/// `[policy]`
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PolicySection {
    /// Factory, `"package.module:function"`, called with the whole resolved config as a dict.
    pub entry: String,
    /// Base checkpoint; empty = the factory's default (built by `learner pretrain`).
    pub base: String,
    /// The base checkpoint's SHA-256, filled in by the coordinator once the base exists: a
    /// process on another machine that lacks the file fetches it from the coordinator by
    /// this hash (`crl/{run}/blob/{sha256}`). Empty: nothing to fetch.
    pub base_sha256: String,
    /// LoRA rank (paper: 32).
    pub lora_rank: u32,
    /// LoRA alpha.
    pub lora_alpha: u32,
    /// Module name patterns LoRA wraps; empty = the policy's default.
    pub lora_targets: Vec<String>,
    /// Ablation: train every weight instead of a LoRA adapter.
    pub full_finetune: bool,
    /// Behaviour-cloning steps of a base `learner pretrain` has to build; 0 = the suite's
    /// recipe (tabletop: 6000). Part of the base's name, so a shorter one never replaces it;
    /// a network whose full-recipe base the checkout ships uses that base.
    pub pretrain_steps: u32,
    /// torch device.
    pub device: String,
    /// Options for the factory (width, depth …); the factory rejects keys it does not know.
    pub options: toml::Table,
    /// The small VLA's action head: how a decision is sampled (the paper's three families).
    pub head: Head,
    /// H, actions per decision for the `chunked` and `flow` heads; 0 = the head's default.
    pub chunk: u32,
    /// The `flow` head's sampler.
    pub flow: FlowSection,
}

/// `policy.head`: one decision of the small VLA.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Head {
    /// 7 action tokens decoded in parallel, one env step per decision.
    #[default]
    Parallel,
    /// 7 action tokens decoded one after another, each conditioned on the previous (OpenVLA).
    Ar,
    /// A chunk of H future actions of 7 tokens each, decoded in parallel (OpenVLA-OFT).
    Chunked,
    /// A flow-matching chunk of H continuous actions, sampled by Flow-SDE (π0 with RLinf).
    Flow,
}

impl Head {
    /// The config's spelling.
    pub fn name(self) -> &'static str {
        match self {
            Head::Parallel => "parallel",
            Head::Ar => "ar",
            Head::Chunked => "chunked",
            Head::Flow => "flow",
        }
    }
}

/// `[policy.flow]`: the flow head's denoising (Flow-SDE for rollouts, the ODE for evaluation).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FlowSection {
    /// Denoising steps S (each a Gaussian transition of the sampled chain).
    pub steps: u32,
    /// Flow-SDE's noise level (RLinf `noise_level`): the transitions' standard deviation scale.
    pub noise_level: f64,
}

impl Default for FlowSection {
    fn default() -> Self {
        FlowSection { steps: 4, noise_level: 0.5 }
    }
}

impl Default for PolicySection {
    fn default() -> Self {
        PolicySection {
            entry: "crl.policies.vla:make".into(),
            base: String::new(),
            base_sha256: String::new(),
            lora_rank: 32,
            lora_alpha: 32,
            lora_targets: vec![],
            full_finetune: false,
            pretrain_steps: 0,
            device: "cpu".into(),
            options: toml::Table::new(),
            head: Head::Parallel,
            chunk: 0,
            flow: FlowSection::default(),
        }
    }
}
