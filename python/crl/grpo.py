"""The GRPO loss (paper, appendix "GRPO Training Formulation"), CleanRL-style, one screen.

    Â_i   = (R_i − μ_R) / (σ_R + eps)                      group-relative advantage of episode i
    ρ_t,d = exp(log π_θ(a_t,d | s_t, ℓ) − log π_old(a_t,d | s_t, ℓ))   token-level ratio
    L^clip_t,d = min(ρ Â, clip(ρ, 1 − ε_low, 1 + ε_high) Â)           ε_low 0.20, ε_high 0.28
    loss  = −E[L^clip] + β · KL(π_θ ‖ π_ref) − c_ent · H(π_θ)          β = c_ent = 0 by default

Averaging ("each episode counts equally"): the per-token objective is averaged over the 7
tokens of a step, then over the steps of an episode, then over episodes. A plain token mean
would weight an episode by its length; with early termination on success, failures (full
horizon, e.g. 40 steps) would then count ~6× more than successes (~7 steps) and the update
would mostly push down failure actions. With a minibatch that holds part of the
batch, each step keeps its full-batch weight w_t = 1 / (T_episode · N_episodes) and the
minibatch loss is the w-weighted mean over its steps, so that the minibatch losses are unbiased
pieces of the same full-batch objective.

σ_R is the population standard deviation (numpy's default, ddof=0) of the G returns.
"""
from __future__ import annotations

import numpy as np
import torch


def group_advantages(returns, eps: float = 1e-6) -> np.ndarray:
    """Â = (R − mean) / (std + eps) of one group's returns (float32). A group whose returns
    are all equal gets Â = 0 everywhere: it carries no learning signal (see
    :func:`zero_variance`); the Rust learner computes the same and counts such groups."""
    r = np.asarray(returns, np.float64)
    return ((r - r.mean()) / (r.std() + eps)).astype(np.float32)


def zero_variance(returns) -> bool:
    """True when a group's returns are all equal (all successes or all failures)."""
    r = np.asarray(returns, np.float64)
    return bool(r.size == 0 or np.all(r == r.flat[0]))


def episode_weights(episode) -> torch.Tensor:
    """w_t = 1 / (T_e · N_episodes) for each step t of episode e (sums to 1 over the batch)."""
    ep = torch.as_tensor(np.asarray(episode), dtype=torch.long)
    _, inverse, counts = torch.unique(ep, return_inverse=True, return_counts=True)
    return (1.0 / (counts[inverse].double() * counts.numel())).float()


def kl_k3(logp: torch.Tensor, logp_ref: torch.Tensor) -> torch.Tensor:
    """Per-token k3 estimator of KL(π_θ ‖ π_ref) from sampled tokens' log-probs:
    exp(d) − d − 1 with d = log π_ref − log π_θ (≥ 0, unbiased)."""
    d = logp_ref - logp
    return torch.exp(d) - d - 1.0


def step_mean(x: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """A per-token quantity [N, 7] averaged as the loss averages: tokens → steps (weights w_t)."""
    return (x.mean(1) * (weights / weights.sum())).sum()


def grpo_loss(logp: torch.Tensor, logp_old: torch.Tensor, adv: torch.Tensor, weights: torch.Tensor,
              clip_low: float = 0.20, clip_high: float = 0.28, kl_coef: float = 0.0,
              logp_ref: torch.Tensor | None = None, entropy: torch.Tensor | None = None,
              entropy_coef: float = 0.0) -> tuple[torch.Tensor, dict]:
    """logp, logp_old, logp_ref, entropy: [N, 7] (per token); adv, weights: [N] (per step).
    Returns (loss to minimise, stats tensors). ``logp_ref`` defaults to ``logp_old``."""
    w = weights / weights.sum()                                   # w-weighted mean over steps
    log_ratio = logp - logp_old
    ratio = torch.exp(log_ratio)                                  # ρ, token level
    a = adv[:, None]
    surrogate = torch.min(ratio * a, torch.clamp(ratio, 1.0 - clip_low, 1.0 + clip_high) * a)
    loss = -(surrogate.mean(1) * w).sum()                         # tokens → steps → episodes
    kl = None
    if kl_coef:
        kl = kl_k3(logp, logp_old if logp_ref is None else logp_ref)
        loss = loss + kl_coef * (kl.mean(1) * w).sum()
    if entropy_coef and entropy is not None:
        loss = loss - entropy_coef * (entropy.mean(1) * w).sum()
    with torch.no_grad():
        clipped = ((ratio < 1.0 - clip_low) | (ratio > 1.0 + clip_high)).float()
        stats = {"clip_frac": (clipped.mean(1) * w).sum(),
                 "approx_kl": (((ratio - 1.0) - log_ratio).mean(1) * w).sum(),  # CleanRL's k3
                 "ratio": (ratio.mean(1) * w).sum()}
        if entropy is not None:
            stats["entropy"] = (entropy.mean(1) * w).sum()
        if kl is not None:
            stats["kl_ref"] = (kl.mean(1) * w).sum()
    return loss, stats
