"""π0 from transformers (``PI0ForConditionalGeneration``) as a crl policy: the paper's
flow-matching VLA, post-trained with GRPO through Flow-SDE.

``policy.entry = "crl.policies.pi0:make"`` with ``policy.head = "flow"``. The network is
transformers' π0: a PaliGemma VLM (SigLIP vision tower, Gemma text model) whose KV cache the
Gemma action expert ("dit") attends to, a state token and a chunk of H noisy actions in, the
velocity of the chunk out. Where its weights come from:

- ``policy.base`` = a checkpoint directory (``config.json`` + ``model.safetensors``, as
  ``PI0ForConditionalGeneration.save_pretrained`` writes it, e.g. lerobot/pi0_base converted
  to transformers): loaded with ``from_pretrained``; its processor (PaliGemma tokenizer, image
  processor, state statistics) encodes the observations when the directory has one, else the
  byte encoding below. The chunk is the checkpoint's ``chunk_size``.
- ``policy.base`` empty: a tiny π0 of the same architecture (``policy.options``, :data:`TINY`),
  randomly initialised from ``run.seed`` so that the learner and every actor build the same
  base, nothing downloaded: what the tests run on a CPU. The chunk is ``policy.chunk``.

The byte encoding (no tokenizer): ``<image>`` × (image tokens) ‖ BOS ‖ instruction bytes
(≤ :data:`MAX_TEXT`) ‖ "\\n", right-padded; the image in [−1, 1] resized to the vision tower's
size; the proprio zero-padded to ``max_state_dim``.

Sampling, the denoising chain's log-probs and the flow-matching BC loss are the flow head's of
:class:`~crl.policies.vla.VLAPolicy` (Flow-SDE as RLinf's ``flow_sde``, π0's time convention:
τ from 1 to 0, v ≈ ε − a), over this network's velocity field. The chain carries the env's 7
action dimensions; a checkpoint's padded action dimensions (``max_action_dim`` > 7) are held
at 0 along it. LoRA (PEFT) wraps **every linear layer** (RLinf's default: the vision tower's,
the VLM's and the expert's projections and MLPs, the action/state/time projections), rank
``policy.lora_rank``; ``policy.lora_targets`` narrows it.
"""
from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from .base import ACTION_DIM, N_BINS
from .checkpoint import head_options
from .vla import VLAPolicy

# The tiny random π0 (``policy.options``): width and depth of the VLM's text model, the vision
# tower and the action expert alike (the expert attends to the VLM's KV cache layer by layer,
# so they share layers, KV heads and head_dim, as gemma_2b and gemma_300m do in π0);
# ``patches`` per image side.
TINY = {"width": 32, "layers": 1, "heads": 2, "head_dim": 16, "patches": 4, "max_state_dim": 32}
MAX_TEXT = 32
BOS, IMAGE_TOKEN, VOCAB = 256, 257, 260      # the byte encoding's ids: 0-255 bytes, then these


def tiny_config(options: dict, image_size: int, chunk: int):
    """A ``PI0Config`` of π0's architecture at the sizes of ``options`` (:data:`TINY`)."""
    from transformers import PI0Config

    w, layers, heads, hd = options["width"], options["layers"], options["heads"], options["head_dim"]
    if image_size % options["patches"]:
        raise ValueError(f"policy.options.patches = {options['patches']} must divide suite.image_size = {image_size}")
    gemma = {"model_type": "gemma", "hidden_size": w, "num_hidden_layers": layers, "intermediate_size": 2 * w,
             "num_attention_heads": heads, "num_key_value_heads": 1, "head_dim": hd}
    vision = {"model_type": "siglip_vision_model", "hidden_size": w, "intermediate_size": 2 * w,
              "num_hidden_layers": layers, "num_attention_heads": heads, "image_size": image_size,
              "patch_size": image_size // options["patches"], "vision_use_head": False}
    return PI0Config(vlm_config={"model_type": "paligemma", "text_config": {**gemma, "vocab_size": VOCAB},
                                 "vision_config": vision, "projection_dim": w, "image_token_id": IMAGE_TOKEN},
                     dit_config=gemma, chunk_size=chunk, max_state_dim=options["max_state_dim"],
                     max_action_dim=ACTION_DIM)


class Prefix(NamedTuple):
    """What the velocity field is conditioned on: the VLM's KV cache of the observation, its
    length (the cache is cropped back to it after every expert pass), the padded state and the
    prefix's attention mask."""

    cache: object
    length: int
    state: torch.Tensor
    mask: torch.Tensor


class Pi0Net(nn.Module):
    """transformers' π0 behind the flow head's two calls, ``features`` and ``velocity``."""

    head_kind = "flow"

    def __init__(self, model, processor=None):
        super().__init__()
        self.model = model
        self.processor = processor
        c = model.config
        self.chunk, self.n_bins = int(c.chunk_size), N_BINS
        self.image_size = int(c.vlm_config.vision_config.image_size)
        self.image_tokens = int((self.image_size // c.vlm_config.vision_config.patch_size) ** 2)
        self.arch = {"model": "pi0", "chunk": self.chunk, "max_action_dim": int(c.max_action_dim),
                     "max_state_dim": int(c.max_state_dim), "image_size": self.image_size}

    def inputs(self, obs: dict, device) -> dict:
        """The model's inputs for an observation batch: input_ids, attention_mask,
        pixel_values [B, 1, 3, S, S], pixel_attention_mask, state [B, max_state_dim]."""
        rgb = np.asarray(obs["rgb"])
        proprio = np.asarray(obs["proprio"], np.float32)
        texts = list(obs["instruction"])
        if self.processor is not None:
            batch = self.processor(images=[[im] for im in rgb], text=texts, state=proprio, return_tensors="pt")
            return {k: v.to(device) for k, v in batch.items()}
        b, p = proprio.shape
        dim = self.model.config.max_state_dim
        if p > dim:
            raise ValueError(f"the suite's proprio has {p} values, more than this π0's max_state_dim = {dim}")
        pix = torch.as_tensor(rgb, device=device).permute(0, 3, 1, 2).float() / 127.5 - 1.0
        if pix.shape[-1] != self.image_size or pix.shape[-2] != self.image_size:
            pix = F.interpolate(pix, size=(self.image_size, self.image_size), mode="bilinear", align_corners=False)
        ids = torch.zeros(b, self.image_tokens + MAX_TEXT + 2, dtype=torch.long)
        mask = torch.zeros_like(ids)
        for i, text in enumerate(texts):
            row = [IMAGE_TOKEN] * self.image_tokens + [BOS] + list(text.encode()[:MAX_TEXT]) + [10]
            ids[i, :len(row)] = torch.tensor(row)
            mask[i, :len(row)] = 1
        return {"input_ids": ids.to(device), "attention_mask": mask.to(device), "pixel_values": pix[:, None],
                "pixel_attention_mask": torch.ones(b, 1, dtype=torch.bool, device=device),
                "state": F.pad(torch.as_tensor(proprio, device=device), (0, dim - p))}

    def features(self, inputs: dict) -> Prefix:
        """One VLM pass over the observation (images and instruction): its KV cache, as
        ``PI0ForConditionalGeneration.sample_actions`` builds it."""
        mask = inputs["attention_mask"]
        embeds = self.model.model.embed_prefix(inputs["input_ids"], inputs["pixel_values"],
                                               inputs["pixel_attention_mask"])
        cache = self.model.model.vlm(inputs_embeds=embeds, attention_mask=mask, position_ids=mask.cumsum(-1) - 1,
                                     token_type_ids=torch.zeros_like(embeds)[:, :, 0], use_cache=True).cache
        return Prefix(cache, cache.get_seq_length(), inputs["state"], mask)

    def velocity(self, h: Prefix, x: torch.Tensor, tau) -> torch.Tensor:
        """v_θ(x_τ, τ, obs) [B, H, 7] at the chunk x [B, H, 7] and time τ (a float or [B]):
        one pass of the action expert over the prefix's cache."""
        b = x.shape[0]
        t = torch.as_tensor(tau, dtype=torch.float32, device=x.device).expand(b)
        noise = F.pad(x, (0, self.model.config.max_action_dim - ACTION_DIM))
        out = self.model(state=h.state, noise=noise, timestep=t, attention_mask=h.mask, cache=h.cache)
        h.cache.crop(h.length - h.cache.get_seq_length())   # back to the prefix: the next pass sees none of these action tokens
        return out.logits[..., :ACTION_DIM]


def _load(pol: dict, config: dict, chunk: int) -> Pi0Net:
    """The π0 the config names: the checkpoint directory ``policy.base``, or the tiny random one."""
    from transformers import PI0ForConditionalGeneration

    base = pol.get("base") or ""
    if base:
        path = Path(base)
        if not (path / "config.json").is_file():
            raise FileNotFoundError(f"policy.base = {base!r}: crl.policies.pi0 loads a transformers checkpoint "
                                    "directory (config.json + model.safetensors, as save_pretrained writes it)")
        model = PI0ForConditionalGeneration.from_pretrained(str(path))
        if pol.get("chunk") and int(pol["chunk"]) != model.config.chunk_size:
            raise ValueError(f"policy.chunk = {pol['chunk']} but the checkpoint {base} predicts chunks of "
                             f"{model.config.chunk_size}: set policy.chunk = 0 (the checkpoint's) or {model.config.chunk_size}")
        processor = None
        if (path / "preprocessor_config.json").is_file() or (path / "processor_config.json").is_file():
            from transformers import AutoProcessor

            processor = AutoProcessor.from_pretrained(str(path))
        return Pi0Net(model.eval(), processor)
    options = dict(TINY)
    unknown = set(pol.get("options") or {}) - set(TINY)
    if unknown:
        raise ValueError(f"unknown policy.options {sorted(unknown)} for crl.policies.pi0; valid: {sorted(TINY)}")
    options.update(pol.get("options") or {})
    torch.manual_seed(int(config["run"].get("seed", 0)))   # the same random base everywhere
    cfg = tiny_config(options, int(config["suite"].get("image_size") or 64), chunk)
    return Pi0Net(PI0ForConditionalGeneration(cfg).eval())


class Pi0Policy(VLAPolicy):
    """The :class:`~crl.policies.base.Policy` protocol over :class:`Pi0Net` (the flow head's
    sampling, log-probs, BC loss and adapters inherited)."""

    def __init__(self, config: dict):
        pol = dict(config["policy"])
        if (pol.get("head") or "parallel") != "flow":
            raise ValueError(f"policy.entry = {pol.get('entry')!r} is π0, a flow-matching policy: set "
                             f"policy.head = \"flow\" (got {pol.get('head')!r})")
        net = _load(pol, config, head_options(config)["chunk"])
        net.to(torch.device(pol.get("device") or "cpu"))
        if not pol.get("lora_targets"):
            pol["lora_targets"] = sorted({n.rsplit(".", 1)[-1] for n, m in net.named_modules()
                                          if isinstance(m, nn.Linear)})
        pol["options"], pol["chunk"] = {}, net.chunk
        super().__init__({**config, "policy": pol}, net=net)

    def _features(self, obs: dict) -> Prefix:
        """The VLM's cache of the observation batch (:meth:`Pi0Net.features`)."""
        return self.net.features(self.net.inputs(obs, self.device))


def make(config: dict) -> Pi0Policy:
    """``policy.entry = "crl.policies.pi0:make"``."""
    return Pi0Policy(config)
