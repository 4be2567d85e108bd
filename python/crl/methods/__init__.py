"""Continual-learning methods (paper, appendix "Evaluation Algorithms"), one module each.

A method hooks into :class:`crl.trainer.Trainer` through the methods of
:class:`~crl.methods.base.Method`, each a no-op there, so a method overrides only what it needs:

- ``param_groups(trainer)``: optimiser parameter groups (SLCA's layerwise learning rates);
- ``begin_stage(trainer, stage, tasks)`` / ``end_stage(trainer, stage, out_dir)``: task
  boundaries (EWC's Fisher, RETAIN's merge, DWE's new adapter, replay buffers);
- ``observe(trainer, batch)``: every update batch, before the update (what DER stores);
- ``loss(trainer, mb)``: an extra loss term on a minibatch, returning ``(tensor, {stat: float})``;
- ``adapter_meta(trainer)``: ``(slot, base_delta bytes)`` published with each adapter version;
- ``state_dict()`` / ``load_state_dict(d)``: what a checkpoint keeps.

The trainer also calls these where a method defines them: ``adapter_state(trainer)`` and
``save_adapter(trainer, out_dir)`` (DWE's per-task adapters), ``restore(trainer)`` (DWE) and
``apply_merged(trainer)`` (RETAIN) after a checkpoint load; a method with ``rl = False`` (SFT)
replaces the GRPO update by ``steps_per_update`` steps of ``supervised_loss(trainer)``.

``make(config)`` returns the method named by ``run.method``.
"""
from __future__ import annotations

import importlib

from .base import Method


# run.method -> (module, class); seqft and multitask add nothing to the trainer (the multitask
# oracle differs only in the coordinator's task stream: one stage over every training task).
METHODS = {"seqft": (".base", "Method"), "multitask": (".base", "Method"),
           "ewc": (".ewc", "EWC"), "er": (".replay", "ExpertReplay"),
           "der": (".replay", "DarkExperienceReplay"), "dwe": (".dwe", "DWE"),
           "slca": (".slca", "SLCA"), "retain": (".retain", "RETAIN"), "sft": (".sft", "SFT")}


def make(config: dict) -> Method:
    """The method object named by ``run.method`` (its module imported on demand)."""
    name = config["run"]["method"]
    if name not in METHODS:
        raise ValueError(f"unknown method {name!r}: {', '.join(METHODS)}")
    module, cls = METHODS[name]
    return getattr(importlib.import_module(module, __name__), cls)(config)


__all__ = ["METHODS", "Method", "make"]
