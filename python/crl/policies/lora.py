"""LoRA for acting only: PEFT's LoRA forward on the base network's linears, without PEFT.

Actors never train; they load adapters the learner trained with PEFT and act with them.
Importing PEFT costs ~6 s of CPU per process (it pulls in transformers and torch._dynamo),
which is most of an actor's start. This module applies the same adapter the same way:

    y = W x + b + (lora_alpha / r) · B (A x)          (PEFT ``LoraLayer``, dropout 0, bias "none")

with the same parameter names, so PEFT's adapter state dict
(``get_peft_model_state_dict``: ``base_model.model.<path>.lora_A.weight`` …) and RETAIN's
base-weight deltas (``base_model.model.<path>.base_layer.weight``) load unchanged.
``python/tests/test_policy.py`` checks it against PEFT's forward with a trained adapter.
"""
from __future__ import annotations

import torch
from torch import nn


def targeted(name: str, targets: list[str]) -> bool:
    """PEFT's rule for a string ``target_modules``: the module's name is a target or ends
    with ``.target``."""
    return any(name == t or name.endswith("." + t) for t in targets)


class LoRALinear(nn.Module):
    """A linear layer with a LoRA update; ``base_layer``, ``lora_A``, ``lora_B`` as PEFT names them."""

    def __init__(self, base: nn.Linear, r: int, alpha: int):
        super().__init__()
        self.base_layer = base
        self.lora_A = nn.Linear(base.in_features, r, bias=False)
        self.lora_B = nn.Linear(r, base.out_features, bias=False)
        nn.init.zeros_(self.lora_B.weight)  # ΔW = 0 until an adapter is loaded
        self.scaling = alpha / r

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.base_layer(x) + self.lora_B(self.lora_A(x)) * self.scaling


class _Holder(nn.Module):
    """``base_model.model``: where PEFT keeps the wrapped network."""

    def __init__(self, net: nn.Module):
        super().__init__()
        self.model = net


class LoRAModel(nn.Module):
    """``net`` with every targeted ``nn.Linear`` replaced by a :class:`LoRALinear`; its
    parameter names are those of ``peft.get_peft_model(net, config)``."""

    def __init__(self, net: nn.Module, r: int, alpha: int, targets: list[str]):
        super().__init__()
        found = [n for n, m in net.named_modules() if targeted(n, targets) and isinstance(m, nn.Linear)]
        if not found:
            raise ValueError(f"policy.lora_targets = {targets}: no linear layer of the network "
                             "has one of these names")
        for name in found:
            parent_name, _, attr = name.rpartition(".")
            parent = net.get_submodule(parent_name) if parent_name else net
            setattr(parent, attr, LoRALinear(getattr(parent, attr), r, alpha))
        self.base_model = _Holder(net)
        self.r, self.alpha, self.targets = r, alpha, sorted(targets)

    def forward(self, *args, **kwargs):
        return self.base_model.model(*args, **kwargs)

    def adapter_state_dict(self) -> dict[str, torch.Tensor]:
        """The LoRA weights under PEFT's state-dict names."""
        return {k: v for k, v in self.state_dict().items() if ".lora_A." in k or ".lora_B." in k}

    def load_adapter_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        """Loads PEFT's adapter state dict; a key this model lacks, or one it has and the state
        does not, is an error."""
        mine = self.adapter_state_dict()
        unexpected = sorted(set(state) - set(mine))
        missing = sorted(set(mine) - set(state))
        if unexpected:
            raise ValueError(f"load_adapter_state: unexpected keys {unexpected[:5]}")
        if missing:
            raise ValueError(f"load_adapter_state: missing adapter keys {missing[:5]}")
        self.load_state_dict(state, strict=False)

    def config(self) -> dict:
        """The adapter_config.json fields an adapter is checked against."""
        return {"peft_type": "LORA", "r": self.r, "lora_alpha": self.alpha,
                "target_modules": self.targets, "lora_dropout": 0.0, "bias": "none"}
