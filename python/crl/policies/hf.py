"""Bring your own model: a Hugging Face transformers backbone as a crl policy.

This is the path a user takes to a real VLA (``policy.entry = "package.module:factory"``,
``device = "cuda"``): build the model, wrap it with PEFT, and implement the Policy protocol
(``crl/policies/base.py``). Here the backbone is a tiny Llama built from a config (random
weights seeded by ``run.seed``, nothing downloaded) so that the path is tested on a CPU:

    tokens = instruction bytes (≤ 24) ‖ 16 image tokens (4×4 grey levels) ‖ proprio tokens
    LlamaModel → last hidden state → Linear(hidden, 7 × 256) action-token logits

With ``policy.head = "chunked"`` it is OpenVLA-OFT's parallel decoding: H·7 learned action
query embeddings follow the observation's tokens, one LlamaModel pass gives every query's
hidden state, and the same head maps each to its token's logits, a chunk of H actions
(``policy.chunk``) decoded at once (OFT lets the queries attend to each other both ways; here
they are causal, as LlamaModel's mask is).

LoRA (PEFT) wraps the attention projections and the action head. Everything else — sampling,
log-probs, adapters on the wire, ``save_adapter`` for ``PeftModel.from_pretrained`` — is the
default VLA policy's (:class:`~crl.policies.vla.VLAPolicy`), which this class extends.
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from .base import ACTION_DIM, N_BINS
from .checkpoint import head_options
from .vla import VLAPolicy

OPTIONS = {"hidden": 32, "layers": 1, "heads": 2}
MAX_INSTR = 24
IMG_LEVELS = 32          # image tokens 256 … 287
PROPRIO_LEVELS = 32      # proprio tokens 288 … 319
VOCAB = 256 + IMG_LEVELS + PROPRIO_LEVELS


class HFNet(nn.Module):
    """A transformers backbone with an action-token head: one action from the last position's
    state (``parallel``), or a chunk of H from H·7 action queries (``chunked``, OFT)."""

    def __init__(self, hidden: int, layers: int, heads: int, head: str = "parallel", chunk: int = 1):
        super().__init__()
        from transformers import LlamaConfig, LlamaModel

        if head not in ("parallel", "chunked"):
            raise ValueError(f"policy.head = {head!r}: crl.policies.hf decodes tokens in parallel, one action "
                             "(\"parallel\") or a chunk (\"chunked\", OpenVLA-OFT)")
        n_queries = chunk * ACTION_DIM if head == "chunked" else 0
        cfg = LlamaConfig(vocab_size=VOCAB, hidden_size=hidden, intermediate_size=2 * hidden,
                          num_hidden_layers=layers, num_attention_heads=heads, num_key_value_heads=heads,
                          max_position_embeddings=128 + n_queries, bos_token_id=None, eos_token_id=None,
                          pad_token_id=0)
        self.backbone = LlamaModel(cfg)
        self.head = nn.Linear(hidden, (1 if n_queries else ACTION_DIM) * N_BINS)
        self.queries = nn.Parameter(0.02 * torch.randn(n_queries, hidden)) if n_queries else None
        self.head_kind, self.chunk, self.n_bins = head, chunk, N_BINS
        self.arch = {"hidden": hidden, "layers": layers, "heads": heads, "head": head, "chunk": chunk}

    def forward(self, ids: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """Action-token logits [B, L, n_bins] (L = 7, or H·7 for a chunk)."""
        if self.queries is None:
            h = self.backbone(input_ids=ids, attention_mask=mask).last_hidden_state     # [B, L, H]
            last = (mask.sum(1) - 1).clamp(min=0)
            pooled = h[torch.arange(h.shape[0]), last]
            return self.head(pooled).view(-1, ACTION_DIM, N_BINS)
        b, q = ids.shape[0], self.queries.shape[0]
        embeds = torch.cat([self.backbone.embed_tokens(ids), self.queries.expand(b, -1, -1)], 1)
        mask = torch.cat([mask, mask.new_ones(b, q)], 1)
        h = self.backbone(inputs_embeds=embeds, attention_mask=mask).last_hidden_state[:, -q:]
        return self.head(h)                                                            # [B, H·7, n_bins]


def encode(obs: dict, device="cpu") -> tuple[torch.Tensor, torch.Tensor]:
    """Observation batch → token ids and attention mask (instruction left-aligned, then the
    image and proprio tokens, so the last position always holds real input)."""
    rgb = torch.as_tensor(np.asarray(obs["rgb"]), dtype=torch.float32)              # [B, H, W, 3]
    grey = F.adaptive_avg_pool2d(rgb.mean(-1)[:, None], 4).flatten(1)              # [B, 16]
    img = 256 + (grey / 256 * IMG_LEVELS).long().clamp(0, IMG_LEVELS - 1)
    prop = torch.as_tensor(np.asarray(obs["proprio"], np.float32)).clamp(-1, 1)
    ptok = 256 + IMG_LEVELS + ((prop + 1) / 2 * (PROPRIO_LEVELS - 1)).round().long()
    rows, masks = [], []
    for i, text in enumerate(obs["instruction"]):
        b = list(text.encode()[:MAX_INSTR])
        ids = b + img[i].tolist() + ptok[i].tolist()
        rows.append(ids + [0] * (MAX_INSTR - len(b)))
        masks.append([1] * len(ids) + [0] * (MAX_INSTR - len(b)))
    return (torch.tensor(rows, device=device), torch.tensor(masks, device=device))


class HFPolicy(VLAPolicy):
    """The Policy protocol over :class:`HFNet` (sampling, log-probs and adapters inherited)."""

    def __init__(self, config: dict):
        opts = dict(OPTIONS)
        unknown = set(config["policy"].get("options") or {}) - set(OPTIONS)
        if unknown:
            raise ValueError(f"unknown policy.options {sorted(unknown)} for crl.policies.hf; valid: {sorted(OPTIONS)}")
        opts.update(config["policy"].get("options") or {})
        # Same seed → same random base in the learner and in every actor.
        torch.manual_seed(int(config["run"].get("seed", 0)))
        heads = head_options(config)
        net = HFNet(**opts, head=heads["head"], chunk=heads["chunk"])
        pol = dict(config["policy"])
        pol["options"] = {}
        pol.setdefault("lora_targets", [])
        if not pol["lora_targets"]:
            pol["lora_targets"] = ["q_proj", "v_proj", "head"]
        super().__init__({**config, "policy": pol}, net=net)

    def _raw_logits(self, obs: dict, sample=None) -> torch.Tensor:
        """The HF backbone's logits [B, L, n_bins] with gradients: what sampling, log-probs,
        behaviour cloning and inspection are computed from (the inherited token heads)."""
        return self.model(*encode(obs, self.device))


def make(config: dict) -> HFPolicy:
    """``policy.entry = "crl.policies.hf:make"``."""
    return HFPolicy(config)
