"""The default small vision-language-action policy, with PEFT LoRA adapters.

Architecture (~2.2 M parameters at the defaults, width 160 / depth 4 / heads 4)::

    rgb [B,H,W,3] ─ CNN (3 convs, /4, FiLM) ─┬─ adaptive pool 4×4 → 16 image tokens
                                             └─ spatial softmax → 1 keypoint token
    instruction ─ ≤12 words → hashed char-trigram EmbeddingBag (unseen words OK) → mean
                  ├─ 1 instruction token (a bag of words)
                  └─ FiLM: per-channel (1 + γ, β) of convs 2 and 3
    proprio [B,P] ─ normalised → 1 proprio token
    [ACT] + image + keypoint + proprio + instruction ─ pre-LN transformer (depth blocks:
        qkv, proj, fc1, fc2 linears) ─ [ACT] output ─ head: Linear(width, 7·256)

The policy distribution is **softmax(logits / temperature)** everywhere (sampling in
:meth:`VLAPolicy.act`, behaviour log-probs, and the learner's :meth:`VLAPolicy.log_probs`), so
that the ratio π/π_old is exactly 1 for identical weights whatever ``grpo.temperature`` is.
Greedy takes the argmax (temperature does not change it) and reports the log-prob of that
token under the same distribution.

FiLM (Perez et al. 2018, as in BC-Z / RT-1) lets the instruction choose what the CNN and its
keypoints look at: "red cube" and "plate" pick channels, so a new combination of known words
finds its objects in a known scene (``policy.options.film = false`` turns it off; it starts as
the identity: γ = β = 0). The trunk sees the instruction as one bag-of-words token, the mean of
its word embeddings, for the same reason: with one token per word (measured on tabletop,
10 training tasks) the base read each training sentence as a whole and scored 0 on held-out
place-red-plate; with the mean it scored 0.56 (16 states).

``policy.options.trunk = "mlp"`` is the paper's small-policy ablation ("a small CNN policy
with an MLP head", appendix "Ablation setup"): the same CNN, keypoints, proprio and
instruction features, concatenated (words averaged) into a two-layer MLP (fc1, fc2) and the
same head: no attention, no token sequence. ``depth`` and ``heads`` are unused there.

LoRA: ``peft.get_peft_model`` with ``policy.lora_rank`` / ``lora_alpha`` on
``policy.lora_targets`` (default: the trunk's linear layers and the head). With
``policy.full_finetune`` every weight trains and the "adapter" is the whole state dict.
"""
from __future__ import annotations

import json
import os
import re
import zlib
from pathlib import Path

try:  # FACTS.md: triton imported (via AdamW) after mujoco/GL segfaulted; importing dynamo first avoids it
    import torch._dynamo  # noqa: F401
except Exception:  # pragma: no cover
    pass
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from .base import ACTION_DIM, N_BINS, tokens_to_actions

REPO_ROOT = Path(__file__).resolve().parents[3]
DEFAULT_OPTIONS = {"width": 160, "depth": 4, "heads": 4, "trunk": "transformer", "film": True}
TRUNKS = ("transformer", "mlp")
DEFAULT_TARGETS = ["qkv", "proj", "fc1", "fc2", "head"]
MAX_WORDS = 12
BUCKETS = 4096
_WORD_RE = re.compile(r"[a-z0-9]+")


# ----------------------------------------------------------------------------- instruction
def _word_ids(word: str, buckets: int = BUCKETS) -> list[int]:
    """fastText-style: the word's character trigrams (with < > boundaries) and the word itself,
    hashed with crc32 (stable across processes, unlike ``hash``)."""
    w = f"<{word}>"
    grams = [w[i:i + 3] for i in range(len(w) - 2)] + [w]
    return [zlib.crc32(g.encode()) % buckets for g in grams]


_INSTR_CACHE: dict[str, list[list[int]]] = {}


def encode_instruction(text: str) -> list[list[int]]:
    """Hashed trigram ids of each word (lower-cased, alphanumeric), at most MAX_WORDS words."""
    ids = _INSTR_CACHE.get(text)
    if ids is None:
        words = _WORD_RE.findall(text.lower())[:MAX_WORDS] or ["<empty>"]
        ids = [_word_ids(w) for w in words]
        if len(_INSTR_CACHE) < 100_000:
            _INSTR_CACHE[text] = ids
    return ids


# ----------------------------------------------------------------------------- network
class Block(nn.Module):
    """Pre-LN transformer block with plain nn.Linear layers (LoRA targets qkv/proj/fc1/fc2)."""

    def __init__(self, width: int, heads: int):
        super().__init__()
        self.heads = heads
        self.ln1 = nn.LayerNorm(width)
        self.qkv = nn.Linear(width, 3 * width)
        self.proj = nn.Linear(width, width)
        self.ln2 = nn.LayerNorm(width)
        self.fc1 = nn.Linear(width, 4 * width)
        self.fc2 = nn.Linear(4 * width, width)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, l, w = x.shape
        q, k, v = self.qkv(self.ln1(x)).view(b, l, 3, self.heads, w // self.heads).permute(2, 0, 3, 1, 4)
        y = F.scaled_dot_product_attention(q, k, v)
        x = x + self.proj(y.transpose(1, 2).reshape(b, l, w))
        return x + self.fc2(F.gelu(self.fc1(self.ln2(x))))


class VLANet(nn.Module):
    """The base network: observation → logits [B, 7, n_bins]."""

    def __init__(self, image_size: int, proprio_dim: int, width: int = 160, depth: int = 4,
                 heads: int = 4, n_bins: int = N_BINS, buckets: int = BUCKETS, trunk: str = "transformer",
                 film: bool = False):
        super().__init__()
        if trunk not in TRUNKS:
            raise ValueError(f"policy.options.trunk = {trunk!r}: expected one of {', '.join(TRUNKS)}")
        if trunk == "transformer" and width % heads:
            raise ValueError(f"policy.options: width {width} is not divisible by heads {heads}")
        self.arch = dict(image_size=image_size, proprio_dim=proprio_dim, width=width, depth=depth,
                         heads=heads, n_bins=n_bins, buckets=buckets, trunk=trunk, film=bool(film))
        self.trunk = trunk
        self.n_bins = n_bins
        c = 64
        self.cnn = nn.Sequential(
            nn.Conv2d(3, 16, 5, stride=2, padding=2), nn.ReLU(),
            nn.Conv2d(16, 32, 3, stride=2, padding=1), nn.ReLU(),
            nn.Conv2d(32, c, 3, stride=1, padding=1), nn.ReLU(),
        )
        self.use_film = bool(film)
        if self.use_film:   # instruction -> per-channel (gamma, beta) of conv 2 and conv 3
            self.film = nn.Linear(width, 2 * (32 + c))
            nn.init.zeros_(self.film.weight)
            nn.init.zeros_(self.film.bias)
        self.grid_in = nn.Linear(c, width)
        self.kp_in = nn.Linear(2 * c, width)
        self.kp_temp = nn.Parameter(torch.zeros(()))  # log temperature of the spatial softmax
        self.words = nn.EmbeddingBag(buckets, width, mode="mean")
        self.proprio_in = nn.Linear(proprio_dim, width)
        self.register_buffer("proprio_mean", torch.zeros(proprio_dim))
        self.register_buffer("proprio_std", torch.ones(proprio_dim))
        if trunk == "mlp":   # the small-policy ablation: concatenated features → MLP → head
            self.fc1 = nn.Linear(19 * width, 4 * width)   # 16 grid + keypoint + proprio + words
            self.fc2 = nn.Linear(4 * width, width)
        else:
            n_tok = 1 + 16 + 1 + 1 + 1   # [ACT], image grid, keypoints, proprio, instruction
            self.act_token = nn.Parameter(torch.zeros(1, 1, width))
            self.pos = nn.Parameter(torch.randn(1, n_tok, width) * 0.02)
            self.blocks = nn.ModuleList([Block(width, heads) for _ in range(depth)])
        self.ln_f = nn.LayerNorm(width)
        self.head = nn.Linear(width, ACTION_DIM * n_bins)
        nn.init.normal_(self.words.weight, std=0.1)

    def forward(self, rgb: torch.Tensor, proprio: torch.Tensor, word_ids: torch.Tensor,
                word_offsets: torch.Tensor, word_keep: torch.Tensor) -> torch.Tensor:
        """rgb uint8 [B,H,W,3]; proprio [B,P]; word_ids/offsets: EmbeddingBag input for
        B·MAX_WORDS bags (padding bags empty); word_keep bool [B, MAX_WORDS]."""
        b = rgb.shape[0]
        x = rgb.permute(0, 3, 1, 2).float() / 255.0 - 0.5
        words = self.words(word_ids, word_offsets).view(b, MAX_WORDS, -1)
        k = word_keep.float()[..., None]
        instr = (words * k).sum(1) / k.sum(1).clamp(min=1.0)            # mean of the words
        if self.use_film:
            g2, b2, g3, b3 = self.film(instr).split([32, 32, 64, 64], dim=1)
            f = self.cnn[1](self.cnn[0](x))
            f = self.cnn[3](self.cnn[2](f) * (1 + g2[..., None, None]) + b2[..., None, None])
            f = self.cnn[5](self.cnn[4](f) * (1 + g3[..., None, None]) + b3[..., None, None])
        else:
            f = self.cnn(x)  # [B, C, h, w]
        grid = F.adaptive_avg_pool2d(f, 4).flatten(2).transpose(1, 2)  # [B, 16, C]
        _, c, h, w = f.shape
        att = torch.softmax(f.flatten(2) * self.kp_temp.exp(), dim=-1).view(b, c, h, w)
        ys = torch.linspace(-1, 1, h, device=f.device)
        xs = torch.linspace(-1, 1, w, device=f.device)
        kp = torch.cat([(att.sum(3) * ys).sum(2), (att.sum(2) * xs).sum(2)], dim=1)  # [B, 2C]
        p = (proprio.float() - self.proprio_mean) / self.proprio_std
        if self.trunk == "mlp":
            h = torch.cat([self.grid_in(grid).flatten(1), self.kp_in(kp), self.proprio_in(p), instr], 1)
            h = self.fc2(F.gelu(self.fc1(h)))                                # [B, width]
            return self.head(self.ln_f(h)).view(b, ACTION_DIM, self.n_bins)
        tokens = torch.cat([self.act_token.expand(b, -1, -1), self.grid_in(grid),
                            self.kp_in(kp)[:, None], self.proprio_in(p)[:, None], instr[:, None]], dim=1)
        tokens = tokens + self.pos
        for blk in self.blocks:
            tokens = blk(tokens)
        return self.head(self.ln_f(tokens[:, 0])).view(b, ACTION_DIM, self.n_bins)


def encode_obs(obs: dict, device="cpu") -> tuple:
    """The network's inputs from an observation batch (numpy/torch/list)."""
    rgb = torch.as_tensor(np.asarray(obs["rgb"]), device=device)
    if rgb.dim() == 3:
        rgb = rgb[None]
    proprio = torch.as_tensor(np.asarray(obs["proprio"], np.float32), device=device)
    if proprio.dim() == 1:
        proprio = proprio[None]
    instr = obs["instruction"]
    if isinstance(instr, str):
        instr = [instr] * rgb.shape[0]
    flat: list[int] = []
    offsets: list[int] = []
    keep = np.zeros((len(instr), MAX_WORDS), bool)
    for i, text in enumerate(instr):
        ids = encode_instruction(text)
        keep[i, :len(ids)] = True
        for j in range(MAX_WORDS):
            offsets.append(len(flat))
            if j < len(ids):
                flat.extend(ids[j])
    return (rgb, proprio, torch.tensor(flat, dtype=torch.long, device=device),
            torch.tensor(offsets, dtype=torch.long, device=device),
            torch.as_tensor(keep, device=device))


# ----------------------------------------------------------------------------- checkpoints
def default_base_path(suite: str, options: dict | None = None) -> Path:
    """``.cache/base/{suite}-vla.pt`` under the repo root (non-default options get a suffix)."""
    opts = {**DEFAULT_OPTIONS, **(options or {})}
    suffix = "" if opts == DEFAULT_OPTIONS else f"-w{opts['width']}d{opts['depth']}h{opts['heads']}"
    if opts["trunk"] != "transformer":
        suffix += f"-{opts['trunk']}"
    if not opts["film"]:
        suffix += "-nofilm"
    return REPO_ROOT / ".cache" / "base" / f"{suite}-vla{suffix}.pt"


def base_path(config: dict) -> Path:
    """``policy.base``, else ``.cache/base/{suite}-vla[-opts]-{hash}.pt`` where the hash covers
    the pretraining recipe and the config fields the base depends on (image size, horizon,
    task lists; see ``crl.pretrain.base_key``), so a changed recipe never reuses a stale base."""
    base = config["policy"].get("base") or ""
    if base:
        p = Path(base)
        return p if p.is_absolute() else REPO_ROOT / p
    import hashlib

    from ..pretrain import base_key

    opts = {**DEFAULT_OPTIONS, **check_options(config["policy"].get("options"))}
    if opts["trunk"] == "transformer":
        del opts["trunk"]   # the default trunk keeps the hash bases had before the option existed
    key = json.dumps({**base_key(config), "options": opts}, sort_keys=True)
    tag = hashlib.sha256(key.encode()).hexdigest()[:8]
    p = default_base_path(config["suite"]["name"], config["policy"].get("options"))
    return p.with_name(f"{p.stem}-{tag}{p.suffix}")


def check_options(options: dict | None) -> dict:
    options = dict(options or {})
    unknown = sorted(set(options) - set(DEFAULT_OPTIONS))
    if unknown:
        raise ValueError(f"policy.options: unknown key(s) {', '.join(unknown)} for crl.policies.vla "
                         f"(known: {', '.join(DEFAULT_OPTIONS)})")
    for k, v in options.items():
        if k == "film":
            if not isinstance(v, bool):
                raise ValueError(f"policy.options.film = {v!r}: expected true or false")
            continue
        if k == "trunk":
            if v not in TRUNKS:
                raise ValueError(f"policy.options.trunk = {v!r}: expected one of {', '.join(TRUNKS)}")
            continue
        if not isinstance(v, int) or isinstance(v, bool) or v <= 0:
            raise ValueError(f"policy.options.{k} = {v!r}: expected a positive integer")
    return options


def save_base(net: VLANet, path, meta: dict | None = None) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + f".tmp{os.getpid()}")
    torch.save({"arch": net.arch, "state_dict": net.state_dict(), "meta": meta or {}}, tmp)
    os.replace(tmp, path)


def load_base_net(path, options: dict | None = None) -> VLANet:
    """A fresh base network with the weights of checkpoint ``path`` (no adapters)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(
            f"base VLA checkpoint {path} does not exist: build it with `learner pretrain` "
            f"(or `python -m crl.pretrain --suite SUITE --out {path}`)")
    ckpt = torch.load(path, map_location="cpu", weights_only=True)
    if "film" not in ckpt["arch"]:   # built before recipe 3: one trunk token per word, no FiLM
        raise ValueError(f"base checkpoint {path} was built by an older crl (one token per word, no "
                         f"FiLM) and does not fit this network; rebuild it with `learner pretrain`")
    arch = dict(ckpt["arch"])
    for k, v in (options or {}).items():
        if arch.get(k) != v:
            raise ValueError(f"policy.options.{k} = {v} but base checkpoint {path} has {k} = "
                             f"{arch.get(k)}; rebuild the base with `learner pretrain`")
    net = VLANet(**arch)
    net.load_state_dict(ckpt["state_dict"])
    net.eval()
    return net


# ----------------------------------------------------------------------------- the policy
def _json_default(o):
    if isinstance(o, (set, frozenset)):
        return sorted(o)
    if hasattr(o, "value"):  # enums (TaskType, ...)
        return o.value
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


class VLAPolicy:
    """The :class:`~crl.policies.base.Policy` of a (LoRA-adapted) :class:`VLANet`."""

    def __init__(self, config: dict, net: VLANet | None = None):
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
        if self.full_finetune:
            self.model = net
            self.peft_config = None
        else:
            from peft import LoraConfig, get_peft_model

            names = {n.rsplit(".", 1)[-1] for n, _ in net.named_modules()}
            targets = list(pol.get("lora_targets") or [t for t in DEFAULT_TARGETS if t in names])
            self.peft_config = LoraConfig(r=int(pol.get("lora_rank", 32)),
                                          lora_alpha=int(pol.get("lora_alpha", 32)),
                                          target_modules=targets, lora_dropout=0.0, bias="none")
            self.model = get_peft_model(net, self.peft_config)
        self.model.to(self.device)
        self.model.eval()  # no dropout/batch-norm anywhere: train and eval forward are identical

    # -- forward
    def dist_log_probs(self, obs: dict) -> torch.Tensor:
        """log softmax(logits / temperature): [B, 7, n_bins], with gradients."""
        logits = self.model(*encode_obs(obs, self.device))
        return torch.log_softmax(logits.float() / self.temperature, dim=-1)

    def act(self, obs: dict, greedy: bool, seed: int | None = None):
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
        with torch.no_grad(), self.model.disable_adapter():
            return self.log_probs(obs, tokens)

    def logits(self, obs: dict) -> torch.Tensor:
        with torch.no_grad():
            return self.model(*encode_obs(obs, self.device))

    def trainable_parameters(self) -> list:
        return [(n, p) for n, p in self.model.named_parameters() if p.requires_grad]

    def num_parameters(self) -> tuple[int, int]:
        """(total, trainable)."""
        total = sum(p.numel() for p in self.model.parameters())
        return total, sum(p.numel() for _, p in self.trainable_parameters())

    # -- adapters
    def _state_dict(self) -> dict:
        if self.full_finetune:
            return {k: v.detach().cpu().contiguous() for k, v in self.model.state_dict().items()}
        from peft import get_peft_model_state_dict

        return {k: v.detach().cpu().contiguous() for k, v in get_peft_model_state_dict(self.model).items()}

    def _config_json(self) -> str:
        if self.full_finetune:
            return json.dumps({"crl_full_finetune": True, "arch": self.arch}, indent=2, sort_keys=True)
        cfg = self.model.peft_config["default"].to_dict()
        return json.dumps(cfg, indent=2, sort_keys=True, default=_json_default)

    def adapter_state(self) -> tuple[bytes, str]:
        """(adapter_model.safetensors bytes, adapter_config.json text) as PEFT saves them."""
        from safetensors.torch import save

        return save(self._state_dict()), self._config_json()

    def load_adapter_state(self, safetensors: bytes, config_json: str) -> None:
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
        mine = self.model.peft_config["default"]
        if cfg and (int(cfg.get("r", mine.r)) != mine.r
                    or sorted(cfg.get("target_modules") or []) != sorted(mine.target_modules)):
            raise ValueError(f"load_adapter_state: adapter config (r={cfg.get('r')}, targets="
                             f"{cfg.get('target_modules')}) does not match this policy's (r={mine.r}, "
                             f"targets={sorted(mine.target_modules)})")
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
        self.model.save_pretrained(str(directory))


def make(config: dict) -> VLAPolicy:
    """The factory named by ``policy.entry = "crl.policies.vla:make"``."""
    return VLAPolicy(config)
