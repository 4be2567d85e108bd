"""The SFT ablation (`crl/methods/sft.py`): behaviour cloning on the stage's expert demonstrations
instead of the RL loss, its steps per round, its draws and its resume."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from crl.config import default_config
from crl.trainer import Trainer
from method_fixtures import batch, config


def test_sft_learns_the_current_tasks_demonstrations_instead_of_the_rl_loss(tmp_path):
    """The `sft` ablation: each round is behaviour cloning on demonstrations of the stage's
    task (their log-likelihood rises); the rollout batch's advantages are not used (a batch
    whose advantages are all zero still updates), and a round runs ceil(steps / rounds) steps."""
    methods = {**default_config()["methods"], "sft": {"demos_per_task": 4, "steps": 12, "batch": 32, "noise": 0.1}}
    cfg = config("sft", methods=methods, stage={"episodes_per_task": 16})   # 16 / (4·1) = 4 rounds
    t = Trainer(cfg, str(tmp_path))
    t.begin_stage(1, ["reach-left"])
    sft = t.method
    assert sft.steps_per_update == 3                                       # ceil(12 / 4)
    assert set(sft.data["task"]) == {"reach-left"} and len(sft.data["tokens"]) > 0

    def demo_nll():
        d = sft.data
        obs = {"rgb": d["rgb"], "proprio": d["proprio"], "instruction": list(d["instruction"])}
        with torch.no_grad():
            return float(-t.policy.log_probs(obs, torch.as_tensor(d["tokens"])).mean())

    before = demo_nll()
    b = batch()
    b["advantages"][:] = 0.0                                               # no RL signal at all
    for _ in range(4):
        s = t.update(b)
        assert not s["skipped"] and s["sft_steps"] == 3, s
    assert demo_nll() < before - 0.1, (before, demo_nll())
    assert t.version == 4


@pytest.mark.parametrize("episodes, steps, want", [(18, 13, 4), (2, 13, 13), (18, 3, 1)])
def test_sft_runs_ceil_steps_over_rounds_per_update(tmp_path, episodes, steps, want):
    """rounds = episodes_per_task · tasks // (group_size · groups_per_update), at least one."""
    methods = {**default_config()["methods"], "sft": {"demos_per_task": 2, "steps": steps, "batch": 8, "noise": 0.0}}
    cfg = config("sft", methods=methods, stage={"episodes_per_task": episodes},
                 grpo={"group_size": 4, "groups_per_update": 2, "lr": 1e-2})
    t = Trainer(cfg, str(tmp_path))
    t.begin_stage(1, ["reach-left", "reach-right"])
    assert t.method.steps_per_update == want     # 18·2 // 8 = 4 rounds; 2·2 // 8 = 0 → 1


def test_sft_draws_each_demonstration_once_per_step_reproducibly_and_reports_its_nll(tmp_path):
    methods = {**default_config()["methods"], "sft": {"demos_per_task": 3, "steps": 4, "batch": 10**6, "noise": 0.0}}
    cfg = config("sft", methods=methods, stage={"episodes_per_task": 4})
    runs = []
    for k in range(2):
        t = Trainer(cfg, str(tmp_path / str(k)))
        t.begin_stage(1, ["reach-left"])
        d = t.method.data
        full = float(-t.policy.log_probs({"rgb": d["rgb"], "proprio": d["proprio"], "instruction": list(d["instruction"])},
                                         torch.as_tensor(d["tokens"])).mean())
        nll, stats = t.method.supervised_loss(t)
        assert float(nll) == pytest.approx(full, rel=1e-5), "a batch above the demos' count takes each once"
        assert stats == {"sft_nll": pytest.approx(float(nll))}
        t.method.batch = 5
        runs.append([float(t.method.supervised_loss(t)[0]) for _ in range(3)])
    assert runs[0] == runs[1], "the minibatches are drawn from run.seed"


def test_a_resumed_sft_learner_collects_its_stages_demonstrations_again(tmp_path):
    methods = {**default_config()["methods"], "sft": {"demos_per_task": 2, "steps": 12, "batch": 16, "noise": 0.0}}
    cfg = config("sft", methods=methods, stage={"episodes_per_task": 16})
    t = Trainer(cfg, str(tmp_path))
    t.begin_stage(2, ["reach-right"])
    t.update(batch("reach-right"))
    t.save_checkpoint(str(tmp_path / "ckpt"))
    r = Trainer(cfg, str(tmp_path / "r"))
    assert r.load_checkpoint(str(tmp_path / "ckpt")) and r.method.data is None
    assert r.method.steps_per_update == t.method.steps_per_update == 3
    s = r.update(batch("reach-right"))
    assert s["sft_steps"] == 3 and set(r.method.data["task"]) == {"reach-right"}
    assert np.array_equal(r.method.data["tokens"], t.method.data["tokens"]), "the same stage's demonstrations"


def test_sft_without_a_successful_demonstration_says_what_to_change(tmp_path):
    methods = {**default_config()["methods"], "sft": {"demos_per_task": 2, "steps": 12, "batch": 16, "noise": 0.0}}
    t = Trainer(config("sft", methods=methods), str(tmp_path))
    t.begin_stage(1, ["reach-left"])
    t.method.data = {k: (v[:0] if hasattr(v, "__len__") else v) for k, v in t.method.data.items()}
    with pytest.raises(RuntimeError, match=r"no successful demonstrations of \['reach-left'\]; lower methods.sft.noise"):
        t.method.supervised_loss(t)
