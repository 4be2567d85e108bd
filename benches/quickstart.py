"""Benchmark: the quickstart end to end, at ``grpo.max_policy_lag`` 0 and 1, side by side in one
command: wall time, CPU utilisation of the machine's cores, and the matrix it learned.

    .venv/bin/python benches/quickstart.py              # both lags, one run each (10-12 min on 2 cores)
    .venv/bin/python benches/quickstart.py --lags 0
    .venv/bin/python benches/quickstart.py --seeds 0,1,2       # each lag at three run seeds (`make bench-quickstart`)
    .venv/bin/python benches/quickstart.py --set actors.count=1 --set 'actors.cpus=["0"]' \
        --set 'learner.cpus="1"'                               # the learner on a core of its own

Each run is ``coordinator start configs/quickstart.toml`` in a fresh run directory under
``--runs`` (the base policy comes from the checkout's shipped one, as ``make quickstart``
uses it). Wall time is from the process start to its exit; CPU time is every descendant's
user + system time (the coordinator waits for its learner and actors, so their times are
counted in its children's); utilisation is CPU time / (wall × cores). The matrix's AVG,
ΔAVG, NBT, FWT, ZS and ΔZS come from the run's ``success_matrix.json``. The figure the
issue started from (15 min 38 s, 62 % of two cores, ΔAVG ≥ 0.20 asked for) is printed beside
the result for reference: it was measured on an older tree, not in this command.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

from bins import ROOT, crl_bin  # noqa: E402 (benches/ is the script directory)
METRICS = ("AVG", "dAVG", "NBT", "FWT", "ZS", "dZS")


def children_cpu_s() -> float:
    """User + system seconds of every child process waited for so far (and theirs)."""
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def run_quickstart(lag: int, seed: int, sets: list[str], run_dir: Path) -> dict:
    """One quickstart at ``lag`` and run seed ``seed`` (with ``sets``, more ``--set KEY=VALUE``
    overrides); its wall time, CPU time and matrix metrics."""
    shutil.rmtree(run_dir, ignore_errors=True)
    cmd = [crl_bin("coordinator"), "start", "configs/quickstart.toml", "--run-dir", str(run_dir),
           "--set", f"grpo.max_policy_lag={lag}", "--set", f"run.seed={seed}"]
    for kv in sets:
        cmd += ["--set", kv]
    print(f"== lag {lag}, seed {seed}: {' '.join(cmd)}", flush=True)
    cpu0, t0 = children_cpu_s(), time.monotonic()
    # the coordinator's progress line goes to this terminal; its log lines to stderr
    subprocess.run(cmd, cwd=ROOT, check=True, stdout=sys.stderr)
    wall, cpu = time.monotonic() - t0, children_cpu_s() - cpu0
    m = json.loads((run_dir / "success_matrix.json").read_text())["metrics"]
    cores = os.cpu_count() or 1
    return {"lag": lag, "seed": seed, "wall_s": round(wall, 1), "cpu_s": round(cpu, 1),
            "cpu_utilisation": round(cpu / (wall * cores), 3),
            **{k: (None if m.get(k) is None else round(m[k], 3)) for k in METRICS}}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--lags", default="0,1", help="comma-separated grpo.max_policy_lag values")
    ap.add_argument("--seeds", default="0", help="comma-separated run.seed values, each run at every lag")
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                    help="more config overrides for every run (the layout, say)")
    ap.add_argument("--runs", type=Path, default=ROOT / "runs" / "bench-quickstart")
    a = ap.parse_args()
    lags, seeds = [int(x) for x in a.lags.split(",")], [int(x) for x in a.seeds.split(",")]
    # seeds outside, lags inside: each seed's runs at every lag are next to each other in time
    rows = [run_quickstart(lag, seed, a.sets, a.runs / f"lag{lag}-seed{seed}") for seed in seeds for lag in lags]
    for r in rows:
        print(f"lag {r['lag']} seed {r['seed']}: {r['wall_s'] / 60:.1f} min, CPU {100 * r['cpu_utilisation']:.0f} % of "
              f"{os.cpu_count()} cores, AVG {r['AVG']} ΔAVG {r['dAVG']} NBT {r['NBT']} FWT {r['FWT']} "
              f"ZS {r['ZS']}", flush=True)
    per_lag = [{"lag": lag, "seeds": seeds,
                **{k: round(statistics.mean(r[k] for r in rows if r["lag"] == lag), 3) for k in ("wall_s", "cpu_utilisation", "AVG", "dAVG", "NBT")}}
               for lag in lags]
    out = {"bench": "quickstart", "cores": os.cpu_count(), "sets": a.sets, "runs": rows, "mean_over_seeds": per_lag,
           "issue_baseline": {"wall_s": 938.0, "cpu_utilisation": 0.62}}
    if len(per_lag) > 1:
        out["wall_ratio_to_first"] = [round(r["wall_s"] / per_lag[0]["wall_s"], 3) for r in per_lag]
    print(json.dumps(out))


if __name__ == "__main__":
    main()
