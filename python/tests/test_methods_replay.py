"""ER and DER (`crl/methods/replay.py`): what each stores of earlier tasks, how it draws from it,
and the weighted replay loss (a BC loss for ER, logit matching for DER)."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from crl.config import default_config
from crl.trainer import Trainer
from method_fixtures import batch, config, stage


@pytest.mark.parametrize("method", ["er", "der"])
def test_replay_loss_has_its_weight_and_draws_only_from_earlier_tasks(tmp_path, method):
    m = {**default_config()["methods"]}
    m[method] = {"weight": 0.03, "trajectories": 2, "batch": 16}
    t = Trainer(config(method, methods=m), str(tmp_path))
    t.begin_stage(1, ["reach-left"])
    assert t.method.loss(t, {}) is None, "nothing earlier to replay during the first task"
    t.update(batch("reach-left"))
    t.end_stage(1, str(tmp_path / "stage-1"))
    t.begin_stage(2, ["reach-right"])
    assert list(t.method.buffers) == (["reach-left"] if method == "er" else ["stage-1"])
    loss, stats = t.method.loss(t, {})
    raw = next(iter(stats.values()))
    assert float(loss) == pytest.approx(0.03 * raw, rel=1e-5)
    s = t.update(batch("reach-right"))
    assert not s["skipped"]


@pytest.mark.parametrize("method", ["er", "der"])
def test_a_replay_checkpoint_loads_as_weights_only_and_resumes_what_it_replays(tmp_path, method):
    """The checkpoint after task 1 (before its replay data would be gathered for task 2)
    loads with ``torch.load(weights_only=True)``, and the resumed learner replays task 1."""
    m = {**default_config()["methods"]}
    m[method] = {"weight": 0.03, "trajectories": 2, "batch": 16}
    t = Trainer(config(method, methods=m), str(tmp_path))
    t.begin_stage(1, ["reach-left"])
    t.update(batch("reach-left"))
    t.end_stage(1, str(tmp_path / "stage-1"))
    t.save_checkpoint(str(tmp_path / "ckpt"))
    torch.load(tmp_path / "ckpt" / "method.pt", weights_only=True)   # no pickled code
    r = Trainer(config(method, methods=m), str(tmp_path / "r"))
    assert r.load_checkpoint(str(tmp_path / "ckpt"))
    r.begin_stage(2, ["reach-right"])
    assert list(r.method.buffers) == (["reach-left"] if method == "er" else ["stage-1"])
    t.begin_stage(2, ["reach-right"])
    for k, v in t.method.buffers[list(t.method.buffers)[0]].items():
        w = r.method.buffers[list(r.method.buffers)[0]][k]
        assert (list(v) == list(w)) if k == "instruction" else (type(w) is np.ndarray and np.array_equal(v, w)), k


def test_der_refuses_the_flow_head_and_names_what_to_use_instead():
    from crl.methods.replay import DarkExperienceReplay

    cfg = default_config(run={"name": "t", "seed": 0, "method": "der"})
    cfg["policy"]["head"] = "flow"
    with pytest.raises(ValueError) as e:
        DarkExperienceReplay(cfg)
    assert str(e.value) == ('run.method = "der" matches the stored action-token distributions, which the flow head '
                            '(policy.head = "flow") does not have: use a token head or run.method = "er"')


def test_der_keeps_the_last_trajectories_episodes_whole_and_pulls_towards_their_stored_distributions(tmp_path):
    m = {**default_config()["methods"]}
    m["der"] = {"weight": 0.03, "trajectories": 2, "batch": 10**6}
    t = Trainer(config("der", methods=m), str(tmp_path))
    t.begin_stage(1, ["reach-left"])
    b = batch(n_ep=4, steps=5)
    b["episode"] = np.array([0] * 5 + [1] * 5 + [2] * 9 + [3])   # an episode may end at its first step
    b["task"] = [f"task-{e}" for e in b["episode"]]
    t.method.observe(t, b)
    kept = t.method._episodes
    assert [e["task"] for e in kept] == ["task-2", "task-3"]
    for e, ep in zip(kept, (2, 3)):
        assert np.array_equal(e["tokens"], b["tokens"][b["episode"] == ep]) and np.array_equal(e["rgb"], b["rgb"][b["episode"] == ep])
    t.end_stage(1, str(tmp_path / "stage-1"))
    store = t.method.buffers["stage-1"]
    assert store["z"].dtype == np.float32 and store["z"].shape == (10, 7, 256)   # 9 + 1 steps
    perturb = torch.Generator().manual_seed(3)
    with torch.no_grad():
        for _, p in t.policy.trainable_parameters():
            p.add_(torch.randn(p.shape, generator=perturb) * 0.05)
        cur = t.policy.dist_log_probs(store, store["tokens"])
    want = float(((cur - torch.as_tensor(store["z"])) ** 2).mean())
    loss, stats = t.method.loss(t, {})
    assert want > 0 and stats == {"replay_logit_mse": pytest.approx(want, rel=1e-5)}
    assert float(loss) == pytest.approx(0.03 * want, rel=1e-5)


def test_replay_draws_without_replacement_from_run_seed(tmp_path):
    m = {**default_config()["methods"]}
    m["der"] = {"weight": 0.03, "trajectories": 4, "batch": 10**6}
    draws = []
    for k in range(2):
        t = Trainer(config("der", methods=m), str(tmp_path / str(k)))
        t.begin_stage(1, ["reach-left"])
        b = batch(n_ep=4, steps=5)
        b["tokens"] = np.arange(20 * 7).reshape(20, 7) % 256
        t.method.observe(t, b)
        t.end_stage(1, str(tmp_path / str(k) / "stage-1"))
        r = t.method.sample()
        assert sorted(r["tokens"][:, 0].tolist()) == sorted(b["tokens"][:, 0].tolist()), "every stored step once"
        t.method.batch = 6
        draws.append([t.method.sample()["tokens"][:, 0].tolist() for _ in range(3)])
    assert draws[0] == draws[1]


def test_er_replays_noise_free_expert_demonstrations_of_earlier_tasks(tmp_path):
    from crl.rollout import collect_demos

    m = {**default_config()["methods"]}
    m["er"] = {"weight": 0.03, "trajectories": 2, "batch": 16}
    cfg = config("er", methods=m)
    t = Trainer(cfg, str(tmp_path))
    stage(t, 1, "reach-left", out=tmp_path)
    t.begin_stage(2, ["reach-right"])
    got = t.method.buffers["reach-left"]
    want = collect_demos(cfg, ["reach-left"], 2, 0.0, cfg["run"]["seed"] + 2, progress=lambda *_: None)
    assert np.array_equal(got["tokens"], want["tokens"]) and np.array_equal(got["rgb"], want["rgb"])
    assert got["proprio"].dtype == np.float32
    loss, stats = t.method.loss(t, {})
    assert list(stats) == ["replay_bc"] and float(loss) == pytest.approx(0.03 * stats["replay_bc"], rel=1e-5)


def test_der_on_an_autoregressive_head_stores_and_matches_the_distributions_of_the_decoded_tokens(tmp_path):
    """The ar head's token distributions depend on the tokens before them: DER stores and
    compares the distributions along the tokens each step decoded."""
    from crl.policies import vla

    torch.manual_seed(0)
    vla.save_base(vla.VLANet(16, 4, width=32, depth=1, heads=2, head="ar"), tmp_path / "ar.pt")
    m = {**default_config()["methods"]}
    m["der"] = {"weight": 0.03, "trajectories": 2, "batch": 10**6}
    cfg = config("der", methods=m)
    cfg["policy"].update(head="ar", base=str(tmp_path / "ar.pt"))
    t = Trainer(cfg, str(tmp_path))
    t.begin_stage(1, ["reach-left"])
    t.method.observe(t, batch())
    t.end_stage(1, str(tmp_path / "stage-1"))
    store = t.method.buffers["stage-1"]
    with torch.no_grad():
        assert np.allclose(store["z"], t.policy.dist_log_probs(store, store["tokens"]).numpy(), atol=1e-6)
    loss, stats = t.method.loss(t, {})
    assert stats["replay_logit_mse"] == pytest.approx(0.0, abs=1e-10), "at the task's end the policy matches what it stored"
