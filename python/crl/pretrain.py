"""The base VLA: behaviour cloning on a few scripted-expert demonstrations per training task
(or on demonstration files, ``suite.demos``: :mod:`crl.demos`).

As in the paper (appendix "Experiment Setup"), the base is SFT on a small amount of in-domain
data so that its success on the training tasks is neither near 0 nor near 100 %: a few demos
per task, DART-style noise on the executed actions (the labels are the expert's clean actions,
so the data shows recoveries from near misses), and early stopping once the mean greedy
success over the training tasks reaches ``target`` (checked on a fixed set of initial states).
Each action head (``policy.head``) clones the same demonstrations with its own target and loss
(``policy.demo_targets``, ``policy.bc_loss``: cross-entropy of the tokens, of a chunk's tokens,
or π0's flow matching on a chunk of actions). Everything is seeded: the same arguments give the
same checkpoint. The recipe and the checkpoint's name are :mod:`crl.policies.checkpoint`'s; the
demonstrations and evaluations are :mod:`crl.rollout`'s.

    python -m crl.pretrain --suite tabletop --out .cache/base/tabletop-vla.pt
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import time
from pathlib import Path

import numpy as np

from .config import default_config
from .envs import get_suite
from .policies.base import obs_rows
from .policies.checkpoint import (DEFAULT_OPTIONS, HEADS, REPO_ROOT, base_path, building_bases, check_options,
                                  default_base_path, demos_fingerprint, demos_source, head_identity, head_options,
                                  pretrain_tasks, recipe, save_base, shipped_base)


def pretrain(config: dict, out_path, demos_per_task: int = 10, steps: int = 1000, seed: int = 0,
             batch_size: int = 64, lr: float = 2e-3, noise: float = 0.1, target: float = 0.3,
             eval_every: int = 200, eval_states: int = 8, progress=print) -> dict:
    """Builds and saves the base VLA; returns a summary (success rates, steps, wall time)."""
    # Imported here, not above: `learner pretrain` on a base that exists needs none of them.
    import torch

    from . import dynamo_first  # noqa: F401  (before any simulator: see the module)
    from .policies.vla import VLAPolicy
    from .policies.vla_net import VLANet
    from .rollout import collect_demos, evaluate_tasks

    t0 = time.time()
    suite = get_suite(config["suite"]["name"])
    train, held = pretrain_tasks(config, suite)
    torch.manual_seed(seed)
    data = collect_demos(config, train, demos_per_task, noise, seed, progress)
    n, p_dim = len(data["tokens"]), data["proprio"].shape[1]
    opts = {**DEFAULT_OPTIONS, **check_options(config["policy"].get("options"))}
    head = head_options(config)
    net = VLANet(int(data["rgb"].shape[1]), p_dim, **opts, head=head["head"], chunk=head["chunk"])
    net.proprio_mean.copy_(torch.as_tensor(data["proprio"].mean(0)))
    net.proprio_std.copy_(torch.as_tensor(data["proprio"].std(0) + 1e-3))
    policy = VLAPolicy({**config, "policy": {**config["policy"], "full_finetune": True}}, net=net)
    opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=1e-4)
    # linear warm-up, then cosine decay to 5 % (the last checkpoints are the least noisy)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: min(1.0, (s + 1) / 50) * (0.05 + 0.95 * 0.5 * (1 + np.cos(np.pi * min(s, steps) / steps))))
    gen = np.random.default_rng(seed)
    targets = policy.demo_targets(data)   # the head's: tokens, token chunks or action chunks
    envs_cache: dict = {}
    states = list(range(eval_states))
    best = None
    history = []
    step = 0
    for step in range(1, steps + 1):
        idx = gen.integers(0, n, batch_size)
        obs = obs_rows(data, idx)
        net.train()
        loss = policy.bc_loss(obs, targets[idx])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), 1.0)
        opt.step()
        sched.step()
        net.eval()
        if step % eval_every == 0 or step == steps:
            sr = evaluate_tasks(policy, config, train, states, envs_cache)
            mean = float(np.mean(list(sr.values())))
            history.append({"step": step, "loss": round(loss.item(), 4), "train_success": round(mean, 3)})
            progress(f"[pretrain] step {step}/{steps} loss {loss.item():.3f} greedy train success "
                     f"{mean:.3f} ({time.time() - t0:.0f} s) "
                     + " ".join(f"{t}={v:.2f}" for t, v in sr.items()))
            if best is None or mean > best[0]:  # keep the best checkpoint seen (early stopping)
                best = (mean, step, sr, {k: v.detach().clone() for k, v in net.state_dict().items()})
            if mean >= target:
                break
    _, step, train_sr, state = best
    net.load_state_dict(state)
    net.eval()
    held_sr = evaluate_tasks(policy, config, held, states, envs_cache)
    for envs in envs_cache.values():
        envs.close()
    summary = {"suite": suite.name, "path": str(out_path), "steps": step, "demo_steps": n,
               "demos": data["episodes"], "demos_from": _demos_from(config),
               "params": sum(p.numel() for p in net.parameters()),
               "train_success": train_sr, "held_out_success": held_sr,
               "train_mean": float(np.mean(list(train_sr.values()))),
               "held_out_mean": float(np.mean(list(held_sr.values()))) if held_sr else None,
               "eval_states": eval_states, "history": history, "wall_s": round(time.time() - t0, 1),
               "args": {"demos_per_task": demos_per_task, "steps": steps, "seed": seed, "lr": lr,
                        "noise": noise, "target": target, "batch_size": batch_size}}
    if head_identity(head):
        summary["head"] = head_identity(head)
    save_base(net, out_path, meta=summary)
    Path(str(out_path) + ".json").write_text(json.dumps(summary, indent=2))
    progress(f"[pretrain] saved {out_path}: train {summary['train_mean']:.3f}, held-out "
             f"{summary['held_out_mean']}, {summary['wall_s']} s")
    return summary


def _demos_from(config: dict):
    """Where the demonstrations came from: ``suite.demos`` (its path and fingerprint) or the
    suite's scripted expert."""
    src = demos_source(config)
    return {"path": str(src), "fingerprint": demos_fingerprint(src)} if src else "scripted expert"


def ensure_base(config: dict, progress=print) -> str:
    """The base checkpoint's path (``policy.base`` or the default): copied from the bases the
    checkout ships when one has its name, built if missing (``CRL_BUILD_BASE=1`` builds it
    even when one is shipped)."""
    path = base_path(config)
    shipped = None if building_bases() else shipped_base(path)
    if path.exists():
        progress(f"[pretrain] base checkpoint {path} exists")
    elif shipped is not None and not config["policy"].get("base"):
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + f".tmp{os.getpid()}")
        shutil.copyfile(shipped, tmp)
        os.replace(tmp, path)
        summary = Path(str(shipped) + ".json")
        if summary.exists():
            shutil.copyfile(summary, str(path) + ".json")
        progress(f"[pretrain] base checkpoint {path} copied from the checkout's {shipped.relative_to(REPO_ROOT)} "
                 "(CRL_BUILD_BASE=1 builds it instead)")
    else:
        progress(f"[pretrain] no base checkpoint at {path}: building it")
        pretrain(config, path, progress=progress, **recipe(config["suite"]["name"], config))
    return str(path)


def main(argv=None) -> None:
    """``python -m crl.pretrain``: builds a suite's base with its recipe (flags override it)."""
    ap = argparse.ArgumentParser(description="Behaviour-clone the base VLA on scripted demos.")
    ap.add_argument("--suite", default="tabletop")
    ap.add_argument("--out", default="", help="checkpoint path (default .cache/base/{suite}-vla.pt)")
    ap.add_argument("--demos", type=int, default=None, help="demos per training task (default: the suite's recipe)")
    ap.add_argument("--steps", type=int, default=None)
    ap.add_argument("--seed", type=int, default=None)
    ap.add_argument("--lr", type=float, default=None)
    ap.add_argument("--noise", type=float, default=None)
    ap.add_argument("--target", type=float, default=None)
    ap.add_argument("--image-size", type=int, default=0)
    ap.add_argument("--head", choices=HEADS, default="parallel", help="the action head (policy.head)")
    ap.add_argument("--chunk", type=int, default=0, help="policy.chunk (0: the head's default)")
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args(argv)
    import torch

    torch.set_num_threads(a.threads)
    cfg = default_config(suite__name=a.suite)
    cfg["policy"].update(head=a.head, chunk=a.chunk)
    if a.image_size:
        cfg["suite"]["image_size"] = a.image_size
    elif a.suite == "fixture":
        cfg["suite"]["image_size"] = 16
    out = a.out or str(default_base_path(a.suite, head=head_options(cfg)))
    args = recipe(a.suite)
    for key, value in (("demos_per_task", a.demos), ("steps", a.steps), ("seed", a.seed), ("lr", a.lr),
                       ("noise", a.noise), ("target", a.target)):
        if value is not None:
            args[key] = value
    pretrain(cfg, out, **args)


if __name__ == "__main__":
    main()
