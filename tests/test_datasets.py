"""The field's dataset format, end to end with real processes: scripted-expert episodes
recorded by `actor rollout --record`, written by `coordinator export --lerobot` as a
LeRobotDataset, then named as `suite.demos` of an ER run: the coordinator builds the run's base
from the dataset (not from the expert), ER replays the dataset's demonstrations, and the
analysis computes its Fisher energy from them."""
from __future__ import annotations

import json
import tomllib
from pathlib import Path

import pyarrow.parquet as pq

import harness as h
from crl.policies.checkpoint import demos_fingerprint

TASKS = ["reach-left", "reach-right", "reach-up", "reach-down"]  # every task the fixture base clones


def test_recorded_episodes_export_as_a_lerobot_dataset_that_builds_the_base_and_feeds_er(tmp_path):
    recordings = []
    for task in TASKS:
        rec = tmp_path / f"{task}.mcap"
        r = h.run_cli("actor", "rollout", "--suite", "fixture", "--task", task, "--policy", "expert", "--episodes", "6",
                      "--envs", "3", "--image-size", "16", "--record", str(rec))
        assert r.returncode == 0, r.stderr[-3000:]
        recordings.append(str(rec))
    ds = tmp_path / "demos"
    r = h.run_cli("coordinator", "export", *recordings, "--lerobot", str(ds), "--successful")
    assert r.returncode == 0, r.stdout + r.stderr
    assert "24 episodes" in r.stdout and "4 tasks" in r.stdout and "observation.images.rgb" in r.stdout, r.stdout
    info = json.loads((ds / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["total_episodes"] == 24
    episodes = pq.read_table(ds / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pydict()
    assert sorted(set(episodes["crl/task"])) == sorted(TASKS) and all(episodes["crl/success"])
    again = h.run_cli("coordinator", "export", *recordings, "--lerobot", str(ds))
    assert again.returncode != 0 and "exists" in again.stderr, "an export never overwrites a dataset"

    run = tmp_path / "run"
    p = h.coordinator(h.CONFIGS / "fixture.toml", run, h.free_port(), "--actors", "2",
                      "--set", 'run.method="er"', "--set", f'suite.demos="{ds}"',
                      # a slower dot on stage 2's task: the base fails some of it, so its groups
                      # have a gradient, and ER's replay term is part of those updates
                      "--set", "suite.perturbations={reach-right={gain=0.3}}")
    assert h.wait(p, 400, run.parent / "run.coordinator.log") == 0, h.logs(run)
    m = h.matrix(run)
    assert len(m["S"]) == 2 and all(len(row) == 2 for row in m["S"])
    # The base was cloned from the dataset, into a checkpoint of its own (the dataset's
    # fingerprint is in its name's hash), and reaches the recipe's target.
    base = Path(tomllib.loads((run / "config.toml").read_text())["policy"]["base"])
    summary = json.loads(Path(f"{base}.json").read_text())
    assert summary["demos_from"]["fingerprint"] == demos_fingerprint(ds), summary
    assert summary["demos"] == 24 and summary["train_mean"] >= 0.5, summary
    # ER replayed stage 1's task from the dataset during stage 2.
    learner = (run / "logs" / "learner.log").read_text()
    assert f"[demos] 6 demonstrations of reach-left from {ds}" in learner, learner[-3000:]
    updates = [json.loads(line) for line in (run / "learner" / "metrics.jsonl").read_text().splitlines()]
    assert any(u.get("stage") == 2 and "replay_bc" in u.get("stats", {}) for u in updates), "ER's term never ran"

    r = h.run_cli("coordinator", "analyze", str(run), timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "[demos]" in r.stdout and str(ds) in r.stdout, "the Fisher energy's demonstrations came from the dataset"
    assert (run / "analysis.json").exists()
