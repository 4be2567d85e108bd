"""Benchmark: one batched policy process per host against a policy in every actor, side by
side in one command: env steps/s and memory per env.

    make bench-policy-server    # or: .venv/bin/python benches/policy_server.py

The work is the quickstart's (tabletop at 32², its base VLA sampling). On a host of C cores,
C·K envs in total:

- **per-actor policy** (crl's layout): C processes, each pinned to its own core with one
  torch thread, stepping its K envs and calling its own copy of the policy on their batch;
- **policy server** (what GPU systems do): C simulator processes without torch, each pinned
  to its own core with K envs, send their observations to one policy process (C torch
  threads, unpinned), which batches whatever workers are waiting (all of them when they
  keep pace) into one forward and sends each its actions back.

Both run the same envs, policy and step count per env; rates are measured after a warm-up,
memory is the summed resident set (VmRSS) of every process of the layout, divided by C·K.
Prints each repeat and the medians as JSON.
"""
from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import sys
import time
from multiprocessing.connection import wait
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from quickstart_work import make_envs, policy, rss_mb, step_envs  # noqa: E402

def per_actor(core: int, task: str, k: int, warm: int, steps: int, out) -> None:
    """One actor: K envs and its own policy on one core."""
    os.sched_setaffinity(0, {core})
    from crl.policies.base import stack_obs

    pol = policy(1)
    pool, obs = make_envs(task, k)
    episode = list(range(k))
    for n in range(warm + steps):
        if n == warm:
            t0 = time.perf_counter()
            out.send(("started", os.getpid()))
        _, _, actions = pol.act(stack_obs(obs), greedy=False, seed=n)
        step_envs(pool, obs, actions[:, 0], episode)
    out.send(("done", k * steps / (time.perf_counter() - t0), rss_mb(os.getpid())))


def sim_worker(core: int, task: str, k: int, warm: int, steps: int, conn) -> None:
    """A simulator process without torch: K envs, observations out, actions in."""
    os.sched_setaffinity(0, {core})
    pool, obs = make_envs(task, k)
    episode = list(range(k))
    assert "torch" not in sys.modules
    for n in range(warm + steps):
        if n == warm:
            t0 = time.perf_counter()
        conn.send(obs)
        step_envs(pool, obs, conn.recv(), episode)
    conn.send(("done", k * steps / (time.perf_counter() - t0), rss_mb(os.getpid())))


def server(conns, threads: int, out) -> None:
    """The host's one policy process: batches the waiting workers' observations."""
    import numpy as np

    from crl.policies.base import stack_obs

    pol = policy(threads)
    out.send(("ready", os.getpid()))
    live, n = set(conns), 0
    while live:
        ready = wait(list(live))
        batch, sizes, who = [], [], []
        for c in ready:
            msg = c.recv()
            if isinstance(msg, tuple):   # ("done", rate, rss)
                out.send(msg)
                live.discard(c)
                continue
            batch.extend(msg)
            sizes.append(len(msg))
            who.append(c)
        if not batch:
            continue
        n += 1
        _, _, actions = pol.act(stack_obs(batch), greedy=False, seed=n)
        for c, part in zip(who, np.split(actions[:, 0], np.cumsum(sizes)[:-1])):
            c.send(part)
    out.send(("server", rss_mb(os.getpid())))


def run_per_actor(c: int, task: str, k: int, warm: int, steps: int) -> tuple[float, float]:
    ctx = mp.get_context("spawn")
    pipes = [ctx.Pipe() for _ in range(c)]
    procs = [ctx.Process(target=per_actor, args=(i, task, k, warm, steps, w)) for i, (_, w) in enumerate(pipes)]
    for p in procs:
        p.start()
    results = []
    for r, _ in pipes:
        while (m := r.recv())[0] != "done":
            pass
        results.append(m)
    for p in procs:
        p.join()
    return sum(m[1] for m in results), sum(m[2] for m in results) / (c * k)


def run_server(c: int, task: str, k: int, warm: int, steps: int) -> tuple[float, float]:
    ctx = mp.get_context("spawn")
    links = [ctx.Pipe() for _ in range(c)]
    out_r, out_w = ctx.Pipe()
    srv = ctx.Process(target=server, args=([a for a, _ in links], c, out_w))
    srv.start()
    assert out_r.recv()[0] == "ready"
    procs = [ctx.Process(target=sim_worker, args=(i, task, k, warm, steps, b)) for i, (_, b) in enumerate(links)]
    for p in procs:
        p.start()
    rates, rss = [], []
    while len(rates) < c or not rss or len(rss) < c + 1:
        m = out_r.recv()
        if m[0] == "done":
            rates.append(m[1])
            rss.append(m[2])
        elif m[0] == "server":
            rss.append(m[1])
    for p in [*procs, srv]:
        p.join()
    return sum(rates), sum(rss) / (c * k)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--task", default="push-red-left")
    ap.add_argument("--envs", type=int, default=8, help="envs per simulator process (K)")
    ap.add_argument("--steps", type=int, default=150, help="measured steps per env")
    ap.add_argument("--warmup", type=int, default=20)
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args()
    c = len(os.sched_getaffinity(0))
    ways = {f"per-actor policy ({c} x {a.envs} envs)": run_per_actor,
            f"policy server (1 policy, {c} simulators x {a.envs} envs)": run_server}
    rows: dict[str, list[tuple[float, float]]] = {k: [] for k in ways}
    for r in range(a.repeats):  # interleaved, so that machine noise hits both alike
        for name, way in ways.items():
            rows[name].append(way(c, a.task, a.envs, a.warmup, a.steps))
        print(f"repeat {r + 1}: " + "   ".join(f"{k}: {v[-1][0]:.1f} steps/s, {v[-1][1]:.0f} MB/env" for k, v in rows.items()),
              flush=True)
    med = {k: (sorted(x[0] for x in v)[len(v) // 2], sorted(x[1] for x in v)[len(v) // 2]) for k, v in rows.items()}
    (a_name, (a_rate, a_mem)), (b_name, (b_rate, b_mem)) = med.items()
    print(json.dumps({"bench": "policy_server", "cores": c, "envs": c * a.envs, "task": a.task,
                      "steps_per_s": {a_name: round(a_rate, 1), b_name: round(b_rate, 1)},
                      "mb_per_env": {a_name: round(a_mem, 1), b_name: round(b_mem, 1)},
                      "server_over_per_actor": {"steps_per_s": round(b_rate / a_rate, 3), "mb_per_env": round(b_mem / a_mem, 3)}}))


if __name__ == "__main__":
    main()
