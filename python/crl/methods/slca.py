"""SLCA (Zhang et al., 2023): slow learner with classifier alignment — layerwise learning
rates: a slow rate for the VLA trunk, a fast one for the action head (paper defaults
4e-6 / 4e-5, ``methods.slca.slow_lr`` / ``fast_lr``). A parameter belongs to the head when its
name has a ``head`` component."""
from __future__ import annotations

from .base import Method


def is_head(name: str) -> bool:
    """Whether parameter ``name`` belongs to the action head (fast learning rate)."""
    return "head" in name.split(".")


class SLCA(Method):
    """Layerwise learning rates: slow for the trunk, fast for the head."""
    name = "slca"

    def param_groups(self, trainer):
        """Two AdamW groups: the trunk at ``slow_lr``, the head at ``fast_lr``."""
        c = self.config["methods"]["slca"]
        params = trainer.policy.trainable_parameters()
        head = [p for n, p in params if is_head(n)]
        trunk = [p for n, p in params if not is_head(n)]
        return [{"params": trunk, "lr": float(c["slow_lr"]), "name": "trunk"},
                {"params": head, "lr": float(c["fast_lr"]), "name": "head"}]
