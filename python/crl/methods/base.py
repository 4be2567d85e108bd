"""The no-op method: sequential fine-tuning (and the base class of the others), and the
behaviour-cloning term the demonstration-based methods share (on targets from
``policy.demo_targets``: tokens, a chunk's tokens or a chunk's actions, by head)."""
from __future__ import annotations

import numpy as np
import torch


def demo_nll(policy, obs: dict, targets) -> torch.Tensor:
    """Behaviour cloning of ``targets``: −mean log π(target | obs) over decisions and factors
    for a token target (the rollouts' distribution, temperature included), the head's own
    supervised loss (flow matching) for a continuous one."""
    t = np.asarray(targets)
    if t.dtype.kind == "f":
        return policy.bc_loss(obs, torch.as_tensor(t))
    return -policy.log_probs(obs, torch.as_tensor(t, dtype=torch.long)).mean()


class Method:
    """Sequential fine-tuning: each stage trains the current task, nothing else."""

    name = "seqft"

    def __init__(self, config: dict):
        self.config = config

    def param_groups(self, trainer):
        """The optimiser's parameter groups, or None for one group of the trainable parameters."""
        return None

    def begin_stage(self, trainer, stage: int, tasks: list[str]) -> None:
        """Called when a new stage starts training ``tasks``."""
        pass

    def end_stage(self, trainer, stage: int, out_dir: str) -> None:
        """Called when a stage ends, after its adapter is saved to ``out_dir``."""
        pass

    def observe(self, trainer, batch: dict) -> None:
        """Sees every update batch before the update."""
        pass

    def loss(self, trainer, mb: dict):
        """An extra loss term ``(tensor, {stat: float})`` on a minibatch, or None."""
        return None

    def adapter_meta(self, trainer) -> tuple[str, bytes]:
        """(adapter slot, base delta) published with each adapter version."""
        return "default", b""

    def state_dict(self) -> dict:
        """What a checkpoint keeps of the method."""
        return {}

    def load_state_dict(self, state: dict) -> None:
        """Takes back what :meth:`state_dict` returned."""
        pass
