"""Per-task adapters (`crl/methods/dwe.py`): one LoRA adapter per task, left unchanged by later
tasks, picked by slot on the actor, kept whole by checkpoints."""
from __future__ import annotations

import numpy as np
import torch

from crl.trainer import Trainer
from method_fixtures import batch, config, stage


def test_dwe_task_two_leaves_task_ones_adapter_unchanged(tmp_path):
    t = Trainer(config("dwe"), str(tmp_path))
    stage(t, 1, "reach-left", out=tmp_path)
    one = (tmp_path / "stage-1" / "adapter_model.safetensors").read_bytes()
    slot1, _ = t.adapter_meta()
    stage(t, 2, "reach-right", out=tmp_path)
    slot2, _ = t.adapter_meta()
    assert (slot1, slot2) == ("reach-left", "reach-right")
    from peft import get_peft_model_state_dict
    from safetensors.torch import load

    now = get_peft_model_state_dict(t.policy.model, adapter_name="reach-left")
    before = load(one)
    assert before.keys() == now.keys() and all(torch.equal(before[k], now[k]) for k in now)
    two = (tmp_path / "stage-2" / "adapter_model.safetensors").read_bytes()
    assert two != one


def test_dwe_evaluation_picks_each_tasks_adapter(tmp_path):
    """The actor side: slot k loads adapter k, "base" (held-out tasks) the untrained one."""
    import json as _json

    from crl.engine import ActorEngine

    cfg = config("dwe")
    t = Trainer(cfg, str(tmp_path))
    host = ActorEngine(_json.dumps(cfg))
    for k, task in enumerate(["reach-left", "reach-right"], 1):
        stage(t, k, task, out=tmp_path)
        st, c = t.adapter_state()
        host.set_adapter(st, c, t.adapter_meta()[0], b"")
    obs = {"rgb": np.zeros((1, 16, 16, 3), np.uint8), "proprio": np.zeros((1, 4), np.float32),
           "instruction": ["move the dot to the left"]}
    out = {}
    for slot in ["reach-left", "reach-right", "base"]:
        host.use_slot(slot)
        out[slot] = host.policy.dist_log_probs(obs).detach()
    assert not torch.allclose(out["reach-left"], out["reach-right"])
    base = __import__("crl.policies", fromlist=["load_policy"]).load_policy(cfg).dist_log_probs(obs).detach()
    assert torch.allclose(out["base"], base, atol=1e-6)


def test_dwe_checkpoint_keeps_every_tasks_adapter(tmp_path):
    """A resumed DWE learner still has task 1's adapter, byte for byte, and task 2 active."""
    from peft import get_peft_model_state_dict

    t = Trainer(config("dwe"), str(tmp_path))
    stage(t, 1, "reach-left", out=tmp_path)
    stage(t, 2, "reach-right", out=tmp_path)
    t.save_checkpoint(str(tmp_path / "ckpt"))
    r = Trainer(config("dwe"), str(tmp_path / "r"))
    assert r.load_checkpoint(str(tmp_path / "ckpt"))
    for task in ["reach-left", "reach-right"]:
        a = get_peft_model_state_dict(t.policy.model, adapter_name=task)
        b = get_peft_model_state_dict(r.policy.model, adapter_name=task)
        assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a), task
    assert r.adapter_meta()[0] == "reach-right" and r.adapter_state() == t.adapter_state()


def test_dwe_stage_directories_hold_only_their_tasks_adapter_and_a_resumed_learner_acts_with_the_last(tmp_path):
    t = Trainer(config("dwe"), str(tmp_path))
    assert t.adapter_meta() == ("default", b""), "before any stage: the base's slot"
    fresh = tmp_path / "fresh"
    t.save_checkpoint(str(fresh))   # before any stage: no task adapter
    f = Trainer(config("dwe"), str(tmp_path / "f"))
    assert f.load_checkpoint(str(fresh)) and f.adapter_meta() == ("default", b"")
    stage(t, 1, "reach-left", out=tmp_path)
    stage(t, 2, "reach-right", out=tmp_path)
    for k in (1, 2):
        files = sorted(p.name for p in (tmp_path / f"stage-{k}").iterdir())
        assert files == ["README.md", "adapter_config.json", "adapter_model.safetensors"] or \
            files == ["adapter_config.json", "adapter_model.safetensors"], files
    assert t.adapter_meta() == ("reach-right", b"")
    t.save_checkpoint(str(tmp_path / "ckpt"))
    r = Trainer(config("dwe"), str(tmp_path / "r"))
    assert r.load_checkpoint(str(tmp_path / "ckpt"))
    assert r.policy.model.active_adapter == "reach-right"
    obs = batch()
    with torch.no_grad():
        assert torch.equal(r.policy.dist_log_probs(obs), t.policy.dist_log_probs(obs))
