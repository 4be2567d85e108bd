"""Policies without learning. The scripted *expert* lives in each env (``expert_action()``);
``RandomPolicy`` samples uniform tokens (a baseline and a stand-in for plumbing tests)."""
from __future__ import annotations

import json

import numpy as np

from .base import ACTION_DIM, N_BINS, tokens_to_actions


class RandomPolicy:
    """Uniform over the 256 bins of each of the 7 dims; greedy returns the middle bin."""

    n_bins = N_BINS

    def __init__(self, config: dict | None = None):
        self.config = config or {}

    def act(self, obs: dict, greedy: bool, seed: int | None = None):
        b = len(obs["instruction"])
        if greedy:
            tokens = np.full((b, ACTION_DIM), self.n_bins // 2, np.int64)
        else:
            tokens = np.random.default_rng(seed).integers(0, self.n_bins, (b, ACTION_DIM), dtype=np.int64)
        logp = np.full((b, ACTION_DIM), -np.log(self.n_bins), np.float32)
        return tokens, logp, tokens_to_actions(tokens, self.n_bins)

    def log_probs(self, obs: dict, tokens):
        import torch

        t = torch.as_tensor(np.asarray(tokens))
        return torch.full(t.shape, -float(np.log(self.n_bins)), dtype=torch.float32)

    def trainable_parameters(self) -> list:
        return []

    def adapter_state(self) -> tuple[bytes, str]:
        from safetensors.numpy import save

        return save({"_empty": np.zeros(1, np.float32)}), json.dumps({"policy": "random"})

    def load_adapter_state(self, safetensors: bytes, config_json: str) -> None:
        pass


def make_random(config: dict) -> RandomPolicy:
    return RandomPolicy(config)
