"""Episodes of a policy in a suite's simulators: building envs, lockstep rollouts, greedy
evaluation and scripted-expert demonstrations.

What the plain GRPO loop (:mod:`crl.rl_loop`), the base's pretraining (:mod:`crl.pretrain`),
the demonstration-based methods (``er``, ``sft``) and the analysis share; the distributed
system's actors run their episodes in Rust through :mod:`crl.host` instead.
"""
from __future__ import annotations

import numpy as np

from .envs import make
from .policies.base import actions_to_tokens, stack_obs


def make_envs(config: dict, task: str, k: int) -> list:
    """``k`` envs of ``task`` as the config sets them up (image size, horizon, perturbation)."""
    s = config["suite"]
    pert = (s.get("perturbations") or {}).get(task)
    return [make(s["name"], task, image_size=int(s.get("image_size") or 64),
                 horizon=int(s.get("horizon") or 0), perturbation=pert) for _ in range(k)]


def run_episodes(policy, envs: list, jobs: list[tuple[int, int]], greedy: bool, seed: int = 0,
                 record: bool = False) -> list[dict]:
    """Runs ``jobs`` = [(init_state, episode_seed), ...] on ``envs`` in waves of len(envs), all
    active envs stepped together with one batched ``policy.act``. Returns one dict per job:
    success, length, and with ``record`` the columns rgb/proprio/instruction/tokens/logp."""
    out: list[dict] = []
    call = 0
    for w0 in range(0, len(jobs), len(envs)):
        wave = jobs[w0:w0 + len(envs)]
        eps = []
        for env, (init, ep_seed) in zip(envs, wave):
            o = env.reset(int(ep_seed), int(init))
            eps.append({"init_state": int(init), "seed": int(ep_seed), "obs": o, "done": False,
                        "success": False, "length": 0, "return": 0.0,
                        "rgb": [], "proprio": [], "instruction": [], "tokens": [], "logp": []})
        while True:
            active = [i for i, e in enumerate(eps) if not e["done"]]
            if not active:
                break
            obs = stack_obs([eps[i]["obs"] for i in active])
            tokens, logp, actions = policy.act(obs, greedy, None if greedy else seed * 1_000_003 + call)
            call += 1
            for j, i in enumerate(active):
                e = eps[i]
                if record:
                    e["rgb"].append(obs["rgb"][j]); e["proprio"].append(obs["proprio"][j])
                    e["instruction"].append(obs["instruction"][j]); e["tokens"].append(tokens[j])
                    e["logp"].append(logp[j])
                e["obs"], r, done, info = envs[i].step(actions[j])
                e["return"] += float(r)
                e["length"] += 1
                e["success"] = e["success"] or bool(info.get("success", False))
                e["done"] = bool(done)
        for e in eps:
            del e["obs"], e["done"]
            out.append(e)
    return out


def evaluate(policy, envs: list, init_states, greedy: bool = True) -> float:
    """Greedy success rate over the given initial states."""
    eps = run_episodes(policy, envs, [(int(s), 0) for s in init_states], greedy)
    return float(np.mean([e["success"] for e in eps]))


def evaluate_tasks(policy, config: dict, tasks: list[str], init_states, envs_cache: dict) -> dict:
    """{task: greedy success over ``init_states``}, building each task's envs once into
    ``envs_cache`` (the caller closes them)."""
    out = {}
    for t in tasks:
        if t not in envs_cache:
            envs_cache[t] = make_envs(config, t, len(init_states))
        out[t] = evaluate(policy, envs_cache[t], init_states)
    return out


def collect_demos(config: dict, tasks: list[str], demos_per_task: int, noise: float, seed: int,
                  progress=print) -> dict:
    """Expert rollouts (executed: expert + N(0, noise) on dims 0–5; labelled: the clean expert
    action) from initial states 0..demos_per_task-1 of each task; successful episodes only."""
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
