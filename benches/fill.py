"""Benchmark: one `actor --connect` filling this host (an actor process per CPU, each pinned,
one thread) against one single-process actor (`--processes 1`), through a real run: the
coordinator (with its learner) and the actor command on this host, no thread settings in
the environment, the quickstart's work (tabletop 32², its base VLA sampling).

    make bench-fill     # or: .venv/bin/python benches/fill.py
    .venv/bin/python benches/fill.py --tail   # the filled host, actors.fill_tail off vs on

Each layout runs the base model's evaluation (all 128 initial states of each of the five
tasks, greedy: 640 episodes, so that the processes' start and the last episodes weigh little
against the steady rate; `--eval-states 64` halves it) and then trains one stage of
push-red-left (512 episodes, the learner allowed to run 8 versions behind so that rollouts
do not wait for its updates). Two rates per layout:
the evaluation's env steps over its wall time (from the first actor process ready to the
base's row; the learner is idle then, so the actors have the host), and the stage's (the
env steps of its updates over the time from the base's row to the last update, the
learner's GRPO updates sharing the host's cores). Prints each repeat and the medians as
JSON. With `--tail`, both layouts are the filled host, without and with `actors.fill_tail`
(an actor's envs left idle at the end of a work item run the next lease's episodes).
"""
from __future__ import annotations

import argparse
import json
import os
import socket
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from bins import ROOT, crl_bin  # noqa: E402 (benches/ is the script directory)

SETS = ['suite.train=["push-red-left"]', "grpo.max_policy_lag=8"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def events(path: Path) -> list[dict]:
    return [json.loads(ln) for ln in path.read_text().splitlines() if ln.strip()]


def rates(run: Path) -> tuple[float, float]:
    """(the base model's evaluation, stage 1's training) in env steps per second: the
    evaluation's episodes' steps over the time from the first actor process ready (its first
    adapter applied) to the base's row; the stage's updates' steps over the time from the
    base's row to the last update."""
    evs = events(run / "metrics.jsonl")
    ready = min(e["time_ms"] for e in evs if e.get("event") == "adapter_applied")
    base_row = next(e["time_ms"] for e in evs if e.get("event") == "row" and e["stage"] == 0)
    eval_steps = sum(r["steps"] for r in json.loads((run / "eval" / "stage-0.json").read_text()))
    ups = [e for e in events(run / "learner" / "metrics.jsonl") if e.get("event") == "update" and e["stage"] == 1]
    return (eval_steps / ((base_row - ready) / 1000.0),
            sum(e["steps"] for e in ups) / ((ups[-1]["time_ms"] - base_row) / 1000.0))


#: The layouts each comparison runs: (name, the actor command's flags, the run's own sets).
LAYOUTS = {
    "processes": [("single", ["--processes", "1"], []), ("fill", [], [])],
    "tail": [("fill", [], []), ("fill-tail", [], ["actors.fill_tail=true"])],
}


def one(layout: str, flags: list[str], sets: list[str], root: Path, episodes: int, eval_states: int) -> tuple[float, float]:
    """(the base evaluation's, the stage's) env steps/s with the actor command's `flags` and
    the run's `sets`."""
    run, port = root / layout, free_port()
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")}
    env |= {"RUST_LOG": "warn", "CRL_CPU_CLAIMS": str(root / f"claims-{layout}")}
    coord = subprocess.Popen([crl_bin("coordinator"), "start", str(ROOT / "configs/quickstart.toml"), "--run-dir", str(run),
                              "--listen", f"tcp/127.0.0.1:{port}", "--actors", "0", *sum((["--set", s] for s in SETS), []),
                              "--set", f"stage.episodes_per_task={episodes}",
                              "--set", f"stage.eval_init_states={eval_states}", *sum((["--set", s] for s in sets), [])],
                             cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    actor = subprocess.Popen([crl_bin("actor"), "--connect", f"tcp/127.0.0.1:{port}", "--id", layout, *flags],
                             cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    if coord.wait(timeout=3600) != 0:
        sys.exit(f"the {layout} run failed: see {run}/logs")
    actor.wait(timeout=120)
    return rates(run)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--episodes", type=int, default=512, help="the stage's training episodes")
    ap.add_argument("--eval-states", type=int, default=128, help="initial states per task the base's evaluation runs")
    ap.add_argument("--tail", action="store_true", help="compare actors.fill_tail off and on (the filled host both times)")
    a = ap.parse_args()
    c = len(os.sched_getaffinity(0))
    layouts = LAYOUTS["tail" if a.tail else "processes"]
    (base, _, _), (other, _, _) = layouts
    got: dict[str, dict[str, list[float]]] = {p: {name: [] for name, _, _ in layouts} for p in ("evaluation", "training")}
    with tempfile.TemporaryDirectory(prefix="crl-bench-fill-") as tmp:
        for k in range(a.repeats):
            for name, flags, sets in layouts:
                ev, tr = one(name, flags, sets, Path(tmp) / f"r{k}", a.episodes, a.eval_states)
                got["evaluation"][name].append(ev)
                got["training"][name].append(tr)
                print(f"repeat {k + 1}: {name} evaluation {ev:.1f}, training {tr:.1f} env steps/s", flush=True)
    out = {"bench": "fill-tail" if a.tail else "fill", "cpus": c, "eval_states": a.eval_states}
    for phase, per_layout in got.items():
        med = {k: statistics.median(v) for k, v in per_layout.items()}
        out[phase] = {f"{base}_steps_per_s": round(med[base], 1), f"{other}_steps_per_s": round(med[other], 1),
                      "ratio": round(med[other] / med[base], 3), "repeats": per_layout}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
