"""Continual-learning methods (paper, appendix "Evaluation Algorithms"), one module each.

A method hooks into :class:`crl.trainer.Trainer` at five points, all optional:

- ``param_groups(trainer)``: optimiser parameter groups (SLCA's layerwise learning rates);
- ``begin_stage(trainer, stage, tasks)`` / ``end_stage(trainer, stage, out_dir)``: task
  boundaries (EWC's Fisher, RETAIN's merge, DWE's new adapter, replay buffers);
- ``observe(trainer, batch)``: every update batch, before the update (what DER stores);
- ``loss(trainer, mb)``: an extra loss term on a minibatch, returning ``(tensor, {stat: float})``;
- ``adapter_meta(trainer)``: ``(slot, base_delta bytes)`` published with each adapter version;
- ``state_dict()`` / ``load_state_dict(d)``: what a checkpoint keeps.

``make(config)`` returns the method named by ``run.method``.
"""
from __future__ import annotations

from .base import Method


def make(config: dict) -> Method:
    name = config["run"]["method"]
    if name in ("seqft", "multitask"):
        # Sequential fine-tuning adds nothing; the multitask oracle differs only in the
        # coordinator's task stream (one stage over every training task).
        return Method(config)
    if name == "ewc":
        from .ewc import EWC

        return EWC(config)
    if name == "er":
        from .replay import ExpertReplay

        return ExpertReplay(config)
    if name == "der":
        from .replay import DarkExperienceReplay

        return DarkExperienceReplay(config)
    if name == "slca":
        from .slca import SLCA

        return SLCA(config)
    if name == "retain":
        from .retain import RETAIN

        return RETAIN(config)
    if name == "sft":
        from .sft import SFT

        return SFT(config)
    if name == "dwe":
        from .dwe import DWE

        return DWE(config)
    raise ValueError(f"unknown method {name!r}: seqft, multitask, ewc, er, der, dwe, slca, retain, sft")


__all__ = ["Method", "make"]
