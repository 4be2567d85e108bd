"""Every benchmark, one after another, and `benches/RESULTS.md`: a row per benchmark with its
command, its figure against the baseline it runs in the same command, the build it used,
the machine's core count and the commit.

    make bench                                  # release build, then every benchmark
    .venv/bin/python benches/results.py --only adapter_broadcast cores

Each benchmark prints its result as a JSON line last; that line is kept in
`benches/results.json` (one entry per benchmark, so `--only` re-measures some and keeps the
others' last figures, each with its own commit and date), and RESULTS.md is written from it.
Binaries come from `$CRL_BIN_DIR` (`make bench`: target/release), else target/debug.
"""
from __future__ import annotations

import argparse
import datetime
import json
import os
import shlex
import subprocess
import sys

from bins import BIN_DIR, ROOT, crl_bin  # noqa: E402 (benches/ is the script directory)
PY = str(ROOT / ".venv" / "bin" / "python")
STORE = ROOT / "benches" / "results.json"
OUT = ROOT / "benches" / "RESULTS.md"


def _pct(x: float) -> str:
    return f"{x:.2f}×"


# name → (what is measured, the command, how its JSON reads in a sentence)

def _leases_row(r: dict) -> str:
    """A lease benchmark's result: the coordinator against the bare queryable."""
    return (f"{r['coordinator']['leases_per_s']:.0f} vs {r['bare_zenoh']['leases_per_s']:.0f} leases/s ({_pct(r['ratio'])}); "
            f"CPU-s per 1,000 leases {r['coordinator']['cpu_s_per_1000']:.2f} vs {r['bare_zenoh']['cpu_s_per_1000']:.2f}")


def _quickstart_row(r: dict) -> str:
    """The quickstart's result: per lag, the means over seeds and each seed's ΔAVG."""
    def lag(x: dict) -> str:
        per_seed = ", ".join(f"{y['dAVG']:.3f}" for y in r["runs"] if y["lag"] == x["lag"])
        return (f"lag {x['lag']}: {x['wall_s'] / 60:.1f} min, CPU {100 * x['cpu_utilisation']:.0f} %, AVG {x['AVG']:.3f} "
                f"ΔAVG {x['dAVG']:.3f} NBT {x['NBT']:.3f} (ΔAVG per seed {per_seed})")
    ratio = f" (lag 1 / lag 0 wall: {_pct(r['wall_ratio_to_first'][1])})" if "wall_ratio_to_first" in r else ""
    return "; ".join(lag(x) for x in r["mean_over_seeds"]) + ratio

BENCHES = {
    "actor_steps": (
        "actor env steps/s vs a bare Python loop with the same envs and policy, per suite whose venv exists (64²; 8 envs, LIBERO 2; the scripted expert, random actions where a suite has none); the two sides of each pair at once, one CPU each, swapped from pair to pair; the ratio: the median, over two pairs in a row, of their geometric mean",
        [PY, "benches/actor_steps.py"],
        lambda r: "; ".join(f"{k} {v['task']} ({v['policy']}): actor {v['actor_steps_per_s']} vs bare loop {v['bare_steps_per_s']} steps/s ({_pct(v['ratio'])}, 90 % interval {_pct(v['ratio_interval_90'][0])}–{_pct(v['ratio_interval_90'][1])}), "
                            f"CPU per step {v['actor_cpu_ms_per_step']} vs {v['bare_cpu_ms_per_step']} ms ({_pct(v['cpu_ratio'])})"
                            for k, v in r["suites"].items())),
    "scale_cost": (
        "the scale study's bases (configs/study/paper-scale.toml's rows) against the quickstart's (w96), one thread: an actor's greedy step of 8 envs, a learner's minibatch of 256 decisions (forward and backward), a behaviour-cloning step of 64; every row in turn in each of 5 rounds, the ratio the median of the rounds' ratios",
        [PY, "benches/scale_cost.py"],
        lambda r: "; ".join(f"{k} ({v['params'] / 1e6:.2f} M): greedy step {v['act_ms']} ms ({_pct(v['ratio']['act_ms'])}), minibatch {v['minibatch_ms']:.0f} ms ({_pct(v['ratio']['minibatch_ms'])}), behaviour-cloning step {v['bc_step_ms']:.0f} ms ({_pct(v['ratio']['bc_step_ms'])})"
                            for k, v in r["rows"].items())),
    "fisher": (
        "EWC's Fisher estimate on the quickstart's policy (2,000 steps, one thread): one backward pass per chunk of 256 steps vs one per step",
        [PY, "benches/fisher.py"],
        lambda r: f"{r['chunked_s']} vs {r['per_step_s']} s ({_pct(r['ratio'])} faster), largest relative difference {r['max_relative_difference']:.1e}"),
    "cores": (
        "env steps/s of C actors on one host, pinned one core each and with default threads, vs one actor with every core (tabletop 32², the quickstart's base sampling)",
        [PY, "benches/cores.py"],
        lambda r: "; ".join(f"{k}: {v} steps/s ({_pct(r['ratio_to_one_actor'][k])})" for k, v in r["steps_per_s"].items())),
    "ray_rollout": (
        "env steps/s of C crl actors (pinned, one thread each) vs the bare loop's limit (one core × C), vs C bare loops running at once (one per core), and vs the same envs and policy on C Ray actors shipping episodes to a learner actor, every layout running the same episodes (tail included); slot occupancy; peak memory; time to the first env step (tabletop 32², the quickstart's base sampling)",
        [PY, "benches/ray_rollout.py"],
        lambda r: (f"crl {r['crl_steps_per_s']} steps/s = {_pct(r['crl_of_limit'])} the limit {r['limit_steps_per_s']}, "
                   f"{_pct(r['crl_of_bare_at_once'])} C bare loops at once ({r['bare_at_once_steps_per_s']}; Ray {_pct(r['ray_of_bare_at_once'])}), "
                   f"{_pct(r['crl_over_ray'])} Ray's {r['ray_steps_per_s']}; slot occupancy {r['crl_slot_occupancy']} (bare {r['bare_slot_occupancy']}); memory {r['crl_mb']} vs {r['ray_mb']} MB "
                   f"({_pct(r['crl_mem_over_ray'])}); first step {r['crl_first_step_s']} vs {r['ray_first_step_s']} s")),
    "fill": (
        "env steps/s of one `actor --connect` filling the host (an actor process per CPU, pinned, one thread each) vs one single-process actor (`--processes 1`), each through a real run (the coordinator and learner on the same host, no thread settings): the base model's evaluation (640 greedy episodes, the learner idle) and one stage of 64 training episodes (the learner's updates on the same cores); medians of 5 repeats",
        [PY, "benches/fill.py", "--repeats", "5", "--episodes", "64"],
        lambda r: f"on {r['cpus']} CPUs: " + "; ".join(
            f"{phase} fill {x['fill_steps_per_s']} vs single {x['single_steps_per_s']} env steps/s ({_pct(x['ratio'])})"
            for phase, x in (("evaluation", r["evaluation"]), ("training", r["training"])))
        + ("; during the evaluation " + ", ".join(
            f"{k} the actors used {v['actors']:.2f} cores ({v['steps_per_actor_core_s']} env steps per core-second), "
            f"the coordinator and learner {v['coordinator_and_learner']:.2f}" for k, v in r["evaluation_cores"].items())
           if "evaluation_cores" in r else "")),
    "policy_server": (
        "env steps/s and memory per env on one host: one batched policy process serving C simulator processes without torch, vs a policy in each of C actors (tabletop 32², the quickstart's base sampling)",
        [PY, "benches/policy_server.py"],
        lambda r: "; ".join(f"{k}: {v} steps/s, {r['mb_per_env'][k]} MB/env" for k, v in r["steps_per_s"].items())
        + f" (server/per-actor: {_pct(r['server_over_per_actor']['steps_per_s'])} steps/s, {_pct(r['server_over_per_actor']['mb_per_env'])} memory)"),
    "learner_update": (
        "GRPO update samples/s of the learner (Rust batch assembly + embedded trainer) vs a plain PyTorch loop on the same model and batch",
        [crl_bin("crl-bench"), "update", "--config", "configs/quickstart.toml"],
        lambda r: f"learner {r['learner_samples_per_s']:.0f} vs plain torch {r['plain_samples_per_s']:.0f} samples/s ({r['batch_steps']}-step batches): median {_pct(r['ratio'])}"),
    "leases": (
        "the coordinator's lease path with 1,000 simulated actors on 10 Zenoh client sessions vs a bare queryable answering the same queries",
        [crl_bin("crl-bench"), "leases"],
        _leases_row),
    "leases_100": (
        "the same lease path with 100 simulated actors",
        [crl_bin("crl-bench"), "leases", "--actors", "100"],
        _leases_row),
    "leases_10": (
        "the same lease path with 10 simulated actors",
        [crl_bin("crl-bench"), "leases", "--actors", "10"],
        _leases_row),
    "fleet": (
        "env steps/s of a fleet of 1 and 2 spare hosts (network namespaces, each with its own copy of the checkout, an empty cache and one core; `actor --connect … --cpus K`) through the quickstart's base evaluation (640 episodes), vs the sum of the same hosts' bare loops (`actor rollout`, same policy, tasks and envs, pinned to the same cores, at once); the coordinator and learner in a namespace of their own",
        [PY, "benches/fleet.py"],
        lambda r: "; ".join(f"{x['hosts']} host{'s' if x['hosts'] > 1 else ''}: fleet {x['fleet_steps_per_s']} vs bare {x['bare_steps_per_s']} env steps/s ({_pct(x['ratio'])})"
                            for x in r["layouts"]) + (f"; 2 hosts / 1 host: {_pct(r['growth'])}" if r.get("growth") else "")),
    "adapter_latency": (
        "adapter publish → applied by both local actors in a fixture run vs a bare Zenoh transfer of the same bytes",
        [PY, "benches/adapter_latency.py"],
        lambda r: f"{r['adapter_bytes']} B: p50 {r['crl_p50_ms']:.1f} ms (max {r['crl_max_ms']:.1f}) vs bare {r['zenoh_p50_ms']:.2f} ms, {r['versions']} versions"),
    "quickstart": (
        "the quickstart end to end (`coordinator start configs/quickstart.toml`) at grpo.max_policy_lag 0 and 1, three run seeds each: wall time, CPU utilisation of the cores, the matrix it learned (means over the seeds; the issue's starting point: 15 min 38 s at 62 % of 2 cores)",
        [PY, "benches/quickstart.py", "--seeds", "0,1,2"],
        _quickstart_row),
    "quickstart_learner_core": (
        "the quickstart at grpo.max_policy_lag 0 and 1 with the learner on a core of its own: one actor pinned to CPU 0, the learner to CPU 1 (what the overlap can use; on 2 cores the default layout has no idle core)",
        [PY, "benches/quickstart.py", "--runs", "runs/bench-quickstart-learner-core",
         "--set", "actors.count=1", "--set", 'actors.cpus=["0"]', "--set", 'learner.cpus="1"'],
        _quickstart_row),
    "adapter_broadcast": (
        "an adapter frame from the learner's session to 8 actor sessions on one host, through crl's encode, shared-memory put and decode, vs bare puts of the same bytes over TCP and from one filled shared-memory buffer",
        [crl_bin("crl-bench"), "broadcast"],
        lambda r: "; ".join(f"{s['mb']} MB: p50 {s['crl_p50_ms']:.1f} / p99 {s['crl_p99_ms']:.1f} ms (bare TCP {s['bare_p50_ms']:.1f} / {s['bare_p99_ms']:.1f}, "
                            f"bare SHM {s['bare_shm_p50_ms']:.1f} / {s['bare_shm_p99_ms']:.1f})" for s in r["sizes"])),
}


def run(name: str) -> dict:
    """Runs one benchmark (its progress on stderr/stdout as it goes) and returns its JSON line."""
    what, cmd, _ = BENCHES[name]
    print(f"== {name}: {' '.join(cmd)}", flush=True)
    p = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, text=True, env={**os.environ, "CRL_BIN_DIR": str(BIN_DIR)})
    last = None
    for line in p.stdout:
        print(line, end="", flush=True)
        if line.startswith("{"):
            last = line
    if p.wait() != 0 or last is None:
        raise SystemExit(f"benchmark {name} failed (exit {p.returncode}): `{' '.join(cmd)}`")
    return json.loads(last)


def commit() -> str:
    out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True)
    dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT, capture_output=True, text=True)
    return out.stdout.strip() + ("+changes" if dirty.stdout.strip() else "")


def shown(cmd: list[str]) -> str:
    """The command as a user types it from the repository root."""
    parts = [".venv/bin/python" if c == PY else os.path.relpath(c, ROOT) if c.startswith(str(ROOT)) else c for c in cmd]
    return shlex.join(parts)


def render(store: dict) -> str:
    lines = ["# Benchmark results", "",
             "Written by `benches/results.py` (`make bench`): each row's command measures crl against its baseline",
             "in the same run (ratios: these machines are noisy). Re-measure one with",
             "`.venv/bin/python benches/results.py --only NAME`.", "",
             "| benchmark | what | command | result | build | cores | commit, date |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    for name, (what, cmd, fmt) in BENCHES.items():
        e = store.get(name)
        if e is None:
            lines.append(f"| {name} | {what} | `{shown(cmd)}` | not measured yet | | | |")
            continue
        lines.append(f"| {name} | {what} | `{e['command']}` | {fmt(e['result'])} | {e['build']} | {e['cores']} | {e['commit']}, {e['date']} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="*", choices=sorted(BENCHES), help="benchmarks to run (default: all)")
    ap.add_argument("--render", action="store_true", help="only write RESULTS.md from results.json")
    a = ap.parse_args()
    store = json.loads(STORE.read_text()) if STORE.exists() else {}
    names = [] if a.render else (a.only or list(BENCHES))
    for name in names:
        result = run(name)
        store[name] = {"result": result, "command": shown(BENCHES[name][1]), "build": BIN_DIR.name, "cores": len(os.sched_getaffinity(0)),
                       "commit": commit(), "date": datetime.date.today().isoformat()}
        STORE.write_text(json.dumps(store, indent=1, sort_keys=True) + "\n")
    OUT.write_text(render(store))
    print(f"wrote {OUT.relative_to(ROOT)}", file=sys.stderr)


if __name__ == "__main__":
    main()
