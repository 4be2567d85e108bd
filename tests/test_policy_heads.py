"""Every action head through the whole system: a coordinator, a learner and an actor on the
fixture suite with `policy.head = "chunked"` or `"flow"`: the base is behaviour-cloned for
that head, actors execute chunks step by step and send decisions on the wire, the learner
recomputes exactly the behaviour log-probabilities they sent (the GRPO ratio is 1 before the
update), and the success matrix is written."""
from __future__ import annotations

import json
from collections import Counter

import pytest
from mcap.reader import make_reader

import harness as h

FIXTURE = h.CONFIGS / "fixture.toml"
EPISODES_PER_STAGE = 16
STAGES = 2


# The fixture's base succeeds almost always; Flow-SDE at a higher noise level explores enough
# for groups with unequal returns (equal ones carry no gradient and are not trained on).
SAMPLING = {"chunked": [], "flow": ["--set", "policy.flow.noise_level=1.0"]}


@pytest.mark.parametrize("head", ["chunked", "flow"])
def test_a_run_with_a_chunk_head_trains_on_its_decisions_and_writes_the_matrix(tmp_path, head):
    run = tmp_path / "run"
    p = h.coordinator(FIXTURE, run, h.free_port(), "--actors", "1", "--set", f'policy.head="{head}"',
                      "--set", "policy.chunk=3", "--set", "actors.record=true", *SAMPLING[head])
    assert h.wait(p, 420, run.parent / "run.coordinator.log") == 0, h.logs(run)
    m = h.matrix(run)
    assert len(m["S"]) == STAGES and len(m["S0"]) == 2
    ids = h.accepted_episodes(run)
    assert sorted(ids) == sorted(set(ids)) and len(ids) == STAGES * EPISODES_PER_STAGE
    s = h.learner_summary(run)
    assert s["bad_frames"] == 0 and s.get("refused", 0) == 0, s
    # The base was built for this head (its own cache entry) by `learner pretrain`.
    assert f"-{head}3" in h.logs(run), "the base's file is named for its head and chunk"
    # Before the first optimiser step of an update the learner's log-probs are the actor's:
    # the ratio is 1 (one epoch, one minibatch: the reported ratio is that step's).
    updates = [json.loads(line) for line in (run / "learner" / "metrics.jsonl").read_text().splitlines()]
    trained = [u["stats"] for u in updates if u["event"] == "update" and not u["stats"].get("skipped")]
    assert trained, updates
    for st in trained:
        assert abs(st["ratio"] - 1.0) < 1e-4 and st["approx_kl"] < 1e-6, st
    # Decisions are chunks: the recording's steps name their decision, most decisions ran
    # 3 env steps, none more, and an episode's last decision may stop inside its chunk.
    per_decision: Counter = Counter()
    for rec in sorted((run / "recordings").glob("*.mcap")):
        with open(rec, "rb") as f:
            for _, ch, msg in make_reader(f).iter_messages():
                if ch.topic.endswith("/step"):
                    step = json.loads(msg.data)
                    assert len(step["action"]) == 7
                    per_decision[(rec.name, step["episode_id"], step["decision"])] += 1
    sizes = Counter(per_decision.values())
    assert sizes and max(sizes) == 3 and sizes[3] >= sum(sizes.values()) / 2, sizes


def test_transformers_pi0_runs_through_the_real_learner_and_actors(tmp_path):
    """policy.entry = crl.policies.pi0 (transformers' PI0ForConditionalGeneration, a tiny random
    configuration, LoRA on every linear layer): actors sample chunks with Flow-SDE and send the
    denoising chains, the learner recomputes their log-probs exactly and publishes adapters."""
    run = tmp_path / "run"
    p = h.coordinator(FIXTURE, run, h.free_port(), "--actors", "1", "--set", 'policy.entry="crl.policies.pi0:make"',
                      "--set", 'policy.head="flow"', "--set", "policy.chunk=3", "--set", "policy.options={}",
                      "--set", "policy.flow.noise_level=1.0")
    assert h.wait(p, 420, run.parent / "run.coordinator.log") == 0, h.logs(run)
    assert "nothing to pretrain" in h.logs(run)
    m = h.matrix(run)
    assert len(m["S"]) == STAGES and len(m["S0"]) == 2
    ids = h.accepted_episodes(run)
    assert sorted(ids) == sorted(set(ids)) and len(ids) == STAGES * EPISODES_PER_STAGE
    s = h.learner_summary(run)
    assert s["bad_frames"] == 0 and s.get("refused", 0) == 0 and s["version"] >= 1, s
    updates = [json.loads(line) for line in (run / "learner" / "metrics.jsonl").read_text().splitlines()]
    trained = [u["stats"] for u in updates if u["event"] == "update" and not u["stats"].get("skipped")]
    assert trained, updates
    for st in trained:
        assert abs(st["ratio"] - 1.0) < 1e-4 and st["approx_kl"] < 1e-6, st
    assert (run / "adapters" / "stage-2" / "adapter_model.safetensors").exists()
