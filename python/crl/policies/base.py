"""The policy protocol: what the actors and the learner need from a policy.

A batch of observations is a dict of stacked arrays::

    {"rgb": uint8 [B, H, W, 3], "proprio": float32 [B, P], "instruction": list[str] of length B}

Actions are OpenVLA-style tokens: each of the 7 action dimensions is discretised into
``n_bins`` (256) uniform bins over [-1, 1]; token k decodes to the bin centre.

:func:`stack_obs`, :func:`batch_obs` and :func:`obs_rows` build such a batch from single
observations, from an update batch's columns, and from chosen rows of either.
"""
from __future__ import annotations

from typing import Protocol

import numpy as np

ACTION_DIM = 7
N_BINS = 256


def tokens_to_actions(tokens: np.ndarray, n_bins: int = N_BINS) -> np.ndarray:
    """Bin centres in [-1, 1] of integer tokens in [0, n_bins)."""
    return ((np.asarray(tokens, np.float32) + 0.5) / n_bins * 2.0 - 1.0).astype(np.float32)


def actions_to_tokens(actions: np.ndarray, n_bins: int = N_BINS) -> np.ndarray:
    """The bin of each action value (clipped to [-1, 1])."""
    a = np.clip(np.asarray(actions, np.float32), -1.0, 1.0)
    return np.minimum(((a + 1.0) / 2.0 * n_bins).astype(np.int64), n_bins - 1)


def stack_obs(observations: list[dict]) -> dict:
    """The batch of single observations (as an env returns them), for one ``policy.act``."""
    return {"rgb": np.stack([o["rgb"] for o in observations]),
            "proprio": np.stack([o["proprio"] for o in observations]).astype(np.float32),
            "instruction": [o["instruction"] for o in observations]}


def batch_obs(batch: dict) -> dict:
    """The observation columns of an update batch (lists or arrays) as a batch of arrays."""
    return {"rgb": np.asarray(batch["rgb"]), "proprio": np.asarray(batch["proprio"], np.float32),
            "instruction": list(batch["instruction"])}


def obs_rows(obs: dict, idx) -> dict:
    """Rows ``idx`` (an index array, a list of ints or a slice) of an observation batch."""
    texts = obs["instruction"]
    return {"rgb": obs["rgb"][idx], "proprio": obs["proprio"][idx],
            "instruction": texts[idx] if isinstance(idx, slice) else [texts[i] for i in idx]}


class Policy(Protocol):
    """A (possibly LoRA-adapted) token policy."""

    n_bins: int

    def act(self, obs: dict, greedy: bool, seed: int | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(tokens int64 [B, 7], behaviour log-probs float32 [B, 7], actions float32 [B, 7])."""

    def log_probs(self, obs: dict, tokens):
        """torch float32 [B, 7]: log π(token | obs) with gradients, for the learner."""

    def trainable_parameters(self) -> list:
        """(name, torch.nn.Parameter) pairs the optimiser updates."""

    def adapter_state(self) -> tuple[bytes, str]:
        """(adapter_model.safetensors bytes, adapter_config.json text) of the trainable part."""

    def load_adapter_state(self, safetensors: bytes, config_json: str) -> None:
        """Loads weights produced by :meth:`adapter_state` (actors hot-swap with this)."""
