"""Benchmark: env steps per second of N actors on one host, with and without shares of the
cores, against one actor, side by side in one command.

    make bench-cores      # or: .venv/bin/python benches/cores.py --episodes 32

The work is the quickstart's (tabletop at 32², its base VLA sampling, `actor rollout
--policy model`). Three ways to spend the host's C cores on it:

- one actor with C·K envs, no thread settings;
- C actors with K envs each at once, started by hand with no thread settings (each claims
  a core of its own and pins itself: `runtime::cores::share_host`);
- C actors with K envs each at once, each pinned to its own core with `taskset` and
  `--threads 1` (what the coordinator gives its local actors).

Rates are each actor's own steps/s (simulators and policy built before its clock starts),
summed over the actors running at once. Prints each repeat and the medians as JSON.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

from bins import ROOT, crl_bin  # noqa: E402 (benches/ is the script directory)


def rollouts(n: int, envs: int, episodes: int, pinned: bool, task: str) -> float:
    """Total steps/s of `n` `actor rollout` processes started together."""
    cpus = sorted(os.sched_getaffinity(0))
    procs = []
    for k in range(n):
        cmd = [crl_bin("actor")]
        if pinned:
            cmd = ["taskset", "-c", str(cpus[k % len(cpus)]), *cmd, "--threads", "1"]
        cmd += ["--config", str(ROOT / "configs/quickstart.toml"), "rollout", "--suite", "tabletop", "--task", task,
                "--policy", "model", "--sample", "--episodes", str(episodes), "--envs", str(envs), "--image-size", "32",
                "--seed", str(k), "--json"]
        procs.append(subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, env={**os.environ, "RUST_LOG": "warn"}))
    rates = []
    for p in procs:
        out, _ = p.communicate()
        if p.returncode != 0:
            sys.exit(f"actor rollout exited with {p.returncode}")
        rates.append(json.loads(out)["steps_per_s"])
    return sum(rates)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--task", default="push-red-left")
    ap.add_argument("--episodes", type=int, default=32, help="episodes per actor")
    ap.add_argument("--envs", type=int, default=8, help="envs per actor when several run (K)")
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args()
    c = len(os.sched_getaffinity(0))
    ways = {
        f"1 actor x {c * a.envs} envs": lambda: rollouts(1, c * a.envs, c * a.episodes, False, a.task),
        f"{c} actors x {a.envs} envs, default threads": lambda: rollouts(c, a.envs, a.episodes, False, a.task),
        f"{c} actors x {a.envs} envs, one core each": lambda: rollouts(c, a.envs, a.episodes, True, a.task),
    }
    rows: dict[str, list[float]] = {k: [] for k in ways}
    for r in range(a.repeats):  # interleaved, so that machine noise hits every way alike
        for name, run in ways.items():
            rows[name].append(run())
        print(f"repeat {r + 1}: " + "   ".join(f"{k}: {v[-1]:.1f}" for k, v in rows.items()), flush=True)
    med = {k: sorted(v)[len(v) // 2] for k, v in rows.items()}
    one = next(iter(med.values()))
    print(json.dumps({"bench": "cores", "cores": c, "task": a.task, "steps_per_s": {k: round(v, 1) for k, v in med.items()},
                      "ratio_to_one_actor": {k: round(v / one, 3) for k, v in med.items()}}))


if __name__ == "__main__":
    main()
