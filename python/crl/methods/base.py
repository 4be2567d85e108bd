"""The no-op method: sequential fine-tuning (and the base class of the others)."""
from __future__ import annotations


class Method:
    """Sequential fine-tuning: each stage trains the current task, nothing else."""

    name = "seqft"

    def __init__(self, config: dict):
        self.config = config

    def param_groups(self, trainer):
        return None

    def begin_stage(self, trainer, stage: int, tasks: list[str]) -> None:
        pass

    def end_stage(self, trainer, stage: int, out_dir: str) -> None:
        pass

    def observe(self, trainer, batch: dict) -> None:
        pass

    def loss(self, trainer, mb: dict):
        return None

    def adapter_meta(self, trainer) -> tuple[str, bytes]:
        return "default", b""

    def state_dict(self) -> dict:
        return {}

    def load_state_dict(self, state: dict) -> None:
        pass
