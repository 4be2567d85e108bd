"""Benchmark: env steps/s of crl's actors against the same envs and policy on Ray actors
that ship their trajectories to a learner actor, and against the bare loop's limit, side by
side in one command; memory and the time to the first step of each.

    make bench-ray        # installs ray 2.60.1 into .venv first; or:
    .venv/bin/python benches/ray_rollout.py

The work is the quickstart's (tabletop at 32², its base VLA sampling), C·K envs on a host of
C cores, and every layout does the same work: E episodes per process on its K envs, an env
starting the next pending episode as soon as its own ends, timed from the first reset to the
last step, the tail included (when no episode is pending, envs empty one by one and the policy's
batch shrinks: each layout reports its slot occupancy, the share of slot-decisions with a live
episode). Process i runs episode j from initial state j with seed i + j, and that episode
samples its decision n with seed (i + j)·1000003 + n, as `actor rollout --seed i` does
(`quickstart_work.run_episodes`):

- **limit**: the bare loop, one process pinned to one core with one torch thread, K envs
  and one batched policy call per decision, times C (a host cannot do more than C of them);
- **bare loops at once**: C of those bare loops started together, each pinned to its own core:
  what the host gives C such processes side by side (shared caches, memory bandwidth, and on a
  VM the time its host takes back), the limit's realistic twin;
- **crl**: C `actor rollout --policy model` processes, each pinned to its own core with
  `--threads 1` (what the coordinator does with its local actors), K envs each;
- **Ray**: C Ray actors (`num_cpus=1`: Ray sizes their OpenMP threads to 1), K envs each,
  sending every finished episode (frames, proprio, samples, log-probs, rewards) to a learner
  actor through Ray's object store.

crl's `actor rollout` does not publish its episodes (publishing one on Zenoh is what
`make bench-adapter`/`bench-leases` time), Ray's actors do. Memory is the summed resident
set of every process of the layout at its peak (for Ray: its workers, raylet, GCS and other
daemons);
"first step" is the time from starting the layout (`ray.init`; the `actor` command) to the
last of its processes taking its first env step.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bins import crl_bin  # noqa: E402
from quickstart_work import ROOT, make_envs, policy, rss_mb, run_episodes  # noqa: E402


def bare(task: str, k: int, episodes: int, cpus: list[int]) -> tuple[float, float]:
    """The bare loop in one child per CPU of ``cpus``, each pinned to its CPU, all started at
    once, child i doing what crl's actor i does (``run_episodes`` with seed i): their summed
    steps/s and mean slot occupancy."""
    def code(i: int, cpu: int) -> str:
        return ("import sys, os; sys.path.insert(0, %r); os.sched_setaffinity(0, {%d});"
                "from quickstart_work import make_envs, policy, run_episodes;"
                "pol = policy(1); pool, _ = make_envs(%r, %d); n, secs, occ = run_episodes(pol, pool, %r, %d, %d);"
                "print(n / secs, occ)") % (str(Path(__file__).parent), cpu, task, k, task, episodes, i)
    procs = [subprocess.Popen([sys.executable, "-c", code(i, cpu)], stdout=subprocess.PIPE, text=True) for i, cpu in enumerate(cpus)]
    outs = [p.communicate()[0].strip().splitlines()[-1].split() for p in procs]
    if any(p.returncode != 0 for p in procs):
        sys.exit("the bare loop failed")
    return sum(float(o[0]) for o in outs), sum(float(o[1]) for o in outs) / len(outs)


def crl(c: int, task: str, k: int, episodes: int) -> tuple[float, float, float, float]:
    """C pinned `actor rollout` processes at once: (steps/s summed, MB, seconds to first step,
    mean slot occupancy)."""
    cpus = sorted(os.sched_getaffinity(0))
    procs = [subprocess.Popen(["taskset", "-c", str(cpus[i % len(cpus)]), crl_bin("actor"), "--threads", "1",
                               "--config", str(ROOT / "configs/quickstart.toml"), "rollout", "--suite", "tabletop",
                               "--task", task, "--policy", "model", "--sample", "--episodes", str(episodes),
                               "--envs", str(k), "--image-size", "32", "--seed", str(i), "--json"],
                              stdout=subprocess.PIPE, text=True, env={**os.environ, "RUST_LOG": "warn"})
             for i in range(c)]
    peak = 0.0
    while any(p.poll() is None for p in procs):
        peak = max(peak, sum(rss_mb(p.pid) for p in procs if p.poll() is None))
        time.sleep(0.5)
    rows = []
    for p in procs:
        out, _ = p.communicate()
        if p.returncode != 0:
            sys.exit(f"actor rollout exited with {p.returncode}")
        rows.append(json.loads(out))
    return (sum(r["steps_per_s"] for r in rows), peak, max(r["first_step_s"] for r in rows),
            sum(r["slot_occupancy"] for r in rows) / len(rows))


def ray_layout(c: int, task: str, k: int, episodes: int) -> tuple[float, float, float]:
    """C Ray rollout actors shipping episodes to a learner actor: (steps/s, MB, s to first step)."""
    import ray

    t_start = time.time()
    ray.init(num_cpus=c, include_dashboard=False, logging_level="ERROR", log_to_driver=False)

    @ray.remote(num_cpus=0)
    class Learner:
        """Receives episodes, as a learner would before an update."""

        def __init__(self):
            self.episodes, self.steps = 0, 0

        def add(self, ep: dict) -> None:
            self.episodes += 1
            self.steps += len(ep["rewards"])

        def count(self) -> tuple[int, int]:
            return self.episodes, self.steps

    @ray.remote(num_cpus=1)
    class Rollout:
        """K envs and the policy; every finished episode goes to the learner."""

        def __init__(self, learner):
            self.learner = learner
            self.pol = policy(int(os.environ.get("OMP_NUM_THREADS", "1")))
            self.pool, _ = make_envs(task, k)

        def run(self, i: int, episodes: int) -> tuple[float, float]:
            first = time.time()
            n, secs, _ = run_episodes(self.pol, self.pool, task, episodes, i, on_episode=self.learner.add.remote)
            return n / secs, first

    learner = Learner.remote()
    actors = [Rollout.remote(learner) for _ in range(c)]
    futures = [a.run.remote(i, episodes) for i, a in enumerate(actors)]
    mem = 0.0
    while len(ray.wait(futures, num_returns=len(futures), timeout=0.5)[0]) < len(futures):
        mem = max(mem, _ray_rss())   # the peak while it runs, as for crl's actors
    results = ray.get(futures)
    eps, _ = ray.get(learner.count.remote())
    ray.shutdown()
    if eps == 0:
        sys.exit("the Ray learner received no episode")
    return sum(r[0] for r in results), mem, max(r[1] for r in results) - t_start


def _ray_rss() -> float:
    """The resident set of every process of this session's Ray cluster (children of this
    process and Ray's daemons), in MB."""
    total = 0.0
    for pid in os.listdir("/proc"):
        if not pid.isdigit() or int(pid) == os.getpid():
            continue
        try:
            cmd = Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace")
        except OSError:
            continue
        if "ray" in cmd and ("raylet" in cmd or "gcs_server" in cmd or "default_worker" in cmd or "ray::" in cmd
                             or "dashboard" in cmd or "log_monitor" in cmd or "runtime_env" in cmd):
            total += rss_mb(int(pid))
    return total


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--task", default="push-red-left")
    ap.add_argument("--envs", type=int, default=8, help="envs per process (K)")
    ap.add_argument("--episodes", type=int, default=32, help="episodes per process, in every layout")
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args()
    c = len(os.sched_getaffinity(0))
    cpus = sorted(os.sched_getaffinity(0))
    nan = float("nan")
    # each row: (steps/s, MB, seconds to the first step, slot occupancy)
    rows: dict[str, list[tuple[float, float, float, float]]] = {"limit": [], "bare_at_once": [], "crl": [], "ray": []}
    for r in range(a.repeats):  # interleaved, so that machine noise hits every layout alike
        one, occ = bare(a.task, a.envs, a.episodes, cpus[:1])
        rows["limit"].append((c * one, nan, nan, occ))
        at_once, occ = bare(a.task, a.envs, a.episodes, cpus)
        rows["bare_at_once"].append((at_once, nan, nan, occ))
        rows["crl"].append(crl(c, a.task, a.envs, a.episodes))
        rows["ray"].append((*ray_layout(c, a.task, a.envs, a.episodes), nan))
        print(f"repeat {r + 1}: " + "   ".join(f"{k} {v[-1][0]:.1f} steps/s" + ("" if k in ("limit", "bare_at_once") else f" {v[-1][1]:.0f} MB, first step {v[-1][2]:.1f} s")
                                              for k, v in rows.items()), flush=True)
    med = {k: tuple(sorted(x[i] for x in v)[len(v) // 2] for i in range(4)) for k, v in rows.items()}
    lim, at_once, ours, ray = med["limit"][0], med["bare_at_once"][0], med["crl"], med["ray"]
    print(json.dumps({"bench": "ray_rollout", "cores": c, "envs": c * a.envs, "episodes": c * a.episodes, "task": a.task,
                      "limit_steps_per_s": round(lim, 1), "crl_steps_per_s": round(ours[0], 1), "ray_steps_per_s": round(ray[0], 1),
                      "bare_at_once_steps_per_s": round(at_once, 1), "crl_of_limit": round(ours[0] / lim, 3),
                      "crl_of_bare_at_once": round(ours[0] / at_once, 3), "ray_of_bare_at_once": round(ray[0] / at_once, 3),
                      "crl_over_ray": round(ours[0] / ray[0], 3),
                      "crl_slot_occupancy": round(ours[3], 3), "bare_slot_occupancy": round(med["bare_at_once"][3], 3),
                      "crl_mb": round(ours[1]), "ray_mb": round(ray[1]), "crl_mem_over_ray": round(ours[1] / ray[1], 3),
                      "crl_first_step_s": round(ours[2], 2), "ray_first_step_s": round(ray[2], 2)}))


if __name__ == "__main__":
    main()
