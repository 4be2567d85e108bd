"""Baselines for the benchmarks: the plain PyTorch loop a researcher would write.

``plain_grpo_update(config, batch, repeats)`` runs the same GRPO update as
:class:`crl.trainer.Trainer` (same policy and base weights, same loss, AdamW, gradient clip,
epochs and minibatches) written directly in torch, and returns samples (steps) per second.
``crl-bench update`` times the Rust learner's own path on the same batch and reports
the ratio.
"""
from __future__ import annotations

import time

import numpy as np
import torch

from . import envs, grpo
from .policies import load_policy
from .policies.base import obs_rows
from .trainer import batch_tensors


def plain_grpo_update(config: dict, batch: dict, repeats: int) -> float:
    """Samples per second of the GRPO update written as a plain torch loop (the baseline)."""
    g = config["grpo"]
    policy = load_policy(config)
    params = [p for _, p in policy.trainable_parameters()]
    opt = torch.optim.AdamW(params, lr=g["lr"], betas=tuple(g["betas"]), eps=g["eps"], weight_decay=g["weight_decay"])
    obs, tokens, logp_old, adv, w = batch_tensors(batch)
    n = len(adv)
    mb = int(g["minibatch"]) or n
    rng = np.random.default_rng(0)
    t0 = time.perf_counter()
    for _ in range(repeats):
        for _epoch in range(max(1, int(g["epochs"]))):
            order = rng.permutation(n) if mb < n else np.arange(n)
            for s in range(0, n, mb):
                idx = order[s:s + mb]
                sub = obs_rows(obs, idx)
                it = torch.as_tensor(idx)
                logp = policy.log_probs(sub, tokens[it])
                loss, _ = grpo.grpo_loss(logp, logp_old[it], adv[it], w[it], g["clip_low"], g["clip_high"])
                opt.zero_grad(set_to_none=True)
                loss.backward()
                torch.nn.utils.clip_grad_norm_(params, g["grad_clip"])
                opt.step()
    return n * repeats / (time.perf_counter() - t0)


def proprio_dim(config: dict) -> int:
    """The suite's proprioception size (from one real reset of its first training task)."""
    s = envs.get_suite(config["suite"]["name"])
    task = (config["suite"].get("train") or s.train)[0]
    env = envs.make(s.name, task, image_size=config["suite"]["image_size"])
    try:
        return int(np.asarray(env.reset(0, 0)["proprio"]).shape[0])
    finally:
        env.close()
