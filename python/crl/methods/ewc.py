"""Elastic weight consolidation (Kirkpatrick et al., 2017), regularisation-based.

At the end of each task, the diagonal empirical Fisher of the trainable parameters is
estimated on that task's own experience,

    F_i = E_{(s,a) ~ task}[ (∂ log π_θ(a | s, ℓ) / ∂θ_i)² ],   log π summed over the 7 tokens,

and while later tasks train, a quadratic penalty keeps each parameter near its value θ*_i at
the last task boundary, in proportion to its importance:

    L_EWC = (λ / 2) Σ_i F_i (θ_i − θ*_i)²       λ = methods.ewc.lambda (paper: 1e6)

Fishers of successive tasks add up ("online" EWC with one anchor). The estimate uses up to
``fisher_samples`` steps (paper: 65536) of the task's most recent update batches, one
gradient per step.
"""
from __future__ import annotations

import numpy as np
import torch

from ..policies.base import batch_obs, obs_rows
from .base import Method
from .fisher import squared_grads


class EWC(Method):
    """A Fisher-weighted quadratic pull towards the weights of the last task boundary."""
    name = "ewc"

    def __init__(self, config: dict):
        super().__init__(config)
        c = config["methods"]["ewc"]
        self.lam = float(c["lambda"])
        self.samples = int(c["fisher_samples"])
        self.fisher: dict[str, torch.Tensor] = {}
        self.anchor: dict[str, torch.Tensor] = {}
        self._recent: list[dict] = []   # this task's experience: obs and tokens, newest last
        self._kept = 0

    def observe(self, trainer, batch: dict) -> None:
        """Keeps the task's most recent ``fisher_samples`` steps for the Fisher estimate."""
        n = len(batch["advantages"])
        self._recent.append({**batch_obs(batch), "tokens": np.asarray(batch["tokens"])})
        self._kept += n
        while self._recent and self._kept - len(self._recent[0]["tokens"]) >= self.samples:
            self._kept -= len(self._recent.pop(0)["tokens"])

    def estimate_fisher(self, trainer) -> dict[str, torch.Tensor]:
        """The diagonal empirical Fisher on the kept steps: every step's gradient from one
        backward pass per chunk of steps (:mod:`crl.methods.fisher`), or one pass per step
        where a trainable parameter is not a linear layer's."""
        params = dict(trainer.policy.trainable_parameters())
        steps = [(b, i) for b in self._recent for i in range(len(b["tokens"]))][-self.samples:]
        if not steps:
            return {k: torch.zeros_like(p) for k, p in params.items()}
        n = len(steps)  # the kept batches' last n steps, in one batch
        obs = {"rgb": np.concatenate([b["rgb"] for b in self._recent])[-n:],
               "proprio": np.concatenate([b["proprio"] for b in self._recent])[-n:],
               "instruction": [t for b in self._recent for t in b["instruction"]][-n:]}
        tokens = np.concatenate([b["tokens"] for b in self._recent])[-n:]
        f = squared_grads(trainer.policy.model, params, n,
                          lambda rows: trainer.policy.log_probs(obs_rows(obs, rows), tokens[rows]).sum())
        if f is not None:
            return {k: v / n for k, v in f.items()}
        return self.estimate_fisher_per_step(trainer, params, steps)

    @staticmethod
    def estimate_fisher_per_step(trainer, params: dict, steps: list) -> dict[str, torch.Tensor]:
        """The same, one backward pass per step (``steps``: at least one)."""
        f = {k: torch.zeros_like(p) for k, p in params.items()}
        for b, i in steps:
            logp = trainer.policy.log_probs(obs_rows(b, slice(i, i + 1)), b["tokens"][i:i + 1]).sum()
            grads = torch.autograd.grad(logp, list(params.values()), allow_unused=True)
            for (k, _), g in zip(params.items(), grads):
                if g is not None:
                    f[k] += g.detach() ** 2
        return {k: v / len(steps) for k, v in f.items()}

    def end_stage(self, trainer, stage: int, out_dir: str) -> None:
        """Adds the task's Fisher and moves the anchor to the current weights."""
        new = self.estimate_fisher(trainer)
        for k, v in new.items():
            self.fisher[k] = self.fisher.get(k, torch.zeros_like(v)) + v
        self.anchor = {k: p.detach().clone() for k, p in trainer.policy.trainable_parameters()}
        self._recent, self._kept = [], 0

    def penalty(self, trainer) -> torch.Tensor:
        """(λ / 2) Σ F (θ − θ*)² over the trainable parameters."""
        total = torch.zeros(())
        for k, p in trainer.policy.trainable_parameters():
            if k in self.fisher:
                total = total + (self.fisher[k] * (p - self.anchor[k]) ** 2).sum()
        return 0.5 * self.lam * total

    def loss(self, trainer, mb: dict):
        """The penalty, once a first task has set a Fisher and an anchor."""
        if not self.fisher:
            return None
        pen = self.penalty(trainer)
        return pen, {"ewc_penalty": float(pen.detach())}

    def state_dict(self) -> dict:
        """The summed Fisher and the anchor."""
        return {"fisher": self.fisher, "anchor": self.anchor}

    def load_state_dict(self, state: dict) -> None:
        """Takes back the Fisher and the anchor of a checkpoint."""
        self.fisher = dict(state["fisher"])
        self.anchor = dict(state["anchor"])
