"""Envs stepped as a batch: in worker processes they give the episodes they give in this
process, byte for byte, and a worker's failure is raised with its message."""
import numpy as np
import pytest

from crl.config import default_config
from crl.rollout import Envs, ProcessEnvs, make_envs


def _episodes(envs, steps=12):
    rng = np.random.default_rng(0)
    k = len(envs)
    out = [envs.reset([(i, 100 + i, i % 3) for i in range(k)])]
    for _ in range(steps):
        idx = list(range(0, k, 2)) if len(out) % 3 == 0 else list(range(k))  # a partial batch too
        out.append(envs.step(idx, rng.uniform(-1, 1, (len(idx), 7)).astype(np.float32)))
    return out


def _same(a, b):
    if isinstance(a, dict):
        assert a.keys() == b.keys()
        for k in a:
            _same(a[k], b[k])
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b)
        for x, y in zip(a, b):
            _same(x, y)
    else:
        assert np.array_equal(np.asarray(a), np.asarray(b)), (a, b)


def test_envs_in_worker_processes_step_exactly_as_in_this_process():
    cfg = default_config(suite__name="fixture", suite__image_size=16)
    local = make_envs(cfg, "reach-left", 5)
    workers = make_envs(cfg, "reach-left", 5, processes=2)
    try:
        assert type(local) is Envs and type(workers) is ProcessEnvs and len(workers) == 5
        _same(_episodes(local), _episodes(workers))
    finally:
        local.close()
        workers.close()
    assert all(not p.is_alive() for p in workers.procs)


def test_a_worker_that_cannot_build_its_envs_says_why():
    cfg = default_config(suite__name="fixture", suite__image_size=16)
    with pytest.raises(RuntimeError, match="an env worker process failed: .*no-such-task"):
        ProcessEnvs(cfg, "no-such-task", 2, 2)


class _ChunkOfExpertActions:
    """A chunk policy for the rollout loop: H copies of the fixture expert's first action
    (towards the goal, from proprio = [position, goal]), tokens [B, H, 7] and one log-prob per
    chunk token, as the chunked head returns them."""

    chunk = 4

    def act(self, obs, greedy, seed=None):
        b = len(obs["instruction"])
        p = np.asarray(obs["proprio"])
        actions = np.zeros((b, self.chunk, 7), np.float32)
        actions[:, :, :2] = np.clip((p[:, 2:4] - p[:, :2]) / 0.25, -1, 1)[:, None] * 0.5
        tokens = np.zeros((b, self.chunk, 7), np.int64)
        return tokens, np.full((b, self.chunk * 7), -0.5, np.float32), actions


def test_a_chunk_is_executed_step_by_step_and_stops_at_success_inside_it():
    from crl.rollout import run_episodes

    cfg = default_config(suite__name="fixture", suite__image_size=16)
    envs = make_envs(cfg, "reach-left", 3)
    try:
        eps = run_episodes(_ChunkOfExpertActions(), envs, [(s, s) for s in range(3)], greedy=False, record=True)
    finally:
        envs.close()
    for e in eps:
        assert e["success"], e["length"]
        # one row per decision, each decision as many env steps as it ran; the last decision
        # ended inside its chunk at success unless success fell on the chunk's last step
        assert len(e["tokens"]) == len(e["decision_steps"]) == len(e["rgb"])
        assert sum(e["decision_steps"]) == e["length"]
        assert all(s == 4 for s in e["decision_steps"][:-1]) and 1 <= e["decision_steps"][-1] <= 4
    assert any(e["decision_steps"][-1] < 4 for e in eps), [e["decision_steps"] for e in eps]


def test_the_fixture_rotate_perturbation_turns_each_action_and_an_unknown_one_is_named():
    from crl.envs.fixture import FixtureEnv

    plain, turned = FixtureEnv("reach-right"), FixtureEnv("reach-right", perturbation={"rotate": 90})
    for env in (plain, turned):
        env.reset(0, 0)
    start = turned.pos.copy()
    right = np.zeros(7, np.float32)
    right[0] = 1.0
    turned.step(right)
    # A rightward action moves the dot up by the same 0.25 when the actuator turns it by 90°.
    np.testing.assert_allclose(turned.pos - start, [0.0, 0.25], atol=1e-6)
    p0 = plain.pos.copy()
    plain.step(right)
    np.testing.assert_allclose(plain.pos - p0, [0.25, 0.0], atol=1e-6)
    with pytest.raises(ValueError, match="rotate"):
        FixtureEnv("reach-right", perturbation={"spin": 1})
