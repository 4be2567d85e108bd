"""The default policy: the small VLA network of :mod:`crl.policies.vla_net` with PEFT LoRA
adapters, behind the :class:`~crl.policies.base.Policy` protocol.

The policy distribution is **softmax(logits / temperature)** everywhere (sampling in
:meth:`VLAPolicy.act`, behaviour log-probs, and the learner's :meth:`VLAPolicy.log_probs`), so
that the ratio π/π_old is exactly 1 for identical weights whatever ``grpo.temperature`` is.
Greedy takes the argmax (temperature does not change it) and reports the log-prob of that
token under the same distribution.

LoRA: ``peft.get_peft_model`` with ``policy.lora_rank`` / ``lora_alpha`` on
``policy.lora_targets`` (default: the trunk's linear layers and the head). With
``policy.full_finetune`` every weight trains and the "adapter" is the whole state dict.
An actor builds the policy with ``acting_only=True``: the same LoRA forward and parameter
names from :mod:`crl.policies.lora`, without importing PEFT.

The network and checkpoint names are re-exported here (``from crl.policies.vla import
VLANet, base_path``), the module that ``policy.entry = "crl.policies.vla:make"`` names.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from .base import tokens_to_actions
from .checkpoint import DEFAULT_OPTIONS, base_path, check_options, default_base_path, save_base
from .vla_net import MAX_WORDS, VLANet, encode_instruction, encode_obs, load_base_net

DEFAULT_TARGETS = ["qkv", "proj", "fc1", "fc2", "head"]


def _json_default(o):
    if isinstance(o, (set, frozenset)):
        return sorted(o)
    if hasattr(o, "value"):  # enums (TaskType, ...)
        return o.value
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


class VLAPolicy:
    """The :class:`~crl.policies.base.Policy` of a (LoRA-adapted) :class:`VLANet`."""

    def __init__(self, config: dict, net: VLANet | None = None, acting_only: bool = False):
        pol = config["policy"]
        self.options = check_options(pol.get("options"))
        self.device = torch.device(pol.get("device") or "cpu")
        self.temperature = float(config.get("grpo", {}).get("temperature", 1.0) or 1.0)
        if self.temperature <= 0:
            raise ValueError(f"grpo.temperature = {self.temperature}: must be positive")
        self.base_path = base_path(config)
        if net is None:
            net = load_base_net(self.base_path, self.options)
        self.n_bins = net.n_bins
        self.arch = dict(net.arch)
        self.full_finetune = bool(pol.get("full_finetune", False))
        self.peft_config = None
        if self.full_finetune:
            self.model = net
        else:
            names = {n.rsplit(".", 1)[-1] for n, _ in net.named_modules()}
            targets = list(pol.get("lora_targets") or [t for t in DEFAULT_TARGETS if t in names])
            rank, alpha = int(pol.get("lora_rank", 32)), int(pol.get("lora_alpha", 32))
            if acting_only:
                from .lora import LoRAModel

                self.model = LoRAModel(net, rank, alpha, targets)
            else:
                from peft import LoraConfig, get_peft_model

                self.peft_config = LoraConfig(r=rank, lora_alpha=alpha, target_modules=targets,
                                              lora_dropout=0.0, bias="none")
                self.model = get_peft_model(net, self.peft_config)
            self.lora_rank, self.lora_targets = rank, sorted(targets)
        self.model.to(self.device)
        self.model.eval()  # no dropout/batch-norm anywhere: train and eval forward are identical

    # -- forward
    def dist_log_probs(self, obs: dict) -> torch.Tensor:
        """log softmax(logits / temperature): [B, 7, n_bins], with gradients."""
        logits = self.model(*encode_obs(obs, self.device))
        return torch.log_softmax(logits.float() / self.temperature, dim=-1)

    def act(self, obs: dict, greedy: bool, seed: int | None = None):
        """(tokens, behaviour log-probs, actions) for a batch: sampled (seeded) or greedy."""
        with torch.no_grad():
            logp_all = self.dist_log_probs(obs)
            if greedy:
                tokens = logp_all.argmax(-1)
            else:
                gen = None
                if seed is not None:
                    gen = torch.Generator(device=logp_all.device)
                    gen.manual_seed(int(seed) % (2**63))
                probs = logp_all.exp().view(-1, self.n_bins)
                tokens = torch.multinomial(probs, 1, generator=gen).view(logp_all.shape[:2])
            logp = logp_all.gather(-1, tokens[..., None])[..., 0]
        tokens = tokens.cpu().numpy().astype(np.int64)
        return tokens, logp.cpu().numpy().astype(np.float32), tokens_to_actions(tokens, self.n_bins)

    def log_probs(self, obs: dict, tokens) -> torch.Tensor:
        """log π(token|obs) [B,7] with gradients: what the GRPO loss differentiates."""
        return self.log_probs_entropy(obs, tokens)[0]

    def log_probs_entropy(self, obs: dict, tokens) -> tuple[torch.Tensor, torch.Tensor]:
        """(log π(token|obs) [B,7], entropy of π(·|obs) [B,7]), with gradients."""
        logp_all = self.dist_log_probs(obs)
        t = torch.as_tensor(np.asarray(tokens), dtype=torch.long, device=logp_all.device)
        logp = logp_all.gather(-1, t[..., None])[..., 0]
        ent = -(logp_all.exp() * logp_all).sum(-1)
        return logp, ent

    def reference_log_probs(self, obs: dict, tokens) -> torch.Tensor | None:
        """log π_base(token|obs) with the adapter disabled (for a KL term); None without LoRA."""
        if self.full_finetune:
            return None
        if self.peft_config is None:
            raise RuntimeError("reference_log_probs needs the PEFT model: this policy was built acting_only")
        with torch.no_grad(), self.model.disable_adapter():
            return self.log_probs(obs, tokens)

    def logits(self, obs: dict) -> torch.Tensor:
        """The raw logits [B, 7, n_bins] (no gradients), for inspection."""
        with torch.no_grad():
            return self.model(*encode_obs(obs, self.device))

    def trainable_parameters(self) -> list:
        """(name, parameter) pairs the optimiser updates: the LoRA weights, or all of them."""
        return [(n, p) for n, p in self.model.named_parameters() if p.requires_grad]

    def num_parameters(self) -> tuple[int, int]:
        """(total, trainable)."""
        total = sum(p.numel() for p in self.model.parameters())
        return total, sum(p.numel() for _, p in self.trainable_parameters())

    # -- adapters
    def _state_dict(self) -> dict:
        if self.full_finetune:
            state = self.model.state_dict()
        elif self.peft_config is None:
            state = self.model.adapter_state_dict()
        else:
            from peft import get_peft_model_state_dict

            state = get_peft_model_state_dict(self.model)
        return {k: v.detach().cpu().contiguous() for k, v in state.items()}

    def _config_json(self) -> str:
        if self.full_finetune:
            return json.dumps({"crl_full_finetune": True, "arch": self.arch}, indent=2, sort_keys=True)
        cfg = self.model.config() if self.peft_config is None else self.model.peft_config["default"].to_dict()
        return json.dumps(cfg, indent=2, sort_keys=True, default=_json_default)

    def adapter_state(self) -> tuple[bytes, str]:
        """(adapter_model.safetensors bytes, adapter_config.json text) as PEFT saves them."""
        from safetensors.torch import save

        return save(self._state_dict()), self._config_json()

    def load_adapter_state(self, safetensors: bytes, config_json: str) -> None:
        """Loads what :meth:`adapter_state` produced (how actors take a new policy version)."""
        from safetensors.torch import load

        cfg = json.loads(config_json) if config_json else {}
        state = load(safetensors)
        if self.full_finetune:
            if not cfg.get("crl_full_finetune"):
                raise ValueError("load_adapter_state: this policy is full-finetune but the state is a LoRA adapter")
            self.model.load_state_dict(state)
            return
        if cfg.get("crl_full_finetune"):
            raise ValueError("load_adapter_state: this policy has LoRA adapters but the state is a full model")
        if cfg and (int(cfg.get("r", self.lora_rank)) != self.lora_rank
                    or sorted(cfg.get("target_modules") or []) != self.lora_targets):
            raise ValueError(f"load_adapter_state: adapter config (r={cfg.get('r')}, targets="
                             f"{cfg.get('target_modules')}) does not match this policy's (r={self.lora_rank}, "
                             f"targets={self.lora_targets})")
        if self.peft_config is None:
            self.model.load_adapter_state_dict(state)
            return
        from peft import set_peft_model_state_dict

        result = set_peft_model_state_dict(self.model, state)
        unexpected = getattr(result, "unexpected_keys", []) or []
        if unexpected:
            raise ValueError(f"load_adapter_state: unexpected keys {unexpected[:5]}")
        missing = [k for k in (getattr(result, "missing_keys", []) or []) if "lora_" in k]
        if missing:
            raise ValueError(f"load_adapter_state: missing adapter keys {missing[:5]}")

    def save_adapter(self, directory) -> None:
        """A directory loadable by ``peft.PeftModel.from_pretrained(base_net, directory)``
        (adapter_config.json + adapter_model.safetensors). Full fine-tune writes
        ``model.safetensors`` + ``crl_full_finetune.json`` instead."""
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        if self.full_finetune:
            data, cfg = self.adapter_state()
            (directory / "model.safetensors").write_bytes(data)
            (directory / "crl_full_finetune.json").write_text(cfg)
            return
        if self.peft_config is None:
            raise RuntimeError("save_adapter needs the PEFT model: this policy was built acting_only")
        self.model.save_pretrained(str(directory))


def make(config: dict, acting_only: bool = False) -> VLAPolicy:
    """The factory named by ``policy.entry = "crl.policies.vla:make"``."""
    return VLAPolicy(config, acting_only=acting_only)


__all__ = ["DEFAULT_OPTIONS", "DEFAULT_TARGETS", "MAX_WORDS", "VLANet", "VLAPolicy", "base_path",
           "check_options", "default_base_path", "encode_instruction", "encode_obs", "load_base_net",
           "make", "save_base"]
