"""A plain-Python GRPO loop: K envs in lockstep, batched policy forward, groups of G rollouts
from one initial state, :class:`crl.trainer.Trainer` updates. It is the learning test's loop
and the single-process baseline a benchmark of the distributed system compares against.

    python -m crl.rl_loop --suite tabletop --task place-red-bowl --iters 12
"""
from __future__ import annotations

import argparse
import json
import logging
import time

import numpy as np
import torch

from . import grpo
from .config import default_config
from .pretrain import ensure_base
from .rollout import evaluate, make_envs, run_episodes
from .trainer import Trainer

log = logging.getLogger("crl.rl_loop")


def grpo_batch(episodes: list[dict], group_size: int) -> tuple[dict, dict]:
    """The trainer's batch from consecutive groups of ``group_size`` episodes (one initial
    state each), with per-step advantages = the episode's group advantage."""
    cols = {k: [] for k in ("rgb", "proprio", "instruction", "tokens", "logp", "advantages", "episode", "task")}
    n_zero = 0
    for g0 in range(0, len(episodes), group_size):
        group = episodes[g0:g0 + group_size]
        returns = [e["return"] for e in group]
        n_zero += grpo.zero_variance(returns)
        adv = grpo.group_advantages(returns)
        for j, (a, e) in enumerate(zip(adv, group)):
            if a == 0.0:
                continue  # no signal; skip the compute
            idx = g0 + j
            t = len(e["tokens"])   # decisions: a chunk is one row
            cols["rgb"].extend(e["rgb"]); cols["proprio"].extend(e["proprio"])
            cols["instruction"].extend(e["instruction"]); cols["tokens"].extend(e["tokens"])
            cols["logp"].extend(e["logp"]); cols["advantages"].extend([a] * t)
            cols["episode"].extend([idx] * t); cols["task"].extend([e.get("task", "")] * t)
    info = {"groups": len(episodes) // group_size, "zero_variance_groups": n_zero,
            "success": float(np.mean([e["success"] for e in episodes]))}
    if not cols["advantages"]:
        return {}, info
    batch = {"rgb": np.stack(cols["rgb"]), "proprio": np.stack(cols["proprio"]).astype(np.float32),
             "instruction": cols["instruction"], "tokens": np.stack(cols["tokens"]),
             "logp": np.stack(cols["logp"]).astype(np.float32),
             "advantages": np.asarray(cols["advantages"], np.float32),
             "episode": np.asarray(cols["episode"], np.int64), "task": cols["task"]}
    return batch, info


def train_task(config: dict, task: str, init_states, iters: int, trainer=None, envs=None,
               eval_every: int = 0, time_limit_s: float = 0.0, run_dir: str = "/tmp/crl-rl-loop",
               progress=print, processes: int = 1) -> dict:
    """GRPO on ``task``: each iteration draws ``groups_per_update`` initial states from
    ``init_states`` and G rollouts of each, then one ``Trainer.update``. Returns a history.
    Without ``envs``, builds them (in ``processes`` worker processes when > 1) and frees them."""
    g = config["grpo"]
    trainer = trainer or Trainer(config, run_dir)
    trainer.begin_stage(0, [task])
    own_envs = envs is None
    if own_envs:
        envs = make_envs(config, task, min(int(g["group_size"]) * int(g["groups_per_update"]), 32), processes)
    try:
        return _train(config, task, init_states, iters, trainer, envs, eval_every, time_limit_s, progress)
    finally:
        if own_envs:
            envs.close()


def _train(config, task, init_states, iters, trainer, envs, eval_every, time_limit_s, progress) -> dict:
    """:func:`train_task`'s loop over built envs."""
    G, n_groups = int(config["grpo"]["group_size"]), int(config["grpo"]["groups_per_update"])
    rng = np.random.default_rng(int(config["run"]["seed"]))
    init_states = list(init_states)
    t0 = time.time()
    before = evaluate(trainer.policy, envs, init_states)
    hist = {"before": before, "iters": [], "evals": [(0, before)]}
    progress(f"[rl] {task}: greedy success before {before:.3f} on {len(init_states)} states")
    for it in range(1, iters + 1):
        starts = rng.choice(init_states, size=n_groups, replace=n_groups > len(init_states))
        jobs = [(int(s), int(rng.integers(2**31))) for s in starts for _ in range(G)]
        eps = run_episodes(trainer.policy, envs, jobs, greedy=False, record=True)
        for e in eps:
            e["task"] = task
        batch, info = grpo_batch(eps, G)
        stats = trainer.update(batch) if batch else {"skipped": True, "reason": "no signal"}
        row = {"iter": it, "t": round(time.time() - t0, 1), **info,
               **{k: v for k, v in stats.items() if k in ("loss", "clip_frac", "approx_kl", "grad_norm", "steps", "skipped")}}
        if eval_every and it % eval_every == 0:
            row["eval"] = evaluate(trainer.policy, envs, init_states)
            hist["evals"].append((it, row["eval"]))
        hist["iters"].append(row)
        progress("[rl] " + json.dumps(row))
        if time_limit_s and time.time() - t0 > time_limit_s:
            break
    hist["after"] = evaluate(trainer.policy, envs, init_states)
    hist["wall_s"] = time.time() - t0
    progress(f"[rl] {task}: greedy success after {hist['after']:.3f} ({hist['wall_s']:.0f} s)")
    return hist


def main(argv=None) -> None:
    """``python -m crl.rl_loop``: GRPO on one task from the suite's base (built if missing)."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--suite", default="tabletop")
    ap.add_argument("--task", required=True)
    ap.add_argument("--iters", type=int, default=12)
    ap.add_argument("--states", type=int, default=16, help="fixed initial states 0..N-1")
    ap.add_argument("--lr", type=float, default=3e-4)
    ap.add_argument("--groups", type=int, default=8)
    ap.add_argument("--epochs", type=int, default=1)
    ap.add_argument("--temperature", type=float, default=1.0)
    ap.add_argument("--eval-every", type=int, default=4)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--processes", type=int, default=1, help="env worker processes (1: envs in this process)")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    cfg = default_config(suite__name=a.suite, grpo__lr=a.lr, grpo__groups_per_update=a.groups,
                         grpo__epochs=a.epochs, grpo__temperature=a.temperature, run__seed=a.seed)
    ensure_base(cfg)
    train_task(cfg, a.task, range(a.states), a.iters, eval_every=a.eval_every, processes=a.processes)


if __name__ == "__main__":
    main()
