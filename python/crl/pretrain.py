"""The base VLA: behaviour cloning on a few scripted-expert demonstrations per training task.

As in the paper (appendix "Experiment Setup"), the base is SFT on a small amount of in-domain
data so that its success on the training tasks is neither near 0 nor near 100 %: a few demos
per task, DART-style noise on the executed actions (the labels are the expert's clean actions,
so the data shows recoveries from near misses), and early stopping once the mean greedy
success over the training tasks reaches ``target`` (checked on a fixed set of initial states).
Everything is seeded: the same arguments give the same checkpoint.

    python -m crl.pretrain --suite tabletop --out .cache/base/tabletop-vla.pt
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from .policies.base import actions_to_tokens
from .policies import vla

# The base's recipe. Any change here (or in the config fields of :func:`base_key`) changes the
# checkpoint's file name (a short hash, see ``crl.policies.vla.base_path``): a stale base is
# never reused.
DEFAULTS = {"demos_per_task": 20, "steps": 1000, "seed": 0, "batch_size": 64, "lr": 2e-3,
            "noise": 0.1, "target": 0.5, "eval_every": 500, "eval_states": 8}
# Per-suite changes to DEFAULTS. Tabletop's place tasks share one scene, so the base must learn
# to read the instruction: that takes more demos and steps (measured, quickstart-size VLA, 16
# states: 40 demos x 6000 steps gave train mean 0.51 and held-out place-red-plate 0.50;
# session 2's 20 x 1000 on per-task layouts gave held-out 0). Its
# target 0.9 is not reached: it trains all the steps and keeps the best of the evaluations.
SUITE_RECIPES = {"tabletop": {"demos_per_task": 40, "steps": 6000, "eval_every": 2000, "target": 0.9}}
RECIPE_VERSION = 3   # 3: FiLM-conditioned CNN, tabletop's shared place scene and its own recipe


def recipe(suite: str) -> dict:
    """The pretraining arguments for ``suite``: DEFAULTS with the suite's changes."""
    return {**DEFAULTS, **SUITE_RECIPES.get(suite, {})}


def pretrain_tasks(config: dict, suite) -> tuple[list[str], list[str]]:
    """(tasks to behaviour-clone, held-out tasks): every training task of the suite plus the
    config's, minus the config's held-out tasks (so a quickstart with 3 training tasks still
    gets a base that saw all of the suite's training skills/colours/targets)."""
    held = list(config["suite"].get("held_out") or suite.held_out)
    train = list(dict.fromkeys(list(suite.train) + list(config["suite"].get("train") or [])))
    train = [t for t in train if t not in held and t != "flaky"]  # flaky: the fixture's fault task
    return train, held


def base_key(config: dict) -> dict:
    """Everything the base checkpoint depends on (hashed into its default file name)."""
    from .envs import get_suite

    s = config["suite"]
    train, _ = pretrain_tasks(config, get_suite(s["name"]))
    return {"v": RECIPE_VERSION, "recipe": recipe(s["name"]), "suite": s["name"],
            "image_size": int(s.get("image_size") or 64), "horizon": int(s.get("horizon") or 0),
            "train": sorted(train)}


def collect_demos(config: dict, tasks: list[str], demos_per_task: int, noise: float, seed: int,
                  progress=print) -> dict:
    """Expert rollouts (executed: expert + N(0, noise) on dims 0–5; labelled: the clean expert
    action) from initial states 0..demos_per_task-1 of each task; successful episodes only."""
    from .rl_loop import make_envs

    rng = np.random.default_rng(seed)
    cols = {"rgb": [], "proprio": [], "instruction": [], "tokens": [], "task": []}
    n_ok = 0
    for task in tasks:
        env = make_envs(config, task, 1)[0]
        for i in range(demos_per_task):
            obs = env.reset(seed + i, i)
            ep = {k: [] for k in cols}
            ok = False
            for _ in range(env.horizon):
                a = np.asarray(env.expert_action(), np.float32)
                ep["rgb"].append(obs["rgb"]); ep["proprio"].append(obs["proprio"])
                ep["instruction"].append(obs["instruction"]); ep["tokens"].append(actions_to_tokens(a))
                ep["task"].append(task)
                ex = a.copy()
                ex[:6] += rng.normal(0.0, noise, 6).astype(np.float32)
                obs, r, done, info = env.step(np.clip(ex, -1, 1))
                ok = ok or bool(info.get("success"))
                if done:
                    break
            if ok:
                n_ok += 1
                for k in cols:
                    cols[k].extend(ep[k])
        env.close()
    progress(f"[pretrain] demos: {n_ok}/{len(tasks) * demos_per_task} successful, {len(cols['tokens'])} steps")
    return {"rgb": np.stack(cols["rgb"]), "proprio": np.stack(cols["proprio"]).astype(np.float32),
            "instruction": cols["instruction"], "tokens": np.stack(cols["tokens"]).astype(np.int64),
            "task": cols["task"], "episodes": n_ok}


def evaluate_tasks(policy, config: dict, tasks: list[str], init_states, envs_cache: dict) -> dict:
    from .rl_loop import evaluate, make_envs

    out = {}
    for t in tasks:
        if t not in envs_cache:
            envs_cache[t] = make_envs(config, t, len(init_states))
        out[t] = evaluate(policy, envs_cache[t], init_states)
    return out


def pretrain(config: dict, out_path, demos_per_task: int = 10, steps: int = 1000, seed: int = 0,
             batch_size: int = 64, lr: float = 2e-3, noise: float = 0.1, target: float = 0.3,
             eval_every: int = 200, eval_states: int = 8, progress=print) -> dict:
    """Builds and saves the base VLA; returns a summary (success rates, steps, wall time)."""
    import torch
    import torch.nn.functional as F

    t0 = time.time()
    from .envs import get_suite

    suite = get_suite(config["suite"]["name"])
    train, held = pretrain_tasks(config, suite)
    torch.manual_seed(seed)
    data = collect_demos(config, train, demos_per_task, noise, seed, progress)
    n, p_dim = len(data["tokens"]), data["proprio"].shape[1]
    opts = {**vla.DEFAULT_OPTIONS, **vla.check_options(config["policy"].get("options"))}
    net = vla.VLANet(int(data["rgb"].shape[1]), p_dim, **opts)
    net.proprio_mean.copy_(torch.as_tensor(data["proprio"].mean(0)))
    net.proprio_std.copy_(torch.as_tensor(data["proprio"].std(0) + 1e-3))
    policy = vla.VLAPolicy({**config, "policy": {**config["policy"], "full_finetune": True}}, net=net)
    opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=1e-4)
    # linear warm-up, then cosine decay to 5 % (the last checkpoints are the least noisy)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: min(1.0, (s + 1) / 50) * (0.05 + 0.95 * 0.5 * (1 + np.cos(np.pi * min(s, steps) / steps))))
    gen = np.random.default_rng(seed)
    tokens = torch.as_tensor(data["tokens"])
    envs_cache: dict = {}
    states = list(range(eval_states))
    best = None
    history = []
    step = 0
    for step in range(1, steps + 1):
        idx = gen.integers(0, n, batch_size)
        obs = {"rgb": data["rgb"][idx], "proprio": data["proprio"][idx],
               "instruction": [data["instruction"][i] for i in idx]}
        net.train()
        logits = net(*vla.encode_obs(obs))
        loss = F.cross_entropy(logits.reshape(-1, net.n_bins), tokens[idx].reshape(-1))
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
        for e in envs:
            e.close()
    summary = {"suite": suite.name, "path": str(out_path), "steps": step, "demo_steps": n,
               "demos": data["episodes"], "params": sum(p.numel() for p in net.parameters()),
               "train_success": train_sr, "held_out_success": held_sr,
               "train_mean": float(np.mean(list(train_sr.values()))),
               "held_out_mean": float(np.mean(list(held_sr.values()))) if held_sr else None,
               "eval_states": eval_states, "history": history, "wall_s": round(time.time() - t0, 1),
               "args": {"demos_per_task": demos_per_task, "steps": steps, "seed": seed, "lr": lr,
                        "noise": noise, "target": target, "batch_size": batch_size}}
    vla.save_base(net, out_path, meta=summary)
    Path(str(out_path) + ".json").write_text(json.dumps(summary, indent=2))
    progress(f"[pretrain] saved {out_path}: train {summary['train_mean']:.3f}, held-out "
             f"{summary['held_out_mean']}, {summary['wall_s']} s")
    return summary


def ensure_base(config: dict, progress=print) -> str:
    """The base checkpoint's path (``policy.base`` or the default), built if missing."""
    path = vla.base_path(config)
    if not path.exists():
        progress(f"[pretrain] no base checkpoint at {path}: building it")
        pretrain(config, path, progress=progress, **recipe(config["suite"]["name"]))
    else:
        progress(f"[pretrain] base checkpoint {path} exists")
    return str(path)


def main(argv=None) -> None:
    import torch

    from .config import default_config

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
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    cfg = default_config(suite__name=a.suite)
    if a.image_size:
        cfg["suite"]["image_size"] = a.image_size
    elif a.suite == "fixture":
        cfg["suite"]["image_size"] = 16
    out = a.out or str(vla.default_base_path(a.suite))
    args = recipe(a.suite)
    for key, value in (("demos_per_task", a.demos), ("steps", a.steps), ("seed", a.seed), ("lr", a.lr),
                       ("noise", a.noise), ("target", a.target)):
        if value is not None:
            args[key] = value
    pretrain(cfg, out, **args)

if __name__ == "__main__":
    main()
