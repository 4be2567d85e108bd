"""Benchmark: env steps per second of an actor (tabletop, rendering on, scripted policy)
against a bare Python loop over the same environments, side by side in one command.

    make bench-actor      # or: .venv/bin/python benches/actor_steps.py --episodes 16

Both run K environments of one task with the scripted expert, episode after episode, from
the same initial states; the actor goes through the Rust episode loop (a pyo3 call per env
step, one batched policy call per step, observations handed back as numpy arrays), the
baseline is the loop a researcher would write in Python. Simulators are built before either
clock starts. Prints both rates and their ratio (the issue asks for ≥ 0.95).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "python"))


def bare_loop(task: str, episodes: int, k: int, image_size: int) -> float:
    from crl import envs

    pool = [envs.make("tabletop", task, image_size=image_size) for _ in range(k)]
    steps = 0
    t0 = time.perf_counter()
    for start in range(0, episodes, k):
        live = []
        for i, env in enumerate(pool[: min(k, episodes - start)]):
            obs = env.reset(seed=start + i, init_state=(start + i) % 50)
            live.append((env, obs))
        active = list(range(len(live)))
        for _ in range(live[0][0].horizon):
            if not active:
                break
            frames = [live[i][1]["rgb"] for i in active]  # what a policy would read
            _ = frames
            still = []
            for i in active:
                env = live[i][0]
                obs, r, done, info = env.step(env.expert_action())
                live[i] = (env, obs)
                steps += 1
                if not (done or info["success"]):
                    still.append(i)
            active = still
    dt = time.perf_counter() - t0
    for e in pool:
        e.close()
    return steps / dt


def actor(task: str, episodes: int, k: int, image_size: int) -> float:
    out = subprocess.run([str(ROOT / "target/release/actor" if (ROOT / "target/release/actor").exists() else ROOT / "target/debug/actor"),
                          "rollout", "--suite", "tabletop", "--task", task, "--policy", "expert",
                          "--episodes", str(episodes), "--envs", str(k), "--image-size", str(image_size), "--json"],
                         capture_output=True, text=True, check=True, env={**os.environ, "RUST_LOG": "warn"})
    return json.loads(out.stdout)["steps_per_s"]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--task", default="place-red-bowl")
    ap.add_argument("--episodes", type=int, default=16)
    ap.add_argument("--envs", type=int, default=8)
    ap.add_argument("--image-size", type=int, default=64)
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args()
    rows = []
    for r in range(a.repeats):  # interleaved, so that machine noise hits both alike
        b = bare_loop(a.task, a.episodes, a.envs, a.image_size)
        s = actor(a.task, a.episodes, a.envs, a.image_size)
        rows.append((b, s))
        print(f"repeat {r + 1}: bare python loop {b:8.1f} steps/s   actor {s:8.1f} steps/s   ratio {s / b:.3f}", flush=True)
    bb = sorted(x[0] for x in rows)[len(rows) // 2]
    ss = sorted(x[1] for x in rows)[len(rows) // 2]
    print(json.dumps({"bench": "actor_steps", "task": a.task, "envs": a.envs, "image_size": a.image_size,
                      "bare_steps_per_s": round(bb, 1), "actor_steps_per_s": round(ss, 1), "ratio": round(ss / bb, 3)}))


if __name__ == "__main__":
    main()
