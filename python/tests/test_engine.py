"""The actor's embedded engine (``crl.engine.ActorEngine``): a policy call padded to the
actor's slot count, each row from its episode's own stream, and the probe that says whether a
row may change place in the batch, which filling a work item's tail needs."""
import json

import numpy as np
import pytest
import torch

from crl.engine import ActorEngine
from crl.policies import vla
from test_policy import SMALL, cfg_for

ROWS = 8


@pytest.fixture(scope="module")
def config(tmp_path_factory):
    """A fixture-suite config with a random base of the fixture's shapes, as JSON."""
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("base") / "fixture-vla.pt"
    vla.save_base(vla.VLANet(image_size=16, proprio_dim=4, **SMALL), path)
    return json.dumps(cfg_for(str(path)))


def observations(engine: ActorEngine, n: int, first: int = 0) -> list[dict]:
    """The first observations of ``n`` episodes of reach-left, initial states first..first+n-1."""
    return [engine.reset(slot, "reach-left", 100 + first + slot, first + slot) for slot in range(n)]


def test_a_call_of_few_rows_is_padded_to_the_slot_count_and_its_rows_are_those_of_a_full_batch(config):
    """Three live episodes in an actor of eight slots: the engine returns three rows, each
    bitwise what the same episode's row is in a full batch of eight (the other five rows other
    episodes), so an episode's decision does not depend on how many others were live."""
    engine = ActorEngine(config)
    torch.manual_seed(3)
    with torch.no_grad():
        for _, p in engine.policy.trainable_parameters():
            p.add_(torch.randn(p.shape) * 0.05)
    obs = observations(engine, ROWS)
    seeds = [7 * 1_000_003 + k for k in range(ROWS)]
    few = engine.act([0, 1, 2], obs[:3], False, seeds[:3], ROWS)
    others = obs[:3] + observations(engine, ROWS - 3, first=20)[: ROWS - 3]
    full = engine.act(list(range(ROWS)), others, False, seeds[:3] + [99 + k for k in range(ROWS - 3)], ROWS)
    assert [a.shape[0] for a in few] == [3, 3, 3]
    for a, b in zip(few, full):
        np.testing.assert_array_equal(a, b[:3])
    unpadded = engine.act([0, 1, 2], obs[:3], False, seeds[:3], 0)
    assert all(a.shape[0] == 3 for a in unpadded)


def test_the_probe_says_whether_every_row_comes_out_the_same_at_every_place_in_the_batch(config):
    """Unknown until the first call; then the probe's answer is what trying each row at every
    position of a batch of eight shows (on this CPU, for this policy). A policy whose rows
    carry their place (a log-prob shifted by 1e-6 per row) is found out. The expert's rows are
    independent and the random policy's are not, without a probe."""
    engine = ActorEngine(config)
    assert engine.rows_independent() is None
    obs = observations(engine, ROWS)
    seeds = list(range(ROWS))
    ref = engine.act(list(range(ROWS)), obs, False, seeds, ROWS)
    everywhere = True
    for k in range(1, ROWS):
        order = list(np.roll(np.arange(ROWS), k))
        out = engine.act(order, [obs[i] for i in order], False, [seeds[i] for i in order], ROWS)
        everywhere &= all(np.array_equal(a, r[order]) for a, r in zip(out, ref))
    assert engine.rows_independent() is everywhere

    placed = ActorEngine(config)
    act = placed.policy.act

    def carries_its_place(obs, greedy, seed=None):
        sample, logp, actions = act(obs, greedy, seed)
        return sample, logp + 1e-6 * np.arange(len(logp), dtype=np.float32)[:, None], actions

    placed.policy.act = carries_its_place
    placed.act(list(range(ROWS)), observations(placed, ROWS), False, seeds, ROWS)
    assert placed.rows_independent() is False

    assert ActorEngine(config, "expert").rows_independent() is True
    assert ActorEngine(config, "random").rows_independent() is False
