"""The paper's study files (configs/study/paper-*.toml) cannot rot: every run of every row
resolves (config keys, tasks, the suite's plan), and a miniature of each runs end to end and
writes the tables the claims are read from. The miniatures take minutes on tabletop: `make
test-studies` runs them (in .ci/run); `make test` runs the resolution checks."""
from __future__ import annotations

import json
import os
import signal
import tomllib
from pathlib import Path

import pytest

import harness as h

STUDIES = sorted((h.ROOT / "configs" / "study").glob("paper-*.toml"))
# The row of each study whose miniature CI runs: one with code of its own (a method, an order,
# a perturbation, a stream, the Fisher/ΔW analysis) that fits CI's time; the rows that build a
# base of their own (small-policy, w192, w288) take minutes more and run with `--miniature`.
MINIATURE_ROW = {"paper-table1": "dwe", "paper-table3": "lora-r4", "paper-order": "reorder-1",
                 "paper-perturbations": "camera-seqft", "paper-extra": "extra-weakest", "paper-long": "seqft",
                 "paper-scale": "w96"}
MINIATURES = os.environ.get("CRL_STUDY_MINIATURES") == "1"


@pytest.mark.skipif(MINIATURES, reason="`make test` checks the resolution; `make test-studies` runs the miniatures")
def test_every_paper_study_has_a_miniature_row_and_every_run_resolves():
    assert {p.stem for p in STUDIES} == set(MINIATURE_ROW), "a study file without a CI miniature row"
    for study in STUDIES:
        r = h.run_cli("coordinator", "study", str(study), "--check", timeout=300)
        assert r.returncode == 0 and f"{study}: ok" in r.stdout, (study, r.stdout, r.stderr[-2000:])
        runs = int(r.stdout.split("ok — ")[1].split(" runs")[0])
        assert runs % 3 == 0, f"{study.name}: three seeds for every row ({runs} runs)"
        # `coordinator claims` judges a row with more than three seeds as extended after a look
        # at three (claims/verdict.rs: PLANNED_SEEDS): every file plans exactly three.
        assert len(tomllib.loads(study.read_text())["study"]["seeds"]) == 3, study.name


def test_a_row_that_does_not_resolve_names_the_study_row_and_key(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(f'[study]\nname = "bad"\nconfig = "{h.ROOT / "configs" / "quickstart.toml"}"\nmethods = []\n'
                   'seeds = [0]\n[study.variants]\nfine = ["grpo.lr=1e-4"]\ntypo = ["grpo.learning_rate=1e-4"]\n')
    r = h.run_cli("coordinator", "study", str(bad), "--check", timeout=120)
    assert r.returncode != 0 and "row typo" in r.stderr and "learning_rate" in r.stderr, r.stderr[-2000:]


def test_more_seeds_for_one_row_resolve_and_a_seed_given_twice_is_refused():
    table1 = h.ROOT / "configs" / "study" / "paper-table1.toml"
    r = h.run_cli("coordinator", "study", str(table1), "--check", "--rows", "seqft", "--seeds", "0,1,2,3,4,5,6",
                  timeout=120)
    assert r.returncode == 0 and "ok — 7 runs (1 rows × 7 seeds)" in r.stdout, (r.stdout, r.stderr[-2000:])
    r = h.run_cli("coordinator", "study", str(table1), "--check", "--seeds", "3,4,3", timeout=120)
    assert r.returncode != 0 and "seed 3 is given twice" in r.stderr, r.stderr[-2000:]


@pytest.mark.skipif(MINIATURES, reason="`make test` checks it")
def test_the_claims_table_is_the_one_the_recorded_runs_give(tmp_path):
    # docs/claims.md is generated from results/, never typed: a record committed without it
    # regenerated, or a table edited by hand, fails here.
    out = tmp_path / "claims.md"
    r = h.run_cli("coordinator", "claims", "--runs", "results", "--out", str(out), timeout=120)  # at the root
    assert r.returncode == 0, r.stderr[-2000:]
    assert out.read_text() == (h.ROOT / "docs" / "claims.md").read_text(), \
        "docs/claims.md is not what results/ gives: run `target/release/coordinator claims` and commit it"


@pytest.mark.skipif(not MINIATURES, reason="minutes of tabletop runs: `make test-studies` (CI) sets CRL_STUDY_MINIATURES=1")
@pytest.mark.parametrize("study", STUDIES, ids=lambda p: p.stem)
def test_the_miniature_of_a_study_runs_and_writes_its_tables(study, tmp_path):
    row = MINIATURE_ROW[study.stem]
    out = tmp_path / study.stem
    log = tmp_path / f"{study.stem}.log"
    record = tmp_path / "record"
    argv = ["coordinator", "study", str(study), "--miniature", "--rows", row, "--out", str(out), "--record", str(record)]
    p = h.start([*argv, "--listen", f"tcp/127.0.0.1:{h.free_port()}"], log)
    run = out / f"{row}-s0"
    if study.stem == "paper-long":
        # Interrupted after its first stage (Ctrl-C), the same command continues the run from
        # there instead of starting it again.
        state = run / "state.json"
        h.wait_for(lambda: state.exists() and json.loads(state.read_text())["stages_done"] >= 1, 600, "stage 1's row")
        p.send_signal(signal.SIGINT)
        assert h.wait(p, 120, log) != 0
        assert "the same study command continues it" in log.read_text(), log.read_text()[-4000:]
        assert not json.loads(state.read_text())["finished"]
        p = h.start([*argv, "--listen", f"tcp/127.0.0.1:{h.free_port()}"], log)
        h.wait_for(lambda: "resuming" in h.plain_log(log), 60, "the study to continue the run")
        assert "moved it aside" not in h.plain_log(log), log.read_text()[-4000:]
    assert h.wait(p, 900, log) == 0, log.read_text()[-4000:]
    m = h.matrix(run)
    # The miniature's budgets: 4 evaluated states per task, 2 of them trained on.
    st = m["states"]
    assert st["trained_states"] == [2] * len(m["tasks"]) and st["unseen_states"] == [2] * len(m["tasks"]), st
    assert len(m["S"]) == (1 if '"multitask"' in (run / "config.toml").read_text() else len(m["tasks"]))
    report = (out / "report.md").read_text()
    cells = [c.strip().strip("*") for c in next(ln for ln in report.splitlines() if ln.startswith(f"| {row} |")).split("|")[2:-1]]
    assert cells[0] == "1" and cells[1] == f"{100 * m['metrics']['AVG']:.1f}", (cells, m["metrics"])
    assert "On unseen initial states of the same tasks" in report, report
    png = out / "rows" / row / "plots" / "states.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and f"(rows/{row}/plots/states.png)" in report, report
    if study.stem in ("paper-table3", "paper-scale"):
        # Table 4: the update's geometry and Fisher energy beside the run's NBT.
        a = json.loads((run / "analysis.json").read_text())
        assert a["geometry"]["layers"] >= 0 and 0 <= a["fisher_energy"]["mean"] <= 1, a
        line = next(ln for ln in report.splitlines() if ln.startswith(f"| {row} | 1 | {a['mode']} |"))
        assert "`coordinator analyze`" in report and line.split("|")[-2].strip() == f"{100 * m['metrics']['NBT']:.1f}", line
    # The run's record: what the tables are computed from, without the weights.
    kept = record / f"{study.stem}-miniature" / f"{row}-s0"
    assert json.loads((kept / "success_matrix.json").read_text()) == m
    assert sorted(p.name for p in (kept / "eval").iterdir()) == sorted(p.name for p in (run / "eval").iterdir())
    assert not (kept / "adapters").exists() and not (kept / "metrics.jsonl").exists(), sorted(kept.iterdir())
    if study.stem != "paper-table3":
        return
    # Another checkout with the record and no runs: the run is restored, not run again, and
    # the report's row is the same (once, on the study whose record holds an analysis too).
    again, log2 = tmp_path / "again", tmp_path / "again.log"
    p = h.start(["coordinator", "study", str(study), "--miniature", "--rows", row, "--out", str(again),
                 "--record", str(record), "--listen", f"tcp/127.0.0.1:{h.free_port()}"], log2)
    assert h.wait(p, 300, log2) == 0, log2.read_text()[-4000:]
    text = log2.read_text()
    assert "restored from its record" in text and "run 1/1" in text and "already complete" in text, text[-4000:]
    assert not (again / f"{row}-s0" / "adapters").exists(), "restored, not run"
    row_line = next(ln for ln in (again / "report.md").read_text().splitlines() if ln.startswith(f"| {row} |"))
    assert row_line == next(ln for ln in report.splitlines() if ln.startswith(f"| {row} |"))
    assert "`coordinator analyze`" in (again / "report.md").read_text()
