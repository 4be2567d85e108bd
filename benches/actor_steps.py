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
`--repeats` (10) pairs. The two sides of a pair run at once, each pinned to a CPU of its own with
one thread per pool, the CPUs swapped from one pair to the next: on a shared machine the speed of
the same work drifts by ±15 % within minutes (a side's CPU time per step drifts with its wall
time, so it is the machine, not waiting), and side by side both see the same drift. `--apart`
runs them one after the other instead, each with every CPU, the side that goes first
alternating. Prints each side's median rate and their ratio per suite (the issue asks for
>= 0.95): the median, over each two pairs in a row (CPUs or order swapped), of the geometric
mean of their ratios, with a 90 % bootstrap interval for it; and CPU ms per step, all threads
of a side's process together (``cpu_ratio``: bare over actor).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bins import ROOT, crl_bin  # noqa: E402 (benches/ is the script directory)
sys.path.insert(0, str(ROOT / "python"))


# suite -> (its venv, its default task, the policy both sides act with: the scripted expert
# where the suite has one (random actions for LIBERO and ManiSkill); episodes and envs per
# repeat: robosuite renders ~15 frames/s here, LIBERO ~6 and takes 6-13 s to build an env)
SUITES = {
    "tabletop": (".venv", "place-red-bowl", "expert", 128, 8),
    "robosuite": (".venv-robosuite", "Lift", "expert", 8, 8),
    "libero_spatial": (".venv-libero", None, "random", 2, 2),
    "maniskill": (".venv-maniskill", "PickCube-v1", "random", 8, 8),
}


def bare_loop(suite: str, task: str, policy: str, episodes: int, k: int, image_size: int, wait: bool = False) -> tuple[float, float]:
    """K envs of ``task`` stepped by the loop a researcher would write, episode after episode
    from initial states 0, 1, ..., an env starting the next episode as soon as its own ends (as
    the actor's slots do): env steps per second and CPU ms per step, all threads (envs built
    and reset once before the clocks start, as the actor's slots are; with ``wait``, the clocks
    start when a line arrives on stdin, after "ready" is printed)."""
    import numpy as np
    from crl import envs

    pool = [envs.make(suite, task, image_size=image_size) for _ in range(k)]
    for env in pool[:episodes]:   # the actor builds its slots by a first reset, before its clock too
        env.reset(seed=0, init_state=0)
    rng = np.random.default_rng(0)
    pending = iter(range(episodes))
    if wait:
        print("ready", flush=True)
        sys.stdin.readline()

    def start(env):
        """The next episode's first observation in ``env`` (None when none is left)."""
        j = next(pending, None)
        return None if j is None else env.reset(seed=j, init_state=j % 50)

    steps = 0
    t0, c0 = time.perf_counter(), time.process_time()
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
    dt, cpu = time.perf_counter() - t0, time.process_time() - c0
    for e in pool:
        e.close()
    return steps / dt, 1e3 * cpu / max(steps, 1)


def commands(venv: Path, suite: str, task: str, policy: str, episodes: int, k: int, image_size: int) -> dict[str, list[str]]:
    """Each side's command line: the bare loop in a child of the suite's own venv, and `actor
    rollout` embedding that venv, over the same envs, episodes and policy."""
    args = ["--suite", suite, "--task", task, "--policy", policy, "--episodes", str(episodes), "--envs", str(k),
            "--image-size", str(image_size)]
    return {"bare": [str(venv / "bin" / "python"), __file__, "--bare", *args],
            "actor": [crl_bin("actor"), "--python", str(venv), "rollout", *args, "--json"]}


def result(side: str, stdout: str) -> tuple[float, float]:
    """A side's steps/s and CPU ms per step from what it printed."""
    if side == "bare":
        rate, cpu = stdout.strip().splitlines()[-1].split()
        return float(rate), float(cpu)
    # a simulator may print to stdout too (LIBERO does): the actor's report is the last JSON line
    report = json.loads([line for line in stdout.splitlines() if line.startswith("{")][-1])
    return report["steps_per_s"], report["cpu_ms_per_step"]


def pair(cmds: dict[str, list[str]], first: str, cpus: list[int] | None) -> dict[str, tuple[float, float]]:
    """Runs both sides, ``first`` first: one after the other with the whole machine each, or,
    with ``cpus``, at once, each pinned to its own CPU (``first`` on ``cpus[0]``) with one
    thread per pool, their clocks starting together (the bare loop, its envs built, waits for
    the actor's "stepping" line), so that whatever slows the machine meanwhile slows both."""
    order = [first, "actor" if first == "bare" else "bare"]
    env = {**os.environ, "RUST_LOG": "warn"}
    if cpus is None:
        return {side: result(side, subprocess.run(cmds[side], capture_output=True, text=True, check=True, env=env).stdout)
                for side in order}
    env.update(OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
    cpu = dict(zip(order, cpus))
    with tempfile.TemporaryFile("w+") as log, tempfile.TemporaryFile("w+") as bare_log:
        bare = subprocess.Popen([*cmds["bare"], "--wait"], stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=bare_log,
                                text=True, env=env, preexec_fn=lambda: os.sched_setaffinity(0, {cpu["bare"]}))
        for line in iter(bare.stdout.readline, ""):   # a simulator may print to stdout first (LIBERO does)
            if line.strip() == "ready":
                break
        else:
            bare_log.seek(0)
            raise RuntimeError(f"the bare loop ended before it was ready: {cmds['bare']}\n{bare_log.read()[-3000:]}")
        actor = subprocess.Popen(cmds["actor"], stdout=subprocess.PIPE, stderr=log, text=True, env={**env, "RUST_LOG": "info"},
                                 preexec_fn=lambda: os.sched_setaffinity(0, {cpu["actor"]}))
        while actor.poll() is None:
            log.seek(0)
            if "stepping" in log.read():
                break
            time.sleep(0.01)
        bare.stdin.write("go\n")
        bare.stdin.flush()
        out = {}
        for side, p in (("bare", bare), ("actor", actor)):
            stdout, _ = p.communicate()
            if p.returncode != 0:
                err = log if side == "actor" else bare_log
                err.seek(0)
                raise subprocess.CalledProcessError(p.returncode, cmds[side], stdout, err.read())
            out[side] = result(side, stdout)
    return out


def median_interval(xs: list[float], level: float = 0.9, resamples: int = 10_000) -> tuple[float, float]:
    """A bootstrap interval for the median of ``xs`` (percentiles of resampled medians): a ratio
    whose interval lies above a mark is above it beyond this machine's noise."""
    import numpy as np

    rng = np.random.default_rng(0)
    meds = np.median(rng.choice(np.asarray(xs), size=(resamples, len(xs))), axis=1)
    return float(np.quantile(meds, (1 - level) / 2)), float(np.quantile(meds, (1 + level) / 2))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--suites", default=None,
                    help="comma-separated (default: tabletop and every other suite whose venv exists)")
    ap.add_argument("--suite", default="tabletop", help="with --bare: the suite")
    ap.add_argument("--task", default=None, help="default: the suite's (tabletop place-red-bowl, robosuite Lift)")
    ap.add_argument("--policy", default=None, help="with --bare: expert or random")
    ap.add_argument("--episodes", type=int, default=None, help="default: the suite's (tabletop 128, robosuite 8)")
    ap.add_argument("--envs", type=int, default=None, help="default: the suite's (8; LIBERO 2)")
    ap.add_argument("--image-size", type=int, default=64)
    ap.add_argument("--repeats", type=int, default=10, help="pairs; an even count, so that each CPU (or order) comes as often")
    ap.add_argument("--apart", action="store_true",
                    help="run the two sides one after the other, each with every CPU (default, given 2 CPUs: at once, one CPU each)")
    ap.add_argument("--bare", action="store_true", help="run only the bare loop here and print its steps/s and CPU ms per step")
    ap.add_argument("--wait", action="store_true", help="with --bare: build the envs, print ready, start on a line from stdin")
    a = ap.parse_args()
    if a.bare:
        print(*bare_loop(a.suite, a.task, a.policy, a.episodes or 16, a.envs or 8, a.image_size, a.wait))
        return
    names = a.suites.split(",") if a.suites else [s for s, (v, *_) in SUITES.items() if (ROOT / v / "bin" / "python").exists()]
    cpus = sorted(os.sched_getaffinity(0))
    apart = a.apart or len(cpus) < 2
    out = {"bench": "actor_steps", "image_size": a.image_size, "sides": "apart" if apart else "at once, one CPU each", "suites": {}}
    for suite in names:
        venv_name, default_task, policy, episodes, k = SUITES[suite]
        venv, task, episodes, k = ROOT / venv_name, a.task or default_task, a.episodes or episodes, a.envs or k
        if task is None:
            task = subprocess.run([str(venv / "bin" / "python"), "-c", f"import sys; sys.path.insert(0, {str(ROOT / 'python')!r}); "
                                   f"from crl import envs; print(envs.get_suite({suite!r}).train[0])"],
                                  capture_output=True, text=True, check=True).stdout.strip().splitlines()[-1]
        cmds, rows = commands(venv, suite, task, policy, episodes, k, a.image_size), []
        for r in range(a.repeats):
            # the side that goes first (or gets the first CPU) alternating, so that machine noise,
            # a CPU slower than the other and whatever one run leaves warm hit both sides alike
            got = pair(cmds, "bare" if r % 2 == 0 else "actor", None if apart else cpus[:2])
            b, s = got["bare"], got["actor"]
            rows.append((*b, *s))
            print(f"{suite} {task} repeat {r + 1}: bare python loop {b[0]:8.1f} steps/s {b[1]:7.2f} CPU ms/step   "
                  f"actor {s[0]:8.1f} steps/s {s[1]:7.2f} CPU ms/step   ratio {s[0] / b[0]:.3f}, by CPU {b[1] / s[1]:.3f}", flush=True)
        # a pair's two sides saw the same machine; two pairs in a row swap the CPUs (or the order),
        # so the geometric mean of their ratios cancels what one CPU (or going first) adds
        ratios = [x[2] / x[0] for x in rows]
        cpu_ratios = [x[1] / x[3] for x in rows]
        swapped = [math.sqrt(ratios[i] * ratios[i + 1]) for i in range(0, len(rows) - 1, 2)] or ratios
        bb, bc, ss, sc = (statistics.median(x[i] for x in rows) for i in range(4))
        out["suites"][suite] = {"task": task, "policy": policy, "episodes": episodes, "envs": k, "bare_steps_per_s": round(bb, 1),
                                "actor_steps_per_s": round(ss, 1),
                                "ratio": round(statistics.median(swapped), 3),
                                "ratio_interval_90": [round(v, 3) for v in median_interval(swapped)],
                                "ratios": [round(x, 3) for x in ratios],
                                # the same comparison by work done, all threads of a side together: the bare
                                # loop's CPU per step over the actor's (> 1: the actor needs less)
                                "bare_cpu_ms_per_step": round(bc, 2), "actor_cpu_ms_per_step": round(sc, 2),
                                "cpu_ratio": round(statistics.median(cpu_ratios), 3)}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
