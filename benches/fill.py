"""Benchmark: one `actor --connect` filling this host (an actor process per CPU, each pinned,
one thread) against one single-process actor (`--processes 1`), through a real run: the
coordinator (with its learner) and the actor command on this host, no thread settings in
the environment, the quickstart's work (tabletop 32², its base VLA sampling).

    make bench-fill     # or: .venv/bin/python benches/fill.py
    .venv/bin/python benches/fill.py --tail   # the filled host, actors.fill_tail off vs on (the default)

Each layout runs the base model's evaluation (all 128 initial states of each of the five
tasks, greedy: 640 episodes, so that the processes' start and the last episodes weigh little
against the steady rate; `--eval-states 64` halves it) and then trains one stage of
push-red-left (512 episodes, the learner allowed to run 8 versions behind so that rollouts
do not wait for its updates). Two rates per layout:
the evaluation's env steps over its wall time (from the first actor process ready to the
base's row; the learner is idle then, so the actors have the host), and the stage's (the
env steps of its updates over the time from the base's row to the last update, the
learner's GRPO updates sharing the host's cores). During the evaluation it also charges the
host's CPU time to each side (the actor command's processes; the coordinator with its
learner): the cores each used, and the actors' env steps per core-second, which say whether
a gap to 2× on 2 CPUs is the actor processes' own or the cores the coordinator took. Prints
each repeat and the medians as JSON. With `--tail`, both layouts are the filled host,
without and with `actors.fill_tail`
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
import threading
import time
from pathlib import Path

from bins import ROOT, crl_bin  # noqa: E402 (benches/ is the script directory)

SETS = ['suite.train=["push-red-left"]', "grpo.max_policy_lag=8"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def events(path: Path) -> list[dict]:
    return [json.loads(ln) for ln in path.read_text().splitlines() if ln.strip()]


class CpuClock:
    """CPU seconds used so far by two process trees (the coordinator with its learner, and the
    actor command with its processes), sampled every 0.2 s, so that a window found afterwards
    (from the run's metrics) can be charged to each: how much of the host each side had."""

    TICK = os.sysconf("SC_CLK_TCK")

    def __init__(self, roots: dict[str, int]):
        self.roots, self.samples, self._stop = roots, [], threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    @classmethod
    def tree_cpu_s(cls, root: int) -> float:
        """utime + stime of `root` and its live descendants, and of the children they reaped."""
        stats = {}
        for d in os.listdir("/proc"):
            if d.isdigit():
                try:
                    f = Path(f"/proc/{d}/stat").read_text().rsplit(")", 1)[1].split()
                except OSError:
                    continue
                stats[int(d)] = (int(f[1]), sum(int(x) for x in f[11:15]))  # ppid; utime stime cutime cstime
        total, todo = 0, [root]
        while todo:
            pid = todo.pop()
            if pid in stats:
                total += stats[pid][1]
                todo += [c for c, (pp, _) in stats.items() if pp == pid]
        return total / cls.TICK

    def _run(self):
        while not self._stop.wait(0.2):
            t = time.time() * 1000.0
            self.samples.append((t, {k: self.tree_cpu_s(pid) for k, pid in self.roots.items()}))

    def stop(self):
        self._stop.set()
        self._thread.join()

    def cores(self, t0_ms: float, t1_ms: float) -> dict[str, float]:
        """Each tree's CPU seconds between the samples nearest the window's ends, per second."""
        a = min(self.samples, key=lambda x: abs(x[0] - t0_ms))
        b = min(self.samples, key=lambda x: abs(x[0] - t1_ms))
        dt = (b[0] - a[0]) / 1000.0
        return {k: round((b[1][k] - a[1][k]) / dt, 3) if dt > 0 else float("nan") for k in self.roots}


def eval_window(run: Path) -> tuple[float, float]:
    """The base evaluation's window in ms since the epoch: the first actor process ready, the base's row."""
    evs = events(run / "metrics.jsonl")
    return (min(e["time_ms"] for e in evs if e.get("event") == "adapter_applied"),
            next(e["time_ms"] for e in evs if e.get("event") == "row" and e["stage"] == 0))


def rates(run: Path) -> tuple[float, float]:
    """(the base model's evaluation, stage 1's training) in env steps per second: the
    evaluation's episodes' steps over the time from the first actor process ready (its first
    adapter applied) to the base's row; the stage's updates' steps over the time from the
    base's row to the last update."""
    ready, base_row = eval_window(run)
    eval_steps = sum(r["steps"] for r in json.loads((run / "eval" / "stage-0.json").read_text()))
    ups = [e for e in events(run / "learner" / "metrics.jsonl") if e.get("event") == "update" and e["stage"] == 1]
    return (eval_steps / ((base_row - ready) / 1000.0),
            sum(e["steps"] for e in ups) / ((ups[-1]["time_ms"] - base_row) / 1000.0))


#: The layouts each comparison runs: (name, the actor command's flags, the run's own sets).
LAYOUTS = {
    "processes": [("single", ["--processes", "1"], []), ("fill", [], [])],
    "tail": [("fill", [], ["actors.fill_tail=false"]), ("fill-tail", [], ["actors.fill_tail=true"])],
}


def one(layout: str, flags: list[str], sets: list[str], root: Path, episodes: int,
        eval_states: int) -> tuple[float, float, dict[str, float]]:
    """(the base evaluation's, the stage's) env steps/s with the actor command's `flags` and
    the run's `sets`, and the cores each side used during the evaluation."""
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
    clock = CpuClock({"coordinator_and_learner": coord.pid, "actors": actor.pid})
    if coord.wait(timeout=3600) != 0:
        sys.exit(f"the {layout} run failed: see {run}/logs")
    actor.wait(timeout=120)
    clock.stop()
    return (*rates(run), clock.cores(*eval_window(run)))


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
    cores: dict[str, list[dict[str, float]]] = {name: [] for name, _, _ in layouts}
    with tempfile.TemporaryDirectory(prefix="crl-bench-fill-") as tmp:
        for k in range(a.repeats):
            for name, flags, sets in layouts:
                ev, tr, used = one(name, flags, sets, Path(tmp) / f"r{k}", a.episodes, a.eval_states)
                got["evaluation"][name].append(ev)
                got["training"][name].append(tr)
                cores[name].append(used)
                print(f"repeat {k + 1}: {name} evaluation {ev:.1f}, training {tr:.1f} env steps/s; during the "
                      f"evaluation the actors used {used['actors']:.2f} cores, the coordinator and learner "
                      f"{used['coordinator_and_learner']:.2f}", flush=True)
    out = {"bench": "fill-tail" if a.tail else "fill", "cpus": c, "eval_states": a.eval_states}
    # Where the cores went during the evaluation (medians): a filled host's actors can use only
    # what the coordinator and learner beside them leave, and their steps per core say whether
    # the processes themselves scale.
    out["evaluation_cores"] = {name: {side: statistics.median(u[side] for u in used) for side in used[0]}
                               for name, used in cores.items()}
    for name, per in out["evaluation_cores"].items():
        per["steps_per_actor_core_s"] = round(statistics.median(got["evaluation"][name]) / per["actors"], 1)
    for phase, per_layout in got.items():
        med = {k: statistics.median(v) for k, v in per_layout.items()}
        out[phase] = {f"{base}_steps_per_s": round(med[base], 1), f"{other}_steps_per_s": round(med[other], 1),
                      "ratio": round(med[other] / med[base], 3), "repeats": per_layout}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
