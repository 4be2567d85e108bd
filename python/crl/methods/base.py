"""The no-op method: sequential fine-tuning (and the base class of the others)."""
from __future__ import annotations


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
