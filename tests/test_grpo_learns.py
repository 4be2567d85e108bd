"""Learning, end to end: GRPO through the real coordinator, Rust learner and actors raises
greedy success on a task the base does not solve (tests/configs/learning.toml: reach-right
with its actions turned by 80°), and the same check fails for a learner that does not learn
— one whose learning rate is 0, and one that flips the sign of the advantages
(tests/mutants/flip_advantage). Greedy evaluation on the fixture's fixed states is
deterministic, so a policy whose weights did not move scores exactly the base's row."""
from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

import harness as h

CONFIG = h.CONFIGS / "learning.toml"
MUTANTS = Path(__file__).resolve().parent / "mutants"
# Greedy success must rise by at least 4 of the 16 states; the base reaches 5 of them.
MARGIN = 4 / 16


def learning_run(tmp_path: Path, name: str, *sets: str, environ: dict | None = None) -> dict:
    """One run of the learning config; its matrix, per-state greedy results and LoRA B norm."""
    run_dir = tmp_path / name
    log = tmp_path / f"{name}.coordinator.log"
    c = h.coordinator(CONFIG, run_dir, h.free_port(), *[a for s in sets for a in ("--set", s)],
                      log=log, environ=environ)
    assert h.wait(c, 240, log) == 0, h.logs(run_dir)
    m = h.matrix(run_dir)
    per_state = {k: {e["init_state"]: e["success"] for e in json.loads((run_dir / "eval" / f"stage-{k}.json").read_text())
                     if e["task"] == "reach-right"} for k in (0, 1)}
    return {"before": m["S0"][0], "after": m["S"][0][0], "per_state": per_state,
            "lora_b": lora_b_norm(run_dir / "adapters" / "stage-1" / "adapter_model.safetensors"),
            "learner_log": (run_dir / "logs" / "learner.log").read_text(), "name": name}


def say(r: dict) -> None:
    """The run's greedy success before and after its stage, in the test's output."""
    print(f"{r['name']}: reach-right greedy {r['before']:.3f} -> {r['after']:.3f}, |B| {r['lora_b']:.4f}")


def lora_b_norm(path: Path) -> float:
    """The norm of the adapter's LoRA B matrices: 0 at the base (PEFT initialises B to 0)."""
    from safetensors.numpy import load_file

    tensors = load_file(str(path))
    b = [v for k, v in tensors.items() if "lora_B" in k]
    assert b, f"no lora_B tensor in {path}: {sorted(tensors)[:5]}"
    return float(sum((v.astype("float64") ** 2).sum() for v in b) ** 0.5)


def test_grpo_through_the_coordinator_learner_and_actors_raises_greedy_success_on_a_task_the_base_fails(tmp_path):
    r = learning_run(tmp_path, "learns")
    say(r)
    assert r["before"] <= 0.5, f"the base already solves the learning task ({r['before']}): nothing to learn"
    assert r["after"] - r["before"] >= MARGIN - 1e-9, (r["before"], r["after"])
    assert r["lora_b"] > 0, "the stage adapter equals the base (LoRA B is all zero)"
    gained = [s for s, ok in r["per_state"][1].items() if ok and not r["per_state"][0][s]]
    assert len(gained) >= 4, r["per_state"]


@pytest.mark.parametrize("broken", ["zero learning rate", "flipped advantages"])
def test_a_learner_that_does_not_learn_fails_the_learning_check(tmp_path, broken):
    if broken == "zero learning rate":
        r = learning_run(tmp_path, "lr0", "grpo.lr=0")
        # Weights that never move: the adapter stays the base and greedy scores the base's row.
        assert r["lora_b"] == 0.0
        assert r["per_state"][1] == r["per_state"][0]
    else:
        path = os.pathsep.join([str(MUTANTS / "flip_advantage"), os.environ.get("PYTHONPATH", str(h.ROOT / "python"))])
        r = learning_run(tmp_path, "flipped", environ={"PYTHONPATH": path})
        assert "[mutant] crl.trainer.Trainer.update negates the advantages" in r["learner_log"], \
            "the mutant was not loaded in the learner: this control would prove nothing"
        assert r["lora_b"] > 0, "the flipped learner did not train at all"
    say(r)
    assert r["after"] - r["before"] < MARGIN, (broken, r["before"], r["after"])
