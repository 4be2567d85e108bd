"""`make mutants`: mutation testing of crl's core, and the share of mutants its tests kill.

Each module of the core is mutated, one small change at a time (an operator flipped, a
return value replaced, a condition negated), and its tests run against every mutant: a test
suite that lets a mutant live has not checked what that code does. Rust modules go through
cargo-mutants (in a git worktree of HEAD under target/mutants/, with a target directory of its
own there, so that no mutant ever replaces target/debug's binaries), Python modules through mutmut (in a copy of python/). The
per-module table goes into docs/testing.md between its mutants markers, and every survivor
into target/mutants/survivors.txt.

    python scripts/mutants.py                 # every module (hours on 2 cores)
    python scripts/mutants.py --only queue    # the modules whose name contains "queue"
"""
from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
WORK = ROOT / "target" / "mutants"
DOC = ROOT / "docs" / "testing.md"
BEGIN, END = "<!-- mutants: written by scripts/mutants.py -->", "<!-- /mutants -->"

# (module, Rust file, regex on mutant names or None): the core the issue names — GRPO
# advantages and groups, batch assembly, the queue and leases, admission and validation, metrics.
RUST = [
    ("GRPO groups and advantages", "learner/src/groups.rs", None),
    ("update batch assembly", "learner/src/trainer.rs", r"append|same_rows|Batch::"),
    ("work queue and leases", "coordinator/src/queue.rs", None),
    ("success-matrix metrics", "coordinator/src/metrics.rs", None),
    ("event admission", "coordinator/src/events.rs", None),
    ("name validation", "proto/src/names.rs", None),
    ("actor adapter admission", "actor/src/adapters.rs", None),
    ("learner inbox bounds", "learner/src/inbox.rs", None),
    ("evaluation result admission", "coordinator/src/ledger/evaluation.rs", None),
    ("learner episode admission", "learner/src/admission.rs", None),
]
# (module, files under python/, the tests that guard them): the GRPO loss and the methods.
# The shared interface's tests, then each method's own file.
SHARED = "tests/test_methods.py"
METHOD_TESTS = [SHARED] + [f"tests/test_methods_{m}.py" for m in ("ewc", "replay", "sft", "dwe", "retain")]
PYTHON = [
    ("GRPO loss", ["crl/grpo.py"], ["tests/test_grpo.py"]),
] + [
    # The methods one file each (`--only methods` runs them together, against every method
    # test; `--only EWC` one of them, against its own tests and the shared interface's), so
    # that each method has a score of its own and the set can run in pieces.
    (f"methods: {name}", files, tests) for name, files, tests in [
        ("the interface and registry", ["crl/methods/__init__.py", "crl/methods/base.py"], METHOD_TESTS),
        ("EWC", ["crl/methods/ewc.py", "crl/methods/fisher.py"], [SHARED, "tests/test_methods_ewc.py"]),
        ("ER and DER", ["crl/methods/replay.py"], [SHARED, "tests/test_methods_replay.py"]),
        ("per-task adapters", ["crl/methods/dwe.py"], [SHARED, "tests/test_methods_dwe.py"]),
        ("RETAIN", ["crl/methods/retain.py"], [SHARED, "tests/test_methods_retain.py"]),
        ("SFT", ["crl/methods/sft.py"], [SHARED, "tests/test_methods_sft.py"]),
        ("SLCA", ["crl/methods/slca.py"], [SHARED]),
    ]
]


def say(line: str) -> None:
    """A status line (the runs take minutes to hours)."""
    print(f"[mutants {time.strftime('%H:%M:%S')}] {line}", flush=True)


def worktree() -> Path:
    """A clean checkout of HEAD for cargo-mutants to mutate in place."""
    tree = WORK / "tree"
    if tree.exists():
        subprocess.run(["git", "worktree", "remove", "--force", str(tree)], cwd=ROOT, check=False)
        shutil.rmtree(tree, ignore_errors=True)
    subprocess.run(["git", "worktree", "prune"], cwd=ROOT, check=True)
    subprocess.run(["git", "worktree", "add", "--detach", str(tree), "HEAD"], cwd=ROOT, check=True,
                   capture_output=True)
    # The learner embeds the project venv's Python (.cargo/config.toml names it relative to
    # the checkout).
    (tree / ".venv").symlink_to(ROOT / ".venv")
    return tree


def rust_module(tree: Path, name: str, file: str, regex: str | None) -> dict:
    """cargo-mutants on one file (its package's tests); the outcome of each mutant."""
    out = WORK / "rust" / re.sub(r"\W+", "-", name)
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    # In place (one mutant at a time): the worktree is a copy already, and copies of it would
    # each need a target directory of their own.
    cmd = ["cargo", "mutants", "--in-place", "-d", str(tree), "-f", file, "--baseline=skip",
           "-o", str(out), "--timeout", "60", "--build-timeout", "900", "--no-shuffle"]
    if regex:
        cmd += ["--re", regex]
    say(f"{name}: {file}")
    # A target directory of its own: mutants build the binaries too, and those must never
    # replace target/debug's (the first module builds the dependencies once, minutes).
    env = {**os.environ, "CARGO_TARGET_DIR": str(WORK / "target")}
    subprocess.run(cmd, cwd=tree, env=env, check=False)
    found = out / "mutants.out" / "outcomes.json"
    if not found.exists():
        sys.exit(f"cargo-mutants wrote no {found}: see its output above")
    outcomes = json.loads(found.read_text())["outcomes"]
    rows = []
    for o in outcomes:
        scenario = o["scenario"]
        if not isinstance(scenario, dict) or "Mutant" not in scenario:
            continue  # the baseline
        m = scenario["Mutant"]
        rows.append({"mutant": f"{m['file']}:{m['span']['start']['line']}: {m.get('name') or describe(m)}",
                     "status": {"CaughtMutant": "killed", "MissedMutant": "survived", "Timeout": "timeout",
                                "Unviable": "unviable"}.get(o["summary"], o["summary"])})
    tree_commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=tree, capture_output=True,
                                 text=True).stdout.strip()
    return {"module": name, "where": file, "mutants": rows, "commit": tree_commit}


def describe(m: dict) -> str:
    """A cargo-mutants mutant in words, for versions whose JSON has no `name`."""
    fn = (m.get("function") or {}).get("function_name", "")
    return f"replace {m.get('genre', '')} with {m.get('replacement', '')} in {fn}".strip()


def python_modules(only: str, jobs: int) -> list[dict]:
    """mutmut on the Python core, in a copy of python/ whose other modules are left as they are."""
    stage = WORK / "python"
    shutil.rmtree(stage, ignore_errors=True)
    stage.mkdir(parents=True)
    for part in ("crl", "tests"):
        shutil.copytree(ROOT / "python" / part, stage / part, ignore=shutil.ignore_patterns("__pycache__"))
    chosen = [m for m in PYTHON if only in m[0]]
    if not chosen:
        return []
    core = [f for _, files, _ in chosen for f in files]
    keep = sorted(str(p.relative_to(stage)) for p in (stage / "crl").rglob("*.py")
                  if not any(str(p.relative_to(stage)).startswith(c) for c in core))
    tests = sorted({t for _, _, ts in chosen for t in ts})
    (stage / "setup.cfg").write_text("[mutmut]\npaths_to_mutate=crl/\ndo_not_mutate=\n" + "".join(f"    {k}\n" for k in keep)
                                     + "tests_dir=\n" + "".join(f"    {t}\n" for t in tests))
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env.setdefault("MUJOCO_GL", "egl")
    # One torch thread per mutant: mutmut forks a child per mutant, `--max-children` of them
    # at once, and a pool sized from every CPU in each would fight the others.
    env.setdefault("OMP_NUM_THREADS", "1")
    mutmut = ROOT / ".venv" / "bin" / "mutmut"
    say(f"python: {', '.join(core)} against {', '.join(tests)}")
    subprocess.run([str(mutmut), "run", "--max-children", str(jobs)], cwd=stage, env=env, check=False)
    listed = subprocess.run([str(mutmut), "results", "--all", "true"], cwd=stage, env=env, capture_output=True,
                            text=True).stdout
    found = re.findall(r"^\s*(\S+): (.+)$", listed, re.M)
    out = []
    for name, files, _ in chosen:
        rows = [{"mutant": m, "status": s.strip()} for m, s in found if any(in_file(m, f) for f in files)]
        out.append({"module": name, "where": ", ".join(f"python/{f}" for f in files), "mutants": rows})
    return out


def in_file(mutant: str, file: str) -> bool:
    """Whether mutmut's mutant (`crl.methods.ewc.x_penalty__mutmut_3`: the module, then the
    function) is in `file` (`crl/methods/ewc.py`, a package's `__init__.py`, or a folder)."""
    if file.endswith("/"):
        return mutant.startswith(file.replace("/", "."))
    module = file.removesuffix(".py").removesuffix("/__init__").replace("/", ".")
    return mutant.startswith(module + ".") and "." not in mutant[len(module) + 1:]


#: Outcomes that count as a live mutant: the tests ran and passed, or no test reaches the code.
LIVE = ("survived", "no tests")


def score(rows: list[dict]) -> tuple[int, int, int, float | None]:
    """(mutants that could run, killed, survived, share killed): unviable mutants (they do not
    compile) count for nothing, a timeout counts as killed (the mutant hangs the tests), and
    a mutant that no test reaches survives."""
    ran = [r for r in rows if r["status"] not in ("unviable", "skipped", "not checked")]
    killed = [r for r in ran if r["status"] in ("killed", "timeout")]
    survived = [r for r in ran if r["status"] in LIVE]
    return len(ran), len(killed), len(survived), (len(killed) / len(ran) if ran else None)


def write_doc(results: list[dict]) -> None:
    """The table, between the markers of docs/testing.md."""
    lines = [BEGIN, "", "`make mutants` (each row: the commit and day it ran, its minutes on "
             f"{os.cpu_count()} cores):", "", "| module | where | mutants | killed | survived | killed % | run |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    order = [m[0] for m in RUST] + [m[0] for m in PYTHON]
    for r in sorted(results, key=lambda r: order.index(r["module"]) if r["module"] in order else len(order)):
        n, k, s, share = score(r["mutants"])
        pct = "–" if share is None else f"{100 * share:.0f} %"
        lines.append(f"| {r['module']} | `{r['where']}` | {n} | {k} | {s} | {pct} | {r['commit']} {r['day']}, "
                     f"{r['minutes']:.0f} min |")
    lines += ["", "Survivors: `target/mutants/survivors.txt`; why each one lives is below the table.", "", END]
    text = DOC.read_text() if DOC.exists() else "# Testing\n\n" + BEGIN + "\n" + END + "\n"
    if BEGIN not in text:
        text += "\n" + BEGIN + "\n" + END + "\n"
    head, rest = text.split(BEGIN, 1)
    DOC.write_text(head + "\n".join(lines) + rest.split(END, 1)[1])


def commit() -> str:
    return subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip()


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", default="", help="modules whose name contains this")
    ap.add_argument("--jobs", type=int, default=2, help="Python mutants tested at once (Rust: one at a time)")
    ap.add_argument("--no-doc", action="store_true", help="leave docs/testing.md as it is")
    args = ap.parse_args(argv)
    if shutil.which("cargo-mutants") is None:
        sys.exit("cargo-mutants is missing: `cargo install cargo-mutants --locked` (make mutants does it)")
    # Results accumulate across runs (a module run again replaces its row): the whole core
    # takes hours, and can be run a few modules at a time.
    saved = WORK / "results.json"
    results = {r["module"]: r for r in (json.loads(saved.read_text()) if saved.exists() else [])}
    WORK.mkdir(parents=True, exist_ok=True)

    def keep(r: dict, t0: float) -> None:
        r.update(commit=r.get("commit") or commit(), day=time.strftime("%Y-%m-%d"), minutes=(time.time() - t0) / 60)
        results[r["module"]] = r
        saved.write_text(json.dumps(list(results.values()), indent=1))
        n, k, s, share = score(r["mutants"])
        say(f"{r['module']}: {k}/{n} killed ({'–' if share is None else f'{100 * share:.0f} %'}), {s} survived")

    chosen = [m for m in RUST if args.only in m[0]]
    if chosen:
        tree = worktree()
        for name, file, regex in chosen:
            t0 = time.time()
            keep(rust_module(tree, name, file, regex), t0)
    t0 = time.time()
    for r in python_modules(args.only, max(1, args.jobs)):
        keep(r, t0)
    (WORK / "survivors.txt").write_text("".join(f"{r['module']}: {m['mutant']}\n" for r in results.values()
                                                for m in r["mutants"] if m["status"] in LIVE))
    if not args.no_doc:
        write_doc(list(results.values()))


if __name__ == "__main__":
    main()
