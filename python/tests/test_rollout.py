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
