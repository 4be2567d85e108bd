"""Benchmark: the fleet's throughput as it grows from one spare host to two, against the sum of
its hosts' bare loops. Each spare host is a network namespace with its own copy of the built
checkout and an empty cache, given one core of its own (`actor --connect … --cpus K`: one
pinned actor process); the coordinator and its learner run in a namespace of their own. The
work is the quickstart's base evaluation (tabletop 32², its base VLA acting greedily) on 128
initial states of each of its 5 tasks (640 episodes), which the spare hosts fetch the config
and base for over Zenoh; the rate is the evaluation's episodes per second over the window
between its first and last progress lines (the hosts' start-up skew left out) times the mean
steps of its episodes. The bare loop is `actor rollout` of the same policy on the same five
tasks in turn, greedy, with the same envs, pinned to the same core, all hosts' loops at once. Needs root (`ip netns`).

    make bench-fleet     # or: sudo .venv/bin/python benches/fleet.py   (CRL_BIN_DIR=target/release)

With one host, the coordinator and learner are pinned to the other core; with two, every core
is a host's and they share them (at evaluation they are nearly idle). Prints each layout and
the ratios as JSON.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path

from bins import BIN_DIR, ROOT, crl_bin  # noqa: E402 (benches/ is the script directory)

os.environ.setdefault("CRL_BIN_DIR", str(BIN_DIR))
sys.path.insert(0, str(ROOT / "tests"))
import harness as h  # noqa: E402
from netns import Hosts, in_namespace, spare_checkout  # noqa: E402

CONFIG = ROOT / "configs" / "quickstart.toml"
STATES = 128
PROGRESS = re.compile(r"^(\S+) .*stage 0/\d+ evaluating: episodes (\d+)/(\d+)")


def envs() -> int:
    return int(tomllib.loads(CONFIG.read_text()).get("actors", {}).get("envs_per_actor", 8))


def tasks() -> list[str]:
    """The evaluation's tasks: the quickstart's training and held-out tasks."""
    suite = tomllib.loads(CONFIG.read_text())["suite"]
    return [*suite["train"], *suite["held_out"]]


def bare(cores: list[int], episodes: int) -> float:
    """Total env steps/s of one bare loop per core in `cores`, all at once: on each core,
    `actor rollout` of every evaluated task in turn (`episodes` each), pinned there; a core's
    rate is its steps over its loops' time."""
    import threading

    rates: dict[int, float] = {}

    def loop(c: int) -> None:
        steps = seconds = 0.0
        for task in tasks():
            out = subprocess.run(["taskset", "-c", str(c), crl_bin("actor"), "--threads", "1", "--config", str(CONFIG),
                                  "rollout", "--suite", "tabletop", "--task", task, "--policy", "model",
                                  "--episodes", str(episodes), "--envs", str(envs()), "--image-size", "32",
                                  "--seed", str(c), "--json"],
                                 capture_output=True, text=True, cwd=ROOT, env={**os.environ, "RUST_LOG": "warn"})
            if out.returncode != 0:
                sys.exit(f"actor rollout exited with {out.returncode}: {out.stderr[-2000:]}")
            r = json.loads(out.stdout)
            steps += r["steps"]
            seconds += r["steps"] / r["steps_per_s"]
        rates[c] = steps / seconds

    threads = [threading.Thread(target=loop, args=(c,)) for c in cores]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    if len(rates) != len(cores):
        sys.exit("a bare loop failed")
    return sum(rates.values())


def evaluation_rate(log: Path, run: Path) -> tuple[float, float]:
    """(env steps/s, window seconds) of the base evaluation, from the coordinator's progress
    lines strictly between its start and its end, and the mean steps of its episodes."""
    from datetime import datetime

    points = []
    for line in h.plain_log(log).splitlines():
        m = PROGRESS.match(line)
        if m and 0 < int(m[2]) < int(m[3]):
            points.append((datetime.fromisoformat(m[1].replace("Z", "+00:00")).timestamp(), int(m[2])))
    if len(points) < 2:
        sys.exit(f"fewer than two progress lines inside the evaluation: see {log}")
    (t0, e0), (t1, e1) = points[0], points[-1]
    eps = json.loads((run / "eval" / "stage-0.json").read_text())
    steps = sum(e["steps"] for e in eps) / len(eps)
    return (e1 - e0) / (t1 - t0) * steps, t1 - t0


def fleet(n: int, root: Path) -> dict:
    """The base evaluation's env steps/s with `n` spare hosts, and their bare loops' sum."""
    cores = sorted(os.sched_getaffinity(0))
    if len(cores) < 2:
        sys.exit("the fleet benchmark needs 2 CPUs: the host's and the coordinator's")
    host_cores = cores[-n:] if n < len(cores) else cores[:n]
    hosts = Hosts(n)
    run, port = root / f"run-{n}", h.free_port()
    log = root / f"coordinator-{n}.log"
    pin = ["taskset", "-c", ",".join(str(c) for c in cores if c not in host_cores)] if n < len(cores) else []
    procs = []
    try:
        procs.append(subprocess.Popen(
            ["ip", "netns", "exec", hosts.coord, *pin, crl_bin("coordinator"), "start", str(CONFIG), "--run-dir", str(run),
             "--listen", f"tcp/0.0.0.0:{port}", "--insecure", "--actors", "0",
             "--set", f"stage.eval_init_states={STATES}", "--set", "stage.train_init_states=16"],
            cwd=ROOT, env={**h.env(), "RUST_LOG": "info"}, stdout=open(log, "ab"), stderr=subprocess.STDOUT))
        for k in range(1, n + 1):
            home = spare_checkout(root / f"host{n}-{k}" / "crl")
            procs.append(in_namespace(hosts.spares[k - 1], home,
                                      ["actor", "--connect", hosts.router(k, port), "--insecure", "--id", f"host{k}",
                                       "--cpus", str(host_cores[k - 1])],
                                      root / f"host{n}-{k}.log", extra_env={"CRL_CPU_CLAIMS": "off", "RUST_LOG": "info"}))
        h.wait_for(lambda: (run / "eval" / "stage-0.json").exists() or procs[0].poll() is not None, 1800,
                   "the base evaluation")
        if procs[0].poll() is not None:
            sys.exit(f"the coordinator exited: see {log}")
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=60)
            except subprocess.TimeoutExpired:
                p.kill()
        hosts.close()
    rate, window = evaluation_rate(log, run)
    base = bare(host_cores, 32)
    return {"hosts": n, "cores": host_cores, "fleet_steps_per_s": round(rate, 1), "window_s": round(window, 1),
            "bare_steps_per_s": round(base, 1), "ratio": round(rate / base, 3)}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--hosts", default="1,2", help="fleet sizes to measure")
    a = ap.parse_args()
    if os.geteuid() != 0:
        sys.exit("network namespaces need root")
    out = []
    with tempfile.TemporaryDirectory(prefix="crl-bench-fleet-") as tmp:
        for n in (int(x) for x in a.hosts.split(",")):
            started = time.time()
            r = fleet(n, Path(tmp))
            out.append(r)
            print(f"{n} host(s): fleet {r['fleet_steps_per_s']} vs bare {r['bare_steps_per_s']} env steps/s "
                  f"({r['ratio']:.2f}x), {time.time() - started:.0f} s", flush=True)
    growth = out[-1]["fleet_steps_per_s"] / out[0]["fleet_steps_per_s"] if len(out) > 1 else None
    print(json.dumps({"bench": "fleet", "layouts": out, "growth": growth and round(growth, 3)}))


if __name__ == "__main__":
    main()
