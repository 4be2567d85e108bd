"""The GRPO trainer the Rust learner embeds (one object per learner process).

The Rust side forms groups, computes advantages (the same as :func:`crl.grpo.group_advantages`)
and calls, in this order: ``begin_stage``, ``update`` (many), ``adapter_state`` (after each
update, to publish a version), ``end_stage``; ``save_checkpoint`` / ``load_checkpoint`` to
resume. Every call is array-shaped; stats returned are plain floats/ints/bools/str.

Loss composition: ``loss = GRPO loss + Σ term(trainer, minibatch)`` over ``self.loss_terms``,
callables returning ``(tensor, {name: float})`` or ``None``; the continual-learning method
(``run.method``, :mod:`crl.methods`) is one of them, through its ``loss`` hook.

Optimizer: AdamW(lr, betas, eps, weight_decay) over the policy's trainable parameters (or the
method's ``param_groups``), re-created at the start of every new stage (a fresh Adam state per
task), kept across ``update`` calls and saved in checkpoints.
"""
from __future__ import annotations

import copy
import json
import logging
import math
import os
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from . import dynamo_first  # noqa: F401  (before any simulator: see the module)
from . import grpo, methods
from .policies import load_policy
from .policies.base import batch_obs, obs_rows

log = logging.getLogger("crl.trainer")

BATCH_KEYS = ("rgb", "proprio", "instruction", "tokens", "logp", "advantages", "episode", "task")


def batch_tensors(batch: dict, loss_agg: str = "episode_mean") -> tuple:
    """An update batch as the loss takes it: (obs, samples, behaviour log-probs, advantages,
    per-decision weights w_t of ``grpo.loss_agg``); the benchmark's plain loop uses the same
    conversion. Samples are long tokens, or a float denoising chain (the flow head)."""
    obs = batch_obs(batch)
    sample = np.asarray(batch["tokens"])
    tokens = torch.as_tensor(sample, dtype=torch.float32 if sample.dtype.kind == "f" else torch.long)
    logp_old = torch.as_tensor(np.asarray(batch["logp"], np.float32))
    adv = torch.as_tensor(np.asarray(batch["advantages"], np.float32))
    return obs, tokens, logp_old, adv, grpo.decision_weights(batch["episode"], loss_agg)


class Trainer:
    """The learner's policy, optimiser and continual-learning method, driven stage by stage."""

    def __init__(self, config: dict, run_dir: str):
        self.config = config
        self.run_dir = Path(run_dir)
        self.g = dict(config["grpo"])
        seed = int(config.get("run", {}).get("seed", 0))
        torch.manual_seed(seed)
        self.rng = np.random.default_rng(seed)
        self.policy = load_policy(config)
        self.version = 0
        self.stage = -1
        self.tasks: list[str] = []
        self.loss_terms: list[Callable] = []
        # Entropy and KL to the base are measured after each update for the loggers
        # (logging.backends) even when the loss does not use them.
        self.watched = bool(config.get("logging", {}).get("backends"))
        # The continual-learning method (run.method): its hooks are called at the task
        # boundaries, on every batch, in the loss and for the optimiser's parameter groups.
        self.method = methods.make(config)
        self.loss_terms.append(lambda trainer, mb: trainer.method.loss(trainer, mb))
        self.optimizer = self.make_optimizer()

    # -- optimiser
    def params(self) -> list[torch.nn.Parameter]:
        """The parameters the optimiser updates (and the gradient clip covers)."""
        return [p for _, p in self.policy.trainable_parameters()]

    def make_optimizer(self) -> torch.optim.Optimizer:
        """A fresh AdamW over the method's parameter groups, else over :meth:`params`."""
        g = self.g
        groups = self.method.param_groups(self) or self.params()
        return torch.optim.AdamW(groups, lr=float(g["lr"]), betas=tuple(float(b) for b in g["betas"]),
                                 eps=float(g["eps"]), weight_decay=float(g["weight_decay"]))

    # -- stages
    def begin_stage(self, stage: int, tasks: list[str]) -> None:
        """Starts training ``tasks``; a new stage gets the method's hook and a fresh optimiser."""
        new = stage != self.stage
        self.stage = int(stage)
        self.tasks = list(tasks)
        if new:
            self.method.begin_stage(self, self.stage, self.tasks)
            self.optimizer = self.make_optimizer()
        log.info("stage %d begins: tasks %s (policy version %d)", self.stage, self.tasks, self.version)

    def end_stage(self, stage: int, out_dir: str) -> None:
        """Saves the stage's adapter to ``out_dir`` and runs the method's end-of-stage hook."""
        if hasattr(self.method, "save_adapter"):
            self.method.save_adapter(self, out_dir)
        else:
            self.policy.save_adapter(out_dir)
        log.info("stage %d ends: adapter saved to %s", stage, out_dir)
        self.method.end_stage(self, stage, out_dir)

    def adapter_state(self) -> tuple[bytes, str]:
        """(safetensors bytes, config JSON) of the adapter actors should act with now."""
        if hasattr(self.method, "adapter_state"):
            return self.method.adapter_state(self)
        return self.policy.adapter_state()

    def adapter_meta(self) -> tuple[str, bytes]:
        """(adapter slot, deltas merged into the base) published with each version."""
        return self.method.adapter_meta(self)

    # -- the update
    @staticmethod
    def _check_batch(batch: dict) -> int:
        missing = [k for k in BATCH_KEYS if k not in batch]
        if missing:
            raise KeyError(f"update: batch lacks {', '.join(missing)}")
        n = len(batch["advantages"])
        for k in BATCH_KEYS:
            if len(batch[k]) != n:
                raise ValueError(f"update: batch[{k!r}] has {len(batch[k])} rows, advantages has {n}")
        return n

    def _skip(self, reason: str, snapshot, stats: dict) -> dict:
        params, opt_state = snapshot
        with torch.no_grad():
            for p, saved in zip(self.params(), params):
                p.copy_(saved)
        self.optimizer.load_state_dict(opt_state)
        self.optimizer.zero_grad(set_to_none=True)
        log.error("update skipped (version stays %d): %s", self.version, reason)
        stats.update(skipped=True, reason=reason, version=self.version)
        return stats

    def update(self, batch: dict) -> dict:
        """One GRPO update (epochs × minibatches) on a batch of steps; returns its stats. A
        non-finite batch, loss or gradient restores the weights and reports ``skipped``."""
        if not getattr(self.method, "rl", True):
            # sft learns from its demonstrations: the rollouts (possibly none, when every group
            # had equal rewards) are not used
            return self._supervised_update({"loss": 0.0, "grad_norm": 0.0, "steps": 0, "skipped": False,
                                            "reason": "", "version": self.version})
        n = self._check_batch(batch)
        stats = {"loss": 0.0, "clip_frac": 0.0, "approx_kl": 0.0, "grad_norm": 0.0, "steps": int(n),
                 "skipped": False, "reason": "", "version": self.version}
        if n == 0:
            stats.update(skipped=True, reason="empty batch")
            return stats
        g = self.g
        obs, tokens, logp_old, adv, weights = batch_tensors(batch, str(g.get("loss_agg") or "episode_mean"))
        self.method.observe(self, batch)
        if not (torch.isfinite(logp_old).all() and torch.isfinite(adv).all()):
            return self._skip("non-finite behaviour log-probs or advantages in the batch",
                              self._snapshot(), stats)
        kl_coef, ent_coef = float(g.get("kl", 0.0)), float(g.get("entropy", 0.0))
        logp_ref = None
        if kl_coef:
            logp_ref = self.policy.reference_log_probs(obs, tokens)
        steps = min(int(g.get("minibatches", 0)), n)
        mb = -(-n // steps) if steps else (int(g.get("minibatch", 0)) or n)
        micro = int(g.get("micro_batch", 0)) or mb
        snapshot = self._snapshot()
        totals = {"loss": 0.0, "clip_frac": 0.0, "approx_kl": 0.0, "grad_norm": 0.0}
        count = 0
        self.policy.model.train()
        try:
            for _epoch in range(max(1, int(g.get("epochs", 1)))):
                order = self.rng.permutation(n) if mb < n else np.arange(n)
                # grpo.minibatches: that many near-equal parts; else parts of grpo.minibatch
                parts = np.array_split(order, steps) if steps else [order[i:i + mb] for i in range(0, n, mb)]
                for k, idx in enumerate(parts):
                    self.optimizer.zero_grad(set_to_none=True)
                    # Gradient accumulation: micro-batch m's loss is scaled by its share of the
                    # minibatch's weight, so the summed gradients are the minibatch's.
                    w_mb = weights[torch.as_tensor(idx)].sum()
                    step_totals: dict[str, float] = {}
                    for m0 in range(0, len(idx), micro):
                        part = idx[m0:m0 + micro]
                        it = torch.as_tensor(part)
                        share = weights[it].sum() / w_mb
                        loss, s = self._minibatch_loss(obs_rows(obs, part), tokens[it], logp_old[it], adv[it],
                                                       weights[it], part, batch, kl_coef, ent_coef,
                                                       None if logp_ref is None else logp_ref[it])
                        if not torch.isfinite(loss):
                            return self._skip(f"non-finite loss ({loss.item()}) at epoch {_epoch}, "
                                              f"minibatch {k}", snapshot, stats)
                        (loss * share).backward()
                        for k, v in s.items():
                            step_totals[k] = step_totals.get(k, 0.0) + float(v) * float(share)
                    clip = float(g.get("grad_clip", 0.0)) or math.inf
                    gn = torch.nn.utils.clip_grad_norm_(self.params(), clip)
                    if not torch.isfinite(gn):
                        return self._skip(f"non-finite gradient norm ({gn.item()}) at epoch {_epoch}, "
                                          f"minibatch {k}", snapshot, stats)
                    self.optimizer.step()
                    for k, v in step_totals.items():
                        totals[k] = totals.get(k, 0.0) + v
                    totals["grad_norm"] += gn.item()
                    count += 1
        finally:
            self.policy.model.eval()
            self.optimizer.zero_grad(set_to_none=True)
        for k, v in totals.items():
            stats[k] = v / max(count, 1)
        if self.watched and count:
            stats.update({k: v for k, v in self._distribution_stats(obs, tokens, weights, mb).items() if k not in stats})
        self.version += 1
        stats["version"] = self.version
        return stats

    def _minibatch_loss(self, sub: dict, tokens, logp_old, adv, weights, idx, batch: dict, kl_coef: float,
                        ent_coef: float, logp_ref) -> tuple[torch.Tensor, dict]:
        """The GRPO loss of some decisions plus every loss term (the method's), and their stats
        as floats: loss, clip_frac, approx_kl, ratio (entropy, kl_ref when the loss has them)
        and each term's own."""
        if ent_coef:
            logp, ent = self.policy.log_probs_entropy(sub, tokens)
        else:
            logp, ent = self.policy.log_probs(sub, tokens), None
        loss, s = grpo.grpo_loss(logp, logp_old, adv, weights, float(self.g["clip_low"]),
                                 float(self.g["clip_high"]), kl_coef, logp_ref, ent, ent_coef)
        out = {k: float(v) for k, v in s.items()}
        for term in self.loss_terms:
            extra = term(self, {"obs": sub, "tokens": tokens, "index": idx, "batch": batch})
            if extra is None:
                continue
            value, extra_stats = extra
            loss = loss + value
            out.update({k: float(v) for k, v in extra_stats.items()})
        out["loss"] = float(loss.detach())
        return loss, out

    def _distribution_stats(self, obs: dict, tokens: torch.Tensor, weights: torch.Tensor, mb: int) -> dict:
        """The updated policy's entropy and its KL to the base (k3, adapter disabled; not for
        a full fine-tune) on the update's batch, averaged as the loss averages: what the
        loggers show when the loss itself does not compute them (``grpo.entropy`` and
        ``grpo.kl`` are 0). One forward pass (two with the base) over the batch, in
        minibatches, only when ``logging.backends`` is set."""
        if not hasattr(self.policy, "log_probs_entropy"):
            return {}  # a policy of your own that offers only the protocol's log_probs
        ent_sum, kl_sum, has_ref = 0.0, 0.0, hasattr(self.policy, "reference_log_probs")
        with torch.no_grad():
            for start in range(0, len(weights), mb):
                idx = np.arange(start, min(start + mb, len(weights)))
                sub, it = obs_rows(obs, idx), torch.as_tensor(idx)
                logp, ent = self.policy.log_probs_entropy(sub, tokens[it])
                share = weights[it].sum() / weights.sum()
                ent_sum += float(grpo.step_mean(ent, weights[it]) * share)
                ref = self.policy.reference_log_probs(sub, tokens[it]) if has_ref else None
                if ref is None:
                    has_ref = False
                else:
                    kl_sum += float(grpo.step_mean(grpo.kl_k3(logp, ref), weights[it]) * share)
        return {"entropy": ent_sum, **({"kl_ref": kl_sum} if has_ref else {})}

    def _supervised_update(self, stats: dict) -> dict:
        """The ``sft`` ablation's round: ``method.steps_per_update`` behaviour-cloning steps on
        the method's demonstrations in place of the GRPO loss (the rollouts are not used)."""
        snapshot = self._snapshot()
        total, gn_total, steps = 0.0, 0.0, int(self.method.steps_per_update)
        self.policy.model.train()
        try:
            for step in range(steps):
                loss, _ = self.method.supervised_loss(self)
                if not torch.isfinite(loss):
                    return self._skip(f"non-finite SFT loss ({loss.item()}) at step {step}", snapshot, stats)
                self.optimizer.zero_grad(set_to_none=True)
                loss.backward()
                gn = torch.nn.utils.clip_grad_norm_(self.params(), float(self.g.get("grad_clip", 0.0)) or math.inf)
                self.optimizer.step()
                total += loss.item()
                gn_total += gn.item()
        finally:
            self.policy.model.eval()
            self.optimizer.zero_grad(set_to_none=True)
        self.version += 1
        stats.update(loss=total / steps, sft_nll=total / steps, grad_norm=gn_total / steps,
                     sft_steps=steps, version=self.version)
        return stats

    def _snapshot(self):
        return ([p.detach().clone() for p in self.params()], copy.deepcopy(self.optimizer.state_dict()))

    # -- checkpoints
    def save_checkpoint(self, directory: str) -> None:
        """Adapter, optimiser, method state and counters, so that a run can resume."""
        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        self.policy.save_adapter(d / "adapter")
        for f in (d / "adapter").iterdir():
            _fsync(f)
        _fsync(d / "adapter")
        torch.save(self.optimizer.state_dict(), d / "optimizer.pt.tmp")
        _durable_replace(d / "optimizer.pt.tmp", d / "optimizer.pt")
        torch.save(self.method.state_dict(), d / "method.pt.tmp")
        _durable_replace(d / "method.pt.tmp", d / "method.pt")
        state = {"version": self.version, "stage": self.stage, "tasks": self.tasks,
                 "rng": self.rng.bit_generator.state}
        (d / "trainer.json.tmp").write_text(json.dumps(state))
        _durable_replace(d / "trainer.json.tmp", d / "trainer.json")  # written last: marks a complete checkpoint

    def load_checkpoint(self, directory: str) -> bool:
        """Resumes from :meth:`save_checkpoint`'s directory; False if it holds no complete one."""
        d = Path(directory)
        if not (d / "trainer.json").exists():
            return False
        state = json.loads((d / "trainer.json").read_text())
        a = d / "adapter"
        if (a / "adapter_model.safetensors").exists():
            data, cfg = (a / "adapter_model.safetensors").read_bytes(), (a / "adapter_config.json").read_text()
        else:
            data, cfg = (a / "model.safetensors").read_bytes(), (a / "crl_full_finetune.json").read_text()
        if (d / "method.pt").exists():
            self.method.load_state_dict(torch.load(d / "method.pt", weights_only=True))
            if hasattr(self.method, "apply_merged"):
                self.method.apply_merged(self)  # RETAIN: the base carries the merged deltas
        self.policy.load_adapter_state(data, cfg)
        if hasattr(self.method, "restore"):
            self.method.restore(self)   # DWE: every task's adapter, the active one selected
        self.optimizer = self.make_optimizer()
        self.optimizer.load_state_dict(torch.load(d / "optimizer.pt", weights_only=True))
        self.version = int(state["version"])
        self.stage = int(state["stage"])
        self.tasks = list(state.get("tasks", []))
        if "rng" in state:
            self.rng.bit_generator.state = state["rng"]
        log.info("resumed from %s: version %d, stage %d", d, self.version, self.stage)
        return True


def _fsync(path: Path) -> None:
    """Flushes a file's (or a directory's entries') bytes to the disk."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _durable_replace(tmp: Path, path: Path) -> None:
    """Renames ``tmp`` over ``path`` once its bytes are on disk, and makes the rename durable
    (the directory fsynced): after a crash a resume finds the old file or the new, never a torn one."""
    _fsync(tmp)
    os.replace(tmp, path)
    _fsync(path.parent)
