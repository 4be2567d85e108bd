"""Benchmark: the quickstart end to end, at ``grpo.max_policy_lag`` 0 and 1, side by side in one
command: wall time, CPU utilisation of the machine's cores, and the matrix it learned.

    .venv/bin/python benches/quickstart.py              # both lags, one run each (about 11 min on 2 cores)
    .venv/bin/python benches/quickstart.py --lags 0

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
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(os.environ.get("CRL_BIN_DIR") or ROOT / "target" / "debug")
METRICS = ("AVG", "dAVG", "NBT", "FWT", "ZS", "dZS")


def children_cpu_s() -> float:
    """User + system seconds of every child process waited for so far (and theirs)."""
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def run_quickstart(lag: int, run_dir: Path) -> dict:
    """One quickstart at ``lag``; its wall time, CPU time and matrix metrics."""
    shutil.rmtree(run_dir, ignore_errors=True)
    cmd = [str(BIN / "coordinator"), "start", "configs/quickstart.toml", "--run-dir", str(run_dir),
           "--set", f"grpo.max_policy_lag={lag}"]
    print(f"== lag {lag}: {' '.join(cmd)}", flush=True)
    cpu0, t0 = children_cpu_s(), time.monotonic()
    # the coordinator's progress line goes to this terminal; its log lines to stderr
    subprocess.run(cmd, cwd=ROOT, check=True, stdout=sys.stderr)
    wall, cpu = time.monotonic() - t0, children_cpu_s() - cpu0
    m = json.loads((run_dir / "success_matrix.json").read_text())["metrics"]
    cores = os.cpu_count() or 1
    return {"lag": lag, "wall_s": round(wall, 1), "cpu_s": round(cpu, 1),
            "cpu_utilisation": round(cpu / (wall * cores), 3),
            **{k: (None if m.get(k) is None else round(m[k], 3)) for k in METRICS}}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--lags", default="0,1", help="comma-separated grpo.max_policy_lag values")
    ap.add_argument("--runs", type=Path, default=ROOT / "runs" / "bench-quickstart")
    a = ap.parse_args()
    rows = [run_quickstart(int(lag), a.runs / f"lag{lag}") for lag in a.lags.split(",")]
    for r in rows:
        print(f"lag {r['lag']}: {r['wall_s'] / 60:.1f} min, CPU {100 * r['cpu_utilisation']:.0f} % of "
              f"{os.cpu_count()} cores, AVG {r['AVG']} ΔAVG {r['dAVG']} NBT {r['NBT']} FWT {r['FWT']} "
              f"ZS {r['ZS']}", flush=True)
    out = {"bench": "quickstart", "cores": os.cpu_count(), "runs": rows,
           "issue_baseline": {"wall_s": 938.0, "cpu_utilisation": 0.62}}
    if len(rows) > 1:
        out["wall_ratio_to_first"] = [round(r["wall_s"] / rows[0]["wall_s"], 3) for r in rows]
    print(json.dumps(out))


if __name__ == "__main__":
    main()
