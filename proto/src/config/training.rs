//! `[grpo]` and `[stage]`: the GRPO update (the paper's shared hyperparameters) and each stage's budgets.

use serde::{Deserialize, Serialize};

/// `[grpo]`: the paper's Table "Hyperparameters for RL post-training".
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GrpoSection {
    /// G: rollouts per group, all from one initial state.
    pub group_size: u32,
    /// Groups per policy update.
    pub groups_per_update: u32,
    /// ε_low of the asymmetric clip.
    pub clip_low: f64,
    /// ε_high of the asymmetric clip.
    pub clip_high: f64,
    /// AdamW learning rate.
    pub lr: f64,
    /// AdamW β1, β2.
    pub betas: [f64; 2],
    /// AdamW ε.
    pub eps: f64,
    /// Weight decay.
    pub weight_decay: f64,
    /// Gradient clip norm.
    pub grad_clip: f64,
    /// Passes over each batch.
    pub epochs: u32,
    /// Decisions per minibatch (one optimiser step each); 0 = the whole batch.
    pub minibatch: u32,
    /// Optimiser steps per pass instead: the batch cut into this many equal minibatches (the
    /// paper's code takes 8 steps of 8192 decisions from each 1024-episode batch); 0 = by
    /// `minibatch`. Set one of the two.
    pub minibatches: u32,
    /// Decisions per forward/backward pass, their gradients accumulated over the minibatch
    /// (memory, not maths: the same update); 0 = the whole minibatch.
    pub micro_batch: u32,
    /// How the loss averages: each episode equally (`episode_mean`) or each token (RLinf's
    /// `token_mean`).
    pub loss_agg: LossAgg,
    /// KL coefficient β.
    pub kl: f64,
    /// Entropy bonus.
    pub entropy: f64,
    /// Sampling temperature of rollouts.
    pub temperature: f64,
    /// How many versions behind the learner a trajectory may be (0 = strictly on-policy).
    pub max_policy_lag: u64,
}

impl Default for GrpoSection {
    fn default() -> Self {
        GrpoSection {
            group_size: 8,
            groups_per_update: 8,
            clip_low: 0.20,
            clip_high: 0.28,
            lr: 2e-5,
            betas: [0.9, 0.999],
            eps: 1e-5,
            weight_decay: 0.0,
            grad_clip: 1.0,
            epochs: 1,
            minibatch: 0,
            minibatches: 0,
            micro_batch: 0,
            loss_agg: LossAgg::EpisodeMean,
            kl: 0.0,
            entropy: 0.0,
            temperature: 1.0,
            max_policy_lag: 0,
        }
    }
}

/// `grpo.loss_agg`: the weight of each decision in the GRPO loss.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum LossAgg {
    /// Tokens → decisions → episodes: every episode counts the same whatever its length.
    #[default]
    EpisodeMean,
    /// Every token of the batch counts the same (long episodes weigh more).
    TokenMean,
}

/// `[stage]`
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct StageSection {
    /// Training episodes per task (paper, LIBERO: 10240).
    pub episodes_per_task: u32,
    /// Extra episodes for named tasks (the paper's gap-closing experiment).
    pub extra_episodes: toml::Table,
    /// Initial states evaluated per task (a fixed subset, the same at every evaluation); 0 = all.
    pub eval_init_states: u32,
    /// Initial states GRPO groups draw from; 0 = all of the task's.
    pub train_init_states: u32,
    /// Episodes per evaluation work item.
    pub eval_chunk: u32,
}

impl Default for StageSection {
    fn default() -> Self {
        StageSection {
            episodes_per_task: 10240,
            extra_episodes: toml::Table::new(),
            eval_init_states: 0,
            train_init_states: 0,
            eval_chunk: 8,
        }
    }
}
