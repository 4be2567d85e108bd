"""Benchmark: env steps per second of an actor against a bare Python loop over the same
environments and policy, per suite, side by side in one command.

    make bench-actor      # or: .venv/bin/python benches/actor_steps.py --suites tabletop,robosuite

Both run K environments of one task, episode after episode, from the same initial states,
acting with the suite's scripted expert (tabletop place-red-bowl, robosuite Lift;
random actions where a suite has no expert: LIBERO, ManiSkill PickCube); rendering on, at the image size given.
The actor goes through the Rust episode loop (a pyo3 call per env step, one batched policy
call per step, observations handed back as numpy arrays) in the suite's venv (`--python`);
the baseline is the loop a researcher would write in Python, run in the same venv.
Simulators are built before either clock starts. By default every suite whose venv exists
is measured (`make setup-robosuite`, `make setup-libero`, `make setup-maniskill`). Each suite runs
`--repeats` (5) pairs, interleaved and alternating which side goes first; prints each side's median
rate and their ratio per suite (the issue asks for >= 0.95).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

from bins import ROOT, crl_bin  # noqa: E402 (benches/ is the script directory)
sys.path.insert(0, str(ROOT / "python"))


# suite -> (its venv, its default task, the policy both sides act with: the scripted expert
# where the suite has one (random actions for LIBERO and ManiSkill); episodes and envs per
# repeat: robosuite renders ~15 frames/s here, LIBERO ~6 and takes 6-13 s to build an env)
SUITES = {
    "tabletop": (".venv", "place-red-bowl", "expert", 16, 8),
    "robosuite": (".venv-robosuite", "Lift", "expert", 8, 8),
    "libero_spatial": (".venv-libero", None, "random", 2, 2),
    "maniskill": (".venv-maniskill", "PickCube-v1", "random", 8, 8),
}


def bare_loop(suite: str, task: str, policy: str, episodes: int, k: int, image_size: int) -> float:
    """K envs of ``task`` stepped by the loop a researcher would write, episode after episode
    from initial states 0, 1, ..., an env starting the next episode as soon as its own ends (as
    the actor's slots do): env steps per second (envs built before the clock starts)."""
    import numpy as np
    from crl import envs

    pool = [envs.make(suite, task, image_size=image_size) for _ in range(k)]
    rng = np.random.default_rng(0)
    pending = iter(range(episodes))

    def start(env):
        """The next episode's first observation in ``env`` (None when none is left)."""
        j = next(pending, None)
        return None if j is None else env.reset(seed=j, init_state=j % 50)

    steps = 0
    t0 = time.perf_counter()
    obs = [start(env) for env in pool[:min(k, episodes)]]
    t = [0] * len(obs)
    while any(o is not None for o in obs):
        for i, o in enumerate(obs):
            if o is None:
                continue
            env = pool[i]
            _ = o["rgb"]   # what a policy would read
            a = env.expert_action() if policy == "expert" else rng.uniform(-1, 1, 7).astype(np.float32)
            o, r, done, info = env.step(a)
            steps += 1
            t[i] += 1
            if done or info["success"] or t[i] >= env.horizon:
                obs[i], t[i] = start(env), 0
            else:
                obs[i] = o
    dt = time.perf_counter() - t0
    for e in pool:
        e.close()
    return steps / dt


def bare(venv: Path, suite: str, task: str, policy: str, episodes: int, k: int, image_size: int) -> float:
    """The bare loop in a child of the suite's own venv."""
    out = subprocess.run([str(venv / "bin" / "python"), __file__, "--bare", "--suite", suite, "--task", task,
                          "--policy", policy, "--episodes", str(episodes), "--envs", str(k),
                          "--image-size", str(image_size)], capture_output=True, text=True, check=True)
    return float(out.stdout.strip().splitlines()[-1])


def actor(venv: Path, suite: str, task: str, policy: str, episodes: int, k: int, image_size: int) -> float:
    out = subprocess.run([crl_bin("actor"), "--python", str(venv),
                          "rollout", "--suite", suite, "--task", task, "--policy", policy,
                          "--episodes", str(episodes), "--envs", str(k), "--image-size", str(image_size), "--json"],
                         capture_output=True, text=True, check=True, env={**os.environ, "RUST_LOG": "warn"})
    # a simulator may print to stdout too (LIBERO does): the report is the last JSON line
    return json.loads([line for line in out.stdout.splitlines() if line.startswith("{")][-1])["steps_per_s"]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--suites", default=None,
                    help="comma-separated (default: tabletop and every other suite whose venv exists)")
    ap.add_argument("--suite", default="tabletop", help="with --bare: the suite")
    ap.add_argument("--task", default=None, help="default: the suite's (tabletop place-red-bowl, robosuite Lift)")
    ap.add_argument("--policy", default=None, help="with --bare: expert or random")
    ap.add_argument("--episodes", type=int, default=None, help="default: the suite's (tabletop 16, robosuite 8)")
    ap.add_argument("--envs", type=int, default=None, help="default: the suite's (8; LIBERO 2)")
    ap.add_argument("--image-size", type=int, default=64)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--bare", action="store_true", help="run only the bare loop here and print its steps/s")
    a = ap.parse_args()
    if a.bare:
        print(bare_loop(a.suite, a.task, a.policy, a.episodes or 16, a.envs or 8, a.image_size))
        return
    names = a.suites.split(",") if a.suites else [s for s, (v, *_) in SUITES.items() if (ROOT / v / "bin" / "python").exists()]
    out = {"bench": "actor_steps", "image_size": a.image_size, "suites": {}}
    for suite in names:
        venv_name, default_task, policy, episodes, k = SUITES[suite]
        venv, task, episodes, k = ROOT / venv_name, a.task or default_task, a.episodes or episodes, a.envs or k
        if task is None:
            task = subprocess.run([str(venv / "bin" / "python"), "-c", f"import sys; sys.path.insert(0, {str(ROOT / 'python')!r}); "
                                   f"from crl import envs; print(envs.get_suite({suite!r}).train[0])"],
                                  capture_output=True, text=True, check=True).stdout.strip().splitlines()[-1]
        rows = []
        for r in range(a.repeats):
            # interleaved, the side that goes first alternating, so that machine noise and
            # whatever one run leaves warm for the next hit both sides alike
            if r % 2 == 0:
                b = bare(venv, suite, task, policy, episodes, k, a.image_size)
                s = actor(venv, suite, task, policy, episodes, k, a.image_size)
            else:
                s = actor(venv, suite, task, policy, episodes, k, a.image_size)
                b = bare(venv, suite, task, policy, episodes, k, a.image_size)
            rows.append((b, s))
            print(f"{suite} {task} repeat {r + 1}: bare python loop {b:8.1f} steps/s   actor {s:8.1f} steps/s   ratio {s / b:.3f}", flush=True)
        bb = sorted(x[0] for x in rows)[len(rows) // 2]
        ss = sorted(x[1] for x in rows)[len(rows) // 2]
        out["suites"][suite] = {"task": task, "policy": policy, "episodes": episodes, "envs": k, "bare_steps_per_s": round(bb, 1),
                                "actor_steps_per_s": round(ss, 1), "ratio": round(ss / bb, 3)}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
