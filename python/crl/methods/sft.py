"""The ablation "supervised fine-tuning instead of RL" (paper §5, Table 3; appendix
"Ablation setup", Table "Ablation setup for libero-spatial benchmark").

Each task is learned by behaviour cloning on expert demonstrations of that task instead of
GRPO on rollouts, with the same base model, adapter and input representation:

    L_SFT = − E_{(s, a) ∈ D_k} [ Σ_d log π_θ(a_d | s, ℓ_k) ] / 7        D_k: demos of task k

The paper: 432 demonstrations and 600 training steps of batch 256 (libero-spatial, 5 tasks);
here ``methods.sft.demos_per_task`` (default 86 ≈ 432 / 5), ``steps`` per task (600) and
``batch`` (256). The paper's appendix contrasts the two gradients: SFT raises the log-prob
of dataset actions however unlikely they were under π_0, RL reweights what π_0 samples.

The stage loop is the one RL runs, so the comparison is like for like: actors still roll out the
current policy (the learner's training-success curve) and each of the stage's
``episodes_per_task / (group_size · groups_per_update)`` rounds runs
``ceil(steps / rounds)`` behaviour-cloning steps in place of the GRPO update. The rollouts'
own rewards are not used. Demonstrations come from the suite's scripted experts (tasks
without one raise :class:`crl.envs.NoExpertError`), with the executed actions perturbed by
``noise`` as in pretraining, so they cover states near the expert's path.
"""
from __future__ import annotations

import math

import numpy as np
import torch

from ..policies.base import obs_rows
from ..rollout import collect_demos
from .base import Method, demo_nll


class SFT(Method):
    """The SFT ablation: behaviour cloning on demonstrations in place of the GRPO update."""
    name = "sft"
    rl = False   # Trainer.update runs `_supervised_update` (this `supervised_loss`) instead of GRPO

    def __init__(self, config: dict):
        super().__init__(config)
        c = config["methods"]["sft"]
        self.demos_per_task = int(c["demos_per_task"])
        self.steps = int(c["steps"])
        self.batch = int(c["batch"])
        self.noise = float(c["noise"])
        self.data: dict | None = None
        self.steps_per_update = 1
        self.rng = np.random.default_rng(config["run"]["seed"])

    def begin_stage(self, trainer, stage: int, tasks: list[str]) -> None:
        """Collects the stage's demonstrations and sets the steps per update."""
        self._collect(stage, tasks)

    def _collect(self, stage: int, tasks: list[str]) -> None:
        # As in pretraining, demonstrations start from initial states 0, 1, ... (mod the suite's
        # 50); the seed, offset per stage, draws the noise on the executed actions.
        self.data = collect_demos(self.config, list(tasks), self.demos_per_task, self.noise,
                                  int(self.config["run"]["seed"]) + 1000 * (stage + 1), progress=lambda *_: None)
        g, s = self.config["grpo"], self.config["stage"]
        rounds = max(1, (int(s["episodes_per_task"]) * len(tasks)) // (int(g["group_size"]) * int(g["groups_per_update"])))
        self.steps_per_update = max(1, math.ceil(self.steps / rounds))

    def supervised_loss(self, trainer) -> tuple[torch.Tensor, dict]:
        """L_SFT on one minibatch of ``batch`` demonstration steps of the current task."""
        if self.data is None:          # resumed from a checkpoint mid-stage
            self._collect(trainer.stage, trainer.tasks)
        if len(self.data["tokens"]) == 0:
            raise RuntimeError(f"sft: no successful demonstrations of {trainer.tasks}; "
                               "lower methods.sft.noise or check the suite's scripted expert")
        n = len(self.data["tokens"])
        idx = self.rng.choice(n, size=min(self.batch, n), replace=False)
        if "targets" not in self.data:
            self.data["targets"] = trainer.policy.demo_targets(self.data)
        obs = obs_rows(self.data, idx)
        nll = demo_nll(trainer.policy, obs, self.data["targets"][idx])   # mean over steps and factors
        return nll, {"sft_nll": float(nll.detach())}

    def state_dict(self) -> dict:
        """The steps per update (the demonstrations are collected again on resume)."""
        return {"steps_per_update": self.steps_per_update}

    def load_state_dict(self, state: dict) -> None:
        """Takes back the steps per update."""
        self.steps_per_update = int(state["steps_per_update"])
