"""The policy protocol: what the actors and the learner need from a policy.

A batch of observations is a dict of stacked arrays::

    {"rgb": uint8 [B, H, W, 3], "proprio": float32 [B, P], "instruction": list[str] of length B}

Actions are OpenVLA-style tokens: each of the 7 action dimensions is discretised into
``n_bins`` (256) uniform bins over [-1, 1]; token k decodes to the bin centre.

One decision covers ``policy.chunk`` = H env steps. What a policy returns, by action head
(``policy.head``, :mod:`crl.policies.vla_net`)::

    policy.act(obs, greedy, seed) -> (sample, logp, actions)
      sample   int64 [B, 7] (parallel, ar), int64 [B, H, 7] (chunked),
               float32 [B, S+1, H, 7] (flow: the whole denoising chain x_0..x_S)
      logp     float32 [B, L]: one factor per token (L = 7), per chunk token (L = H·7) or
               per denoising transition (L = S); greedy: the greedy tokens' log-probs for
               token heads, zeros for flow
      actions  float32 [B, H, 7] in [-1, 1]: executed one env step after another
               (H = 1 for parallel and ar)
    policy.log_probs(obs, sample)          -> torch [B, L] with gradients: the behaviour
                                              log-probs of the same sample, recomputed
    policy.log_probs_entropy(obs, sample)  -> ([B, L], [B, L]) (flow: the Gaussian
                                              transitions' entropy, closed form)
    policy.reference_log_probs(obs, sample) -> [B, L], the adapter disabled
    policy.demo_targets(demos)             -> the head's supervised target per demo step
    policy.bc_loss(obs, targets)           -> torch scalar with gradients

``demos`` (:func:`crl.rollout.collect_demos`, :func:`crl.demos.load`) has "tokens" int64
[N, 7], the expert's action tokens per env step with an episode's steps contiguous and in
order, and "episode" int64 [N]; :func:`demo_chunks` cuts them into chunks.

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


def as_chunks(actions) -> np.ndarray:
    """Actions as chunks, float32 [B, H, 7]: a policy that returns one action per decision
    ([B, 7]) acts one env step at a time (H = 1)."""
    a = np.asarray(actions, np.float32)
    return np.ascontiguousarray(a[:, None] if a.ndim == 2 else a)


def demo_chunks(tokens: np.ndarray, episode: np.ndarray, chunk: int) -> np.ndarray:
    """tokens [N, 7] → [N, chunk, 7]: row t holds steps t..t+chunk-1 of t's episode (a run of
    equal ``episode`` values), its last step repeated past the episode's end."""
    tokens, episode = np.asarray(tokens), np.asarray(episode)
    if len(tokens) == 0:
        return tokens.reshape(0, chunk, *tokens.shape[1:])
    new_run = episode[1:] != episode[:-1]
    run = np.concatenate([[0], np.cumsum(new_run)])                  # run index of each step
    last = np.append(np.flatnonzero(new_run), len(tokens) - 1)       # each run's last step
    idx = np.minimum(np.arange(len(tokens))[:, None] + np.arange(chunk)[None], last[run][:, None])
    return tokens[idx]


def decision_seed(episode_seed: int, decision: int) -> int:
    """The sampling seed of an episode's decision ``decision`` (0-based): its own stream,
    whatever episodes share the policy call (the actor's ``Live::sampling_seed`` in
    actor/src/episodes.rs is the same, modulo 2^64)."""
    return int(episode_seed) * 1_000_003 + int(decision)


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
    """A (possibly LoRA-adapted) policy: what the actors and the learner call (shapes in the
    module's docstring)."""

    n_bins: int
    chunk: int   # H, env steps per decision

    def act(self, obs: dict, greedy: bool, seed=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(sample [B, ...], behaviour log-probs float32 [B, L], actions float32 [B, H, 7]);
        ``seed``: a sequence of one sampling seed per row (what actors pass: row b's sample
        must depend on its own seed and observation alone), one int, or None."""

    def log_probs(self, obs: dict, sample):
        """torch float32 [B, L]: the behaviour log-probs of ``sample`` with gradients, for the learner."""

    def log_probs_entropy(self, obs: dict, sample):
        """(log-probs [B, L], entropy [B, L]) with gradients."""

    def reference_log_probs(self, obs: dict, sample):
        """log-probs [B, L] under the base (adapter disabled), or None without an adapter."""

    def demo_targets(self, demos: dict) -> np.ndarray:
        """The supervised target of each demo step ("tokens" [N, 7], "episode" [N])."""

    def bc_loss(self, obs: dict, targets):
        """torch scalar with gradients: the behaviour-cloning loss on rows of demo_targets."""

    def trainable_parameters(self) -> list:
        """(name, torch.nn.Parameter) pairs the optimiser updates."""

    def adapter_state(self) -> tuple[bytes, str]:
        """(adapter_model.safetensors bytes, adapter_config.json text) of the trainable part."""

    def load_adapter_state(self, safetensors: bytes, config_json: str) -> None:
        """Loads weights produced by :meth:`adapter_state` (actors hot-swap with this)."""
