"""The default small vision-language-action network (no adapters: :mod:`crl.policies.vla`
wraps it with PEFT LoRA).

Architecture (~2.2 M parameters at the defaults, width 160 / depth 4 / heads 4)::

    rgb [B,H,W,3] ─ CNN (3 convs, /4, FiLM) ─┬─ adaptive pool 4×4 → 16 image tokens
                                             └─ spatial softmax → 1 keypoint token
    instruction ─ ≤12 words → hashed char-trigram EmbeddingBag (unseen words OK) → mean
                  ├─ 1 instruction token (a bag of words)
                  └─ FiLM: per-channel (1 + γ, β) of convs 2 and 3
    proprio [B,P] ─ normalised → 1 proprio token
    [ACT] + image + keypoint + proprio + instruction ─ pre-LN transformer (depth blocks:
        qkv, proj, fc1, fc2 linears) ─ [ACT] output h ─ the action head (``policy.head``)

The action heads read h (one trunk forward per decision):

- ``parallel`` (default): Linear(width, 7·256), the 7 tokens of one action decoded at once.
- ``ar`` (OpenVLA): the 7 tokens one after another. Position d of a one-block causal decoder
  (``ar_block``) sees h, its dimension's embedding and the token of dimension d − 1, so its
  logits (``head``: Linear(width, 256), shared) depend on tokens < d only; teacher-forced, the
  7 positions are one pass.
- ``chunked`` (OpenVLA-OFT): Linear(width, H·7·256), H = ``chunk`` future actions of 7
  tokens, all decoded at once.
- ``flow`` (π0): a velocity field v_θ(x_τ, τ, h) over a chunk of H continuous actions
  x ∈ R^{H×7}: ``flow_in`` (x) + ``flow_time`` (π0's sine-cosine embedding of τ) + h, two
  residual MLP blocks (fc1, fc2), ``flow_out``. Its sampler (Euler ODE, Flow-SDE) is the
  policy's: :mod:`crl.policies.vla`.

FiLM (Perez et al. 2018, as in BC-Z / RT-1) lets the instruction choose what the CNN and its
keypoints look at: "red cube" and "plate" pick channels, so a new combination of known words
finds its objects in a known scene (``policy.options.film = false`` turns it off; it starts as
the identity: γ = β = 0). The trunk sees the instruction as one bag-of-words token, the mean of
its word embeddings, for the same reason: a held-out sentence made of training words is then
close to the training sentences' tokens, where one token per word would let the trunk read
each training sentence as a whole.

``policy.options.trunk = "mlp"`` is the paper's small-policy ablation ("a small CNN policy
with an MLP head", appendix "Ablation setup"): the same CNN, keypoints, proprio and
instruction features, concatenated (words averaged) into a two-layer MLP (fc1, fc2) and the
same head: no attention, no token sequence. ``depth`` and ``heads`` are unused there.
"""
from __future__ import annotations

import re
import zlib
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from .base import ACTION_DIM, N_BINS
from .checkpoint import TRUNKS, resolve_head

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
    """Pre-LN transformer block with plain nn.Linear layers (LoRA targets qkv/proj/fc1/fc2);
    ``causal``: position i attends to positions ≤ i (the ar head's decoder)."""

    def __init__(self, width: int, heads: int, causal: bool = False):
        super().__init__()
        self.heads = heads
        self.causal = causal
        self.ln1 = nn.LayerNorm(width)
        self.qkv = nn.Linear(width, 3 * width)
        self.proj = nn.Linear(width, width)
        self.ln2 = nn.LayerNorm(width)
        self.fc1 = nn.Linear(width, 4 * width)
        self.fc2 = nn.Linear(4 * width, width)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Self-attention then MLP, each on the layer-normed input and added back."""
        b, l, w = x.shape
        q, k, v = self.qkv(self.ln1(x)).view(b, l, 3, self.heads, w // self.heads).permute(2, 0, 3, 1, 4)
        y = F.scaled_dot_product_attention(q, k, v, is_causal=self.causal)
        x = x + self.proj(y.transpose(1, 2).reshape(b, l, w))
        return x + self.fc2(F.gelu(self.fc1(self.ln2(x))))


class FlowBlock(nn.Module):
    """A pre-LN residual MLP block of the flow head's velocity field."""

    def __init__(self, width: int):
        super().__init__()
        self.ln = nn.LayerNorm(width)
        self.fc1 = nn.Linear(width, 4 * width)
        self.fc2 = nn.Linear(4 * width, width)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        """z + MLP(LN(z))."""
        return z + self.fc2(F.gelu(self.fc1(self.ln(z))))


def time_embedding(tau: torch.Tensor, dim: int, min_period: float = 4e-3, max_period: float = 4.0) -> torch.Tensor:
    """π0's sine-cosine embedding of the flow time τ [B] → [B, 2·(dim // 2)]."""
    frac = torch.linspace(0.0, 1.0, dim // 2, device=tau.device, dtype=torch.float32)
    period = min_period * (max_period / min_period) ** frac
    arg = tau.float()[:, None] * (2 * np.pi / period)[None]
    return torch.cat([torch.sin(arg), torch.cos(arg)], dim=-1)


class VLANet(nn.Module):
    """The base network: observation → h [B, width] → the action head's outputs (token logits
    [B, L, n_bins], or the flow head's velocity [B, H, 7])."""

    def __init__(self, image_size: int, proprio_dim: int, width: int = 160, depth: int = 4,
                 heads: int = 4, n_bins: int = N_BINS, buckets: int = BUCKETS, trunk: str = "transformer",
                 film: bool = False, head: str = "parallel", chunk: int = 0):
        super().__init__()
        if trunk not in TRUNKS:
            raise ValueError(f"policy.options.trunk = {trunk!r}: expected one of {', '.join(TRUNKS)}")
        if trunk == "transformer" and width % heads:
            raise ValueError(f"policy.options: width {width} is not divisible by heads {heads}")
        head, chunk = resolve_head(head, int(chunk or 0))
        if head == "ar" and width % heads:
            raise ValueError(f"policy.options: width {width} is not divisible by heads {heads} (the ar decoder)")
        self.arch = dict(image_size=image_size, proprio_dim=proprio_dim, width=width, depth=depth,
                         heads=heads, n_bins=n_bins, buckets=buckets, trunk=trunk, film=bool(film))
        if head != "parallel":   # a parallel base's arch (and file) is that of a net without head options
            self.arch.update(head=head, chunk=chunk)
        self.trunk = trunk
        self.n_bins = n_bins
        self.head_kind, self.chunk = head, chunk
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
        if head in ("parallel", "chunked"):
            self.head = nn.Linear(width, chunk * ACTION_DIM * n_bins)
        elif head == "ar":
            self.head = nn.Linear(width, n_bins)
        nn.init.normal_(self.words.weight, std=0.1)
        if head == "ar":
            self.ar_embed = nn.Embedding((ACTION_DIM - 1) * n_bins, width)   # token of dimension d − 1
            self.ar_pos = nn.Parameter(torch.randn(1, ACTION_DIM, width) * 0.02)
            self.ar_block = Block(width, heads, causal=True)
            self.ar_ln = nn.LayerNorm(width)
            nn.init.normal_(self.ar_embed.weight, std=0.02)
        elif head == "flow":
            d = chunk * ACTION_DIM
            self.flow_in = nn.Linear(d, width)
            self.flow_time = nn.Linear(2 * (width // 2), width)
            self.flow_blocks = nn.ModuleList([FlowBlock(width) for _ in range(2)])
            self.flow_ln = nn.LayerNorm(width)
            self.flow_out = nn.Linear(width, d)

    def features(self, rgb: torch.Tensor, proprio: torch.Tensor, word_ids: torch.Tensor,
                 word_offsets: torch.Tensor, word_keep: torch.Tensor) -> torch.Tensor:
        """h [B, width], the trunk's [ACT] output that every head reads. rgb uint8 [B,H,W,3];
        proprio [B,P]; word_ids/offsets: EmbeddingBag input for B·MAX_WORDS bags (padding bags
        empty); word_keep bool [B, MAX_WORDS]."""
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
            return self.ln_f(self.fc2(F.gelu(self.fc1(h))))               # [B, width]
        tokens = torch.cat([self.act_token.expand(b, -1, -1), self.grid_in(grid),
                            self.kp_in(kp)[:, None], self.proprio_in(p)[:, None], instr[:, None]], dim=1)
        tokens = tokens + self.pos
        for blk in self.blocks:
            tokens = blk(tokens)
        return self.ln_f(tokens[:, 0])

    def forward(self, rgb: torch.Tensor, proprio: torch.Tensor, word_ids: torch.Tensor,
                word_offsets: torch.Tensor, word_keep: torch.Tensor,
                tokens: torch.Tensor | None = None) -> torch.Tensor:
        """The token heads' logits [B, L, n_bins]: L = 7 (parallel; ar, teacher-forced on
        ``tokens`` int64 [B, 7]) or H·7 (chunked, action-major). The flow head has no logits:
        :meth:`features` and :meth:`velocity`."""
        h = self.features(rgb, proprio, word_ids, word_offsets, word_keep)
        if self.head_kind == "ar":
            if tokens is None:
                raise ValueError("the ar head's logits are conditioned on the tokens: pass tokens [B, 7]")
            return self.ar_logits(h, tokens)
        if self.head_kind == "flow":
            raise ValueError("the flow head has no logits: use features() and velocity()")
        return self.head(h).view(h.shape[0], -1, self.n_bins)

    def ar_logits(self, h: torch.Tensor, tokens: torch.Tensor) -> torch.Tensor:
        """logits [B, 7, n_bins] of token d given h and tokens < d (token 6 is never read)."""
        offsets = torch.arange(ACTION_DIM - 1, device=h.device) * self.n_bins
        prev = self.ar_embed(tokens[:, :-1].long() + offsets)                  # [B, 6, width]
        x = h[:, None] + self.ar_pos
        x = torch.cat([x[:, :1], x[:, 1:] + prev], dim=1)
        return self.head(self.ar_ln(self.ar_block(x)))

    def velocity(self, h: torch.Tensor, x: torch.Tensor, tau) -> torch.Tensor:
        """v_θ(x_τ, τ, obs) [B, H, 7] of the flow head at x [B, H, 7] and time τ (a float or [B])."""
        b = x.shape[0]
        t = torch.as_tensor(tau, dtype=torch.float32, device=x.device).expand(b)
        z = h + self.flow_in(x.reshape(b, -1)) + self.flow_time(time_embedding(t, h.shape[1]))
        for blk in self.flow_blocks:
            z = blk(z)
        return self.flow_out(self.flow_ln(z)).view(b, self.chunk, ACTION_DIM)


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
def load_base_net(path, options: dict | None = None, head: dict | None = None) -> VLANet:
    """A fresh base network with the weights of checkpoint ``path`` (no adapters); ``options``
    and ``head`` (:func:`~crl.policies.checkpoint.head_options`), when given, must be its own."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(
            f"base VLA checkpoint {path} does not exist: build it with `learner pretrain` "
            f"(or `python -m crl.pretrain --suite SUITE --out {path}`)")
    ckpt = torch.load(path, map_location="cpu", weights_only=True)
    if "film" not in ckpt["arch"]:   # the per-word-token network without FiLM: another shape
        raise ValueError(f"base checkpoint {path} was built by an older crl (one token per word, no "
                         f"FiLM) and does not fit this network; rebuild it with `learner pretrain`")
    arch = dict(ckpt["arch"])
    for k, v in (options or {}).items():
        if arch.get(k) != v:
            raise ValueError(f"policy.options.{k} = {v} but base checkpoint {path} has {k} = "
                             f"{arch.get(k)}; rebuild the base with `learner pretrain`")
    have = {"head": arch.get("head", "parallel"), "chunk": arch.get("chunk", 1)}
    for k, v in (head or {}).items():
        if k in have and have[k] != v:
            raise ValueError(f"policy.{k} = {v} but base checkpoint {path} has {k} = {have[k]}; "
                             f"rebuild the base with `learner pretrain`")
    net = VLANet(**arch)
    net.load_state_dict(ckpt["state_dict"])
    net.eval()
    return net


__all__ = ["BUCKETS", "Block", "FlowBlock", "MAX_WORDS", "VLANet", "encode_instruction", "encode_obs",
           "load_base_net", "time_embedding"]
