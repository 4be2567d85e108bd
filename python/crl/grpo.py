"""The GRPO loss (paper, appendix "GRPO Training Formulation"), CleanRL-style, one screen.

    Â_i   = (R_i − μ_R) / (σ_R + eps)                      group-relative advantage of episode i
    ρ_t,l = exp(log π_θ(a_t,l | s_t, ℓ) − log π_old(a_t,l | s_t, ℓ))   factor-level ratio
    L^clip_t,l = min(ρ Â, clip(ρ, 1 − ε_low, 1 + ε_high) Â)           ε_low 0.20, ε_high 0.28
    loss  = −E[L^clip] + β · KL(π_θ ‖ π_ref) − c_ent · H(π_θ)          β = c_ent = 0 by default

t is a decision and l one of its L log-probability factors: a token (L = 7), a token of a
chunk of H actions (L = 7H) or, for the flow head, a denoising transition of Flow-SDE (L = S,
the appendix's formulation for π0: each transition a Gaussian whose log-density is the
factor). The loss has the same shape for every head.

Averaging (``grpo.loss_agg``). ``episode_mean`` (default, "each episode counts equally"): the
per-factor objective is averaged over the L factors of a decision, then over the decisions of
an episode, then over episodes. A plain token mean would weight an episode by its length; with
early termination on success, failures (full horizon, e.g. 40 steps) would then count ~6×
more than successes (~7 steps) and the update would mostly push down failure actions.
``token_mean`` (RLinf's default) is that plain mean: every decision (so every token) of the
batch weighs the same. With a minibatch that holds part of the batch, each decision keeps its
full-batch weight w_t (1 / (T_episode · N_episodes), or 1 / N_decisions) and the minibatch
loss is the w-weighted mean over its decisions, so that the minibatch losses are unbiased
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


def decision_weights(episode, loss_agg: str = "episode_mean") -> torch.Tensor:
    """w_t of ``grpo.loss_agg`` for each decision (sums to 1 over the batch)."""
    if loss_agg == "episode_mean":
        return episode_weights(episode)
    if loss_agg == "token_mean":
        n = len(episode)
        return torch.full((n,), 1.0 / max(n, 1))
    raise ValueError(f"grpo.loss_agg = {loss_agg!r}: expected episode_mean or token_mean")


def kl_k3(logp: torch.Tensor, logp_ref: torch.Tensor) -> torch.Tensor:
    """Per-token k3 estimator of KL(π_θ ‖ π_ref) from sampled tokens' log-probs:
    exp(d) − d − 1 with d = log π_ref − log π_θ (≥ 0, unbiased)."""
    d = logp_ref - logp
    return torch.exp(d) - d - 1.0


def step_mean(x: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """A per-factor quantity [N, L] averaged as the loss averages: factors → decisions (w_t)."""
    return (x.mean(1) * (weights / weights.sum())).sum()


def grpo_loss(logp: torch.Tensor, logp_old: torch.Tensor, adv: torch.Tensor, weights: torch.Tensor,
              clip_low: float = 0.20, clip_high: float = 0.28, kl_coef: float = 0.0,
              logp_ref: torch.Tensor | None = None, entropy: torch.Tensor | None = None,
              entropy_coef: float = 0.0) -> tuple[torch.Tensor, dict]:
    """logp, logp_old, logp_ref, entropy: [N, L] (per factor); adv, weights: [N] (per decision).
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
