"""RETAIN (Yadav et al., 2025): robust merging. After each task, the adapter's update is
merged into the base with a discount coefficient instead of being fully accepted, and a fresh
adapter starts the next task:

    W_base ← W_base + λ · ΔW,   ΔW = (α / r) · B A   (the LoRA delta),   λ = methods.retain.merge (0.5)

The sum of merged deltas travels with every adapter version (``base_delta``), so actors act
with the same merged base.
"""
from __future__ import annotations

import torch

from .base import Method


def lora_layers(model):
    """(name, module) of every PEFT LoRA layer with a "default" adapter."""
    for name, m in model.named_modules():
        if hasattr(m, "lora_A") and hasattr(m, "get_delta_weight") and "default" in getattr(m, "lora_A", {}):
            yield name, m


class RETAIN(Method):
    """Merges a discounted share of each task's LoRA delta into the base."""
    name = "retain"

    def __init__(self, config: dict):
        super().__init__(config)
        self.lam = float(config["methods"]["retain"]["merge"])
        self.merged: dict[str, torch.Tensor] = {}   # base weight name -> Σ λ ΔW

    def merge(self, trainer) -> None:
        """W_base += λ ΔW for every LoRA layer, then resets the adapter to ΔW = 0."""
        params = dict(trainer.policy.model.named_parameters())
        with torch.no_grad():
            for name, m in lora_layers(trainer.policy.model):
                key = f"{name}.base_layer.weight"
                delta = self.lam * m.get_delta_weight("default").detach()
                params[key].add_(delta)
                self.merged[key] = self.merged.get(key, torch.zeros_like(delta)) + delta
                m.reset_lora_parameters("default", True)

    def end_stage(self, trainer, stage: int, out_dir: str) -> None:
        """Merges the task's adapter into the base."""
        self.merge(trainer)

    def adapter_meta(self, trainer) -> tuple[str, bytes]:
        """The sum of merged deltas, which actors add to their base weights."""
        if not self.merged:
            return "default", b""
        from safetensors.torch import save

        return "default", save({k: v.contiguous() for k, v in self.merged.items()})

    def state_dict(self) -> dict:
        """The sum of merged deltas per base weight."""
        return {"merged": self.merged}

    def load_state_dict(self, state: dict) -> None:
        """Re-applies the merged deltas to a freshly loaded base."""
        self.merged = dict(state["merged"])

    def apply_merged(self, trainer) -> None:
        """Adds the merged deltas to the base weights of a freshly loaded policy."""
        params = dict(trainer.policy.model.named_parameters())
        with torch.no_grad():
            for k, v in self.merged.items():
                params[k].add_(v)
