"""The default policy: the small VLA network of :mod:`crl.policies.vla_net` with PEFT LoRA
adapters, behind the :class:`~crl.policies.base.Policy` protocol, for each action head.

Token heads (``parallel``, ``ar``, ``chunked``): the policy distribution is
**softmax(logits / temperature)** everywhere (sampling in :meth:`VLAPolicy.act`, behaviour
log-probs, and the learner's :meth:`VLAPolicy.log_probs`), so that the ratio π/π_old is
exactly 1 for identical weights whatever ``grpo.temperature`` is. Greedy takes the argmax
(temperature does not change it; ar: the argmax given the greedy tokens before it) and
reports the log-prob of that token under the same distribution. The log-prob factors are one
per token: L = 7, or H·7 for a chunk.

Flow head (π0): S = ``policy.flow.steps`` Euler steps of the velocity field in π0's time
convention, x_τ = τ ε + (1 − τ) a, v ≈ ε − a, τ_k = 1 − k/S from τ_0 = 1 (x_0 = ε) to
τ_S = 0 (x_S, the chunk; executed as clip(x_S, −1, 1)). Greedy is the deterministic ODE
from x_0 = 0 (the prior's mean): x_{k+1} = x_k − v δ, δ = 1/S. Sampling is Flow-SDE
(RLinf's ``flow_sde``, rlinf/models/embodiment/openpi/openpi_action_model.py,
``sample_mean_var_val``): x_0 ~ N(0, I), then each step a Gaussian transition

    σ_k   = noise_level · sqrt(τ_k / (1 − τ_k))        (τ_1 in place of τ_0 = 1 below the bar)
    â     = x_k − v τ_k,   ε̂ = x_k + v (1 − τ_k)        (the predicted action and noise)
    μ_k   = â (1 − τ_{k+1}) + ε̂ (τ_{k+1} − σ_k² δ / (2 τ_k))
    x_{k+1} ~ N(μ_k, (sqrt(δ) σ_k)² I)

whose log-density (summed over the chunk's H·7 dimensions) is one log-prob factor: L = S.
The sample the learner gets back is the whole chain x_0..x_S. Temperature does not apply.

LoRA: ``peft.get_peft_model`` with ``policy.lora_rank`` / ``lora_alpha`` on
``policy.lora_targets`` (default: the trunk's linear layers and the head's). With
``policy.full_finetune`` every weight trains and the "adapter" is the whole state dict.
An actor builds the policy with ``acting_only=True``: the same LoRA forward and parameter
names from :mod:`crl.policies.lora`, without importing PEFT.

The network and checkpoint names are re-exported here (``from crl.policies.vla import
VLANet, base_path``), the module that ``policy.entry = "crl.policies.vla:make"`` names.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from .base import ACTION_DIM, demo_chunks, tokens_to_actions
from .checkpoint import (DEFAULT_OPTIONS, base_path, check_options, default_base_path, head_options,
                         save_base)
from .vla_net import MAX_WORDS, VLANet, encode_instruction, encode_obs, load_base_net

DEFAULT_TARGETS = ["qkv", "proj", "fc1", "fc2", "head", "flow_in", "flow_time", "flow_out"]


def _json_default(o):
    if isinstance(o, (set, frozenset)):
        return sorted(o)
    if hasattr(o, "value"):  # enums (TaskType, ...)
        return o.value
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _generator(seed: int | None, device) -> torch.Generator | None:
    """The torch.Generator of a seeded ``act`` (None: the global RNG)."""
    if seed is None:
        return None
    gen = torch.Generator(device=device)
    gen.manual_seed(int(seed) % (2**63))
    return gen


def row_seeds(seed, rows: int) -> list[int] | None:
    """The sampling seed of each row of an ``act`` batch. ``seed`` is None (the global RNG),
    a sequence of one seed per row (an actor's: each episode's own stream, so that what an
    episode samples does not depend on which other episodes share the call), or one int for
    the whole batch, row b then seeded with seed·1,000,003 + b."""
    if seed is None:
        return None
    if isinstance(seed, (int, np.integer)):
        return [int(seed) * 1_000_003 + b for b in range(rows)]
    seeds = [int(s) for s in seed]
    if len(seeds) != rows:
        raise ValueError(f"act: {len(seeds)} sampling seeds for a batch of {rows} rows: pass one per row")
    return seeds


def row_draws(seeds: list[int] | None, rows: int, shape: tuple, normal: bool, device) -> torch.Tensor:
    """[rows, *shape] draws, uniform on [0, 1) or standard normal, row b from a generator of
    its own seeded with seeds[b], so that a row's draws are the same whatever else is in the
    batch (seeds None: from the global RNG)."""
    draw = torch.randn if normal else torch.rand
    if seeds is None:
        return draw((rows, *shape), device=device)
    return torch.stack([draw(shape, generator=_generator(s, device), device=device) for s in seeds])


def categorical(probs: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """The index each row of ``probs`` [..., n] puts at the uniform ``u`` [...] by inverse
    CDF: the first bin whose cumulative mass exceeds u·(total mass), so a bin of zero mass is
    never drawn and a row's sample depends on its own probabilities and draw alone."""
    cdf = probs.cumsum(-1)
    return torch.searchsorted(cdf, (u * cdf[..., -1])[..., None], right=True)[..., 0].clamp_max(probs.shape[-1] - 1)


def _tensor(x, dtype, device) -> torch.Tensor:
    """A sample or target (numpy, list or torch on any device) as a torch tensor on ``device``."""
    return torch.as_tensor(x if torch.is_tensor(x) else np.asarray(x), dtype=dtype, device=device)


def flow_sde_schedule(steps: int, noise_level: float) -> tuple[list[float], list[float], list[float]]:
    """(τ_k for k = 0..S, σ_k and the transition std sqrt(δ)·σ_k for k < S) of Flow-SDE;
    noise_level 0 is the deterministic Euler ODE."""
    taus = [1.0 - k / steps for k in range(steps + 1)]
    sigmas = [noise_level * math.sqrt(taus[k] / (1.0 - (taus[1] if k == 0 else taus[k]))) for k in range(steps)]
    return taus, sigmas, [math.sqrt(1.0 / steps) * s for s in sigmas]


def flow_sde_mean(x: torch.Tensor, v: torch.Tensor, taus: list[float], sigma: float, k: int) -> torch.Tensor:
    """μ_k, the mean of x_{k+1} given x_k and the velocity there (σ_k = 0: the Euler step)."""
    t, t_next = taus[k], taus[k + 1]
    delta = t - t_next
    a_hat, eps_hat = x - v * t, x + v * (1.0 - t)
    return a_hat * (1.0 - t_next) + eps_hat * (t_next - sigma**2 * delta / (2.0 * t))


def gaussian_log_prob(x: torch.Tensor, mean: torch.Tensor, std: float) -> torch.Tensor:
    """log N(x; mean, std² I) summed over all but the batch dimension (0 where std = 0), in
    float64 so that the sum adds no rounding of its own to the learner's recomputation."""
    if std == 0.0:
        return torch.zeros(x.shape[0], device=x.device)
    z = (x.double() - mean.double()) / std
    return (-0.5 * z**2 - math.log(std) - 0.5 * math.log(2 * math.pi)).flatten(1).sum(1).float()


class VLAPolicy:
    """The :class:`~crl.policies.base.Policy` of a (LoRA-adapted) :class:`VLANet`."""

    def __init__(self, config: dict, net: VLANet | None = None, acting_only: bool = False):
        pol = config["policy"]
        self.options = check_options(pol.get("options"))
        heads = head_options(config)
        self.device = torch.device(pol.get("device") or "cpu")
        self.temperature = float(config.get("grpo", {}).get("temperature", 1.0) or 1.0)
        if self.temperature <= 0:
            raise ValueError(f"grpo.temperature = {self.temperature}: must be positive")
        self.base_path = base_path(config)
        if net is None:
            net = load_base_net(self.base_path, self.options, {"head": heads["head"], "chunk": heads["chunk"]})
        self.net = net   # the network itself, with the adapters' layers once they are injected
        # a network without action heads (crl.policies.hf's) is parallel: its forward gives the logits
        self.head, self.chunk = getattr(net, "head_kind", "parallel"), getattr(net, "chunk", 1)
        self.n_bins = net.n_bins
        self.flow_steps, self.noise_level = heads["steps"], heads["noise_level"]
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

    def _features(self, obs: dict):
        """The network's state of an observation batch, with gradients: what the ar decoder and
        the flow head's velocity field are conditioned on (a policy over another network, as
        :mod:`crl.policies.pi0`, gives its own)."""
        return self.net.features(*encode_obs(obs, self.device))

    # -- token heads
    def _raw_logits(self, obs: dict, sample=None) -> torch.Tensor:
        """The token heads' logits [B, L, n_bins] with gradients (ar: teacher-forced on ``sample``)."""
        if self.head == "flow":
            raise ValueError("policy.head = flow has no token distribution")
        inputs = encode_obs(obs, self.device)
        if self.head == "ar":
            if sample is None:
                raise ValueError("policy.head = ar: the distribution of token d depends on tokens < d; pass the tokens")
            tokens = _tensor(sample, torch.long, self.device).view(-1, ACTION_DIM)
            return self.model(*inputs, tokens=tokens)
        return self.model(*inputs)

    def dist_log_probs(self, obs: dict, sample=None) -> torch.Tensor:
        """log softmax(logits / temperature): [B, L, n_bins], with gradients (token heads; the
        ar head's given the tokens ``sample``)."""
        return torch.log_softmax(self._raw_logits(obs, sample).float() / self.temperature, dim=-1)

    def _sample_ar(self, obs: dict, greedy: bool, seeds) -> tuple[torch.Tensor, torch.Tensor]:
        """(tokens [B, 7], log-probs [B, 7]) decoded one token after another: one trunk pass,
        then 7 passes of the small causal decoder (token d sampled at row b's d-th draw)."""
        h = self._features(obs)
        tokens = torch.zeros(h.shape[0], ACTION_DIM, dtype=torch.long, device=h.device)
        logp = torch.zeros(h.shape[0], ACTION_DIM, device=h.device)
        u = None if greedy else row_draws(seeds, h.shape[0], (ACTION_DIM,), False, h.device)
        for d in range(ACTION_DIM):
            lp = torch.log_softmax(self.net.ar_logits(h, tokens)[:, d].float() / self.temperature, dim=-1)
            tok = lp.argmax(-1) if greedy else categorical(lp.exp(), u[:, d])
            tokens[:, d] = tok
            logp[:, d] = lp.gather(-1, tok[:, None])[:, 0]
        return tokens, logp

    # -- flow head
    def _flow_chain(self, obs: dict, greedy: bool, seeds) -> tuple[torch.Tensor, torch.Tensor]:
        """(the chain x_0..x_S [B, S+1, H, 7], its transitions' log-densities [B, S]): the
        Euler ODE from x_0 = 0 (greedy, log-probs 0) or Flow-SDE from x_0 ~ N(0, I), row b's
        S+1 noises drawn from its own stream."""
        h = self._features(obs)
        rows = np.atleast_2d(np.asarray(obs["proprio"])).shape[0]
        shape = (rows, self.chunk, ACTION_DIM)
        taus, sigmas, stds = flow_sde_schedule(self.flow_steps, 0.0 if greedy else self.noise_level)
        noise = None if greedy else row_draws(seeds, rows, (self.flow_steps + 1, *shape[1:]), True, self.device)
        x = torch.zeros(shape, device=self.device) if greedy else noise[:, 0]
        chain, logp = [x], []
        for k in range(self.flow_steps):
            mean = flow_sde_mean(x, self.net.velocity(h, x, taus[k]), taus, sigmas[k], k)
            x = mean if stds[k] == 0.0 else mean + stds[k] * noise[:, k + 1]
            chain.append(x)
            logp.append(gaussian_log_prob(x, mean, stds[k]))
        return torch.stack(chain, 1), torch.stack(logp, 1)

    def _flow_log_probs(self, obs: dict, sample) -> tuple[torch.Tensor, torch.Tensor]:
        """(log N(x_{k+1}; μ_θ(x_k), σ_k²) [B, S] with gradients, the transitions' entropy [B, S])."""
        chain = _tensor(sample, torch.float32, self.device)
        if chain.dim() != 4 or chain.shape[1] != self.flow_steps + 1:
            raise ValueError(f"policy.head = flow: the sample is the denoising chain [B, {self.flow_steps + 1}, "
                             f"{self.chunk}, {ACTION_DIM}], got {tuple(chain.shape)}")
        h = self._features(obs)
        taus, sigmas, stds = flow_sde_schedule(self.flow_steps, self.noise_level)
        logp = []
        for k in range(self.flow_steps):
            x = chain[:, k]
            mean = flow_sde_mean(x, self.net.velocity(h, x, taus[k]), taus, sigmas[k], k)
            logp.append(gaussian_log_prob(chain[:, k + 1], mean, stds[k]))
        d = self.chunk * ACTION_DIM
        ent = torch.tensor([d * (0.5 * math.log(2 * math.pi * math.e) + math.log(s)) if s > 0 else 0.0 for s in stds],
                           device=self.device)
        return torch.stack(logp, 1), ent.expand(chain.shape[0], -1)

    # -- the protocol
    def act(self, obs: dict, greedy: bool, seed=None):
        """(sample, behaviour log-probs [B, L], actions [B, H, 7]) for a batch: sampled or
        greedy. ``seed``: one per row, one for the batch, or None (:func:`row_seeds`). The
        sample is the tokens ([B, 7], chunked [B, H, 7]) or the flow's denoising chain
        [B, S+1, H, 7]."""
        with torch.no_grad():
            seeds = row_seeds(seed, np.atleast_2d(np.asarray(obs["proprio"])).shape[0])
            if self.head == "flow":
                chain, logp = self._flow_chain(obs, greedy, seeds)
                chain = chain.cpu().numpy().astype(np.float32)
                return chain, logp.cpu().numpy().astype(np.float32), np.clip(chain[:, -1], -1.0, 1.0)
            if self.head == "ar":
                tokens, logp = self._sample_ar(obs, greedy, seeds)
            else:
                logp_all = self.dist_log_probs(obs)
                if greedy:
                    tokens = logp_all.argmax(-1)
                else:
                    u = row_draws(seeds, logp_all.shape[0], logp_all.shape[1:2], False, logp_all.device)
                    tokens = categorical(logp_all.exp(), u)
                logp = logp_all.gather(-1, tokens[..., None])[..., 0]
        tokens = tokens.cpu().numpy().astype(np.int64)
        if self.head == "chunked":
            tokens = tokens.reshape(-1, self.chunk, ACTION_DIM)
        actions = tokens_to_actions(tokens, self.n_bins).reshape(-1, self.chunk, ACTION_DIM)
        return tokens, logp.cpu().numpy().astype(np.float32), actions

    def log_probs(self, obs: dict, sample) -> torch.Tensor:
        """The behaviour log-prob factors [B, L] of ``sample``, recomputed with gradients:
        what the GRPO loss differentiates."""
        return self.log_probs_entropy(obs, sample)[0]

    def log_probs_entropy(self, obs: dict, sample) -> tuple[torch.Tensor, torch.Tensor]:
        """(log-prob factors [B, L], the entropy of each factor's distribution [B, L]), with
        gradients (flow: the Gaussian transitions' closed-form entropy)."""
        if self.head == "flow":
            return self._flow_log_probs(obs, sample)
        logp_all = self.dist_log_probs(obs, sample) if self.head == "ar" else self.dist_log_probs(obs)
        t = _tensor(sample, torch.long, logp_all.device).view(logp_all.shape[:2])
        logp = logp_all.gather(-1, t[..., None])[..., 0]
        ent = -(logp_all.exp() * logp_all).sum(-1)
        return logp, ent

    def reference_log_probs(self, obs: dict, sample) -> torch.Tensor | None:
        """log π_base(sample|obs) with the adapter disabled (for a KL term); None without LoRA."""
        if self.full_finetune:
            return None
        if self.peft_config is None:
            raise RuntimeError("reference_log_probs needs the PEFT model: this policy was built acting_only")
        with torch.no_grad(), self.model.disable_adapter():
            return self.log_probs(obs, sample)

    def demo_targets(self, demos: dict) -> np.ndarray:
        """The head's supervised target per demo step: tokens [N, 7] (parallel, ar), the
        chunk's tokens [N, H, 7] (chunked) or its actions float32 [N, H, 7] (flow); a chunk is
        steps t..t+H-1 of t's episode, its last step repeated past the episode's end."""
        tokens = np.asarray(demos["tokens"], np.int64)
        if self.head in ("parallel", "ar"):
            return tokens
        if "episode" not in demos:
            raise KeyError(f"policy.head = {self.head}: demo_targets needs the demos' \"episode\" column "
                           "(episode index per step) to cut chunks at episode ends")
        chunks = demo_chunks(tokens, demos["episode"], self.chunk)
        return tokens_to_actions(chunks, self.n_bins) if self.head == "flow" else chunks

    def bc_loss(self, obs: dict, targets, seed: int | None = None) -> torch.Tensor:
        """The behaviour-cloning loss with gradients: cross-entropy of the raw logits (mean over
        tokens) for the token heads; π0's flow-matching loss for flow, ‖v_θ(x_τ, τ) − (ε − a)‖²
        (mean) at x_τ = τ ε + (1 − τ) a, τ ~ Beta(1.5, 1) (as π0: 0.001 + 0.999 τ), ε ~ N(0, I)."""
        if self.head == "flow":
            a = _tensor(targets, torch.float32, self.device)
            a = a.view(a.shape[0], self.chunk, ACTION_DIM)
            gen = _generator(seed, self.device)
            eps = torch.randn(a.shape, generator=gen, device=self.device)
            u = torch.rand(a.shape[0], generator=gen, device=self.device)
            tau = 0.001 + 0.999 * u ** (1.0 / 1.5)       # inverse CDF of Beta(1.5, 1): u^(1/1.5)
            t = tau[:, None, None]
            v = self.net.velocity(self._features(obs), t * eps + (1 - t) * a, tau)
            return F.mse_loss(v, eps - a)
        tokens = _tensor(targets, torch.long, self.device)
        logits = self._raw_logits(obs, tokens)
        return F.cross_entropy(logits.reshape(-1, self.n_bins), tokens.reshape(-1))

    def logits(self, obs: dict, sample=None) -> torch.Tensor:
        """The raw logits [B, L, n_bins] (no gradients) of a token head, for inspection."""
        with torch.no_grad():
            return self._raw_logits(obs, sample)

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
           "check_options", "default_base_path", "encode_instruction", "encode_obs", "flow_sde_mean",
           "flow_sde_schedule", "gaussian_log_prob", "head_options", "load_base_net", "make", "save_base"]
