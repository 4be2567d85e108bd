"""RETAIN (`crl/methods/retain.py`): after each task, λ ΔW merged into the base and a fresh
adapter; a resumed learner keeps the merged base and publishes it."""
from __future__ import annotations

import torch

from crl.trainer import Trainer
from method_fixtures import batch, config, stage


def test_retain_merges_base_plus_lambda_delta_and_restarts_the_adapter(tmp_path):
    t = Trainer(config("retain"), str(tmp_path))
    t.begin_stage(1, ["reach-left"])
    for i in range(2):
        t.update(batch(seed=i))
    from crl.methods.retain import lora_layers

    layers = dict(lora_layers(t.policy.model))
    assert layers and all(".lora_" not in n for n in layers), "every LoRA layer, as the layer holding the base weight"
    assert t.adapter_meta() == ("default", b""), "nothing merged before the first task's end"
    w0 = {n: m.base_layer.weight.detach().clone() for n, m in layers.items()}
    delta = {n: m.get_delta_weight("default").detach().clone() for n, m in layers.items()}
    assert all(float(d.abs().sum()) > 0 for d in delta.values())
    t.end_stage(1, str(tmp_path / "stage-1"))
    for n, m in layers.items():
        assert torch.allclose(m.base_layer.weight, w0[n] + 0.5 * delta[n], atol=1e-6), n
        assert float(m.get_delta_weight("default").abs().sum()) == 0.0, "a fresh adapter starts the next task"
    slot, base_delta = t.adapter_meta()
    from safetensors.torch import load

    merged = load(base_delta)
    assert slot == "default" and set(merged) == {f"{n}.base_layer.weight" for n in layers}
    assert all(torch.allclose(merged[f"{n}.base_layer.weight"], 0.5 * delta[n], atol=1e-6) for n in layers)


def test_a_resumed_retain_learner_keeps_the_merged_base_and_publishes_it(tmp_path):
    """A checkpoint after a merge: the resumed learner's base weights carry Σ λ ΔW, its
    policy acts as the saved one did, and it publishes the same base delta to actors."""
    t = Trainer(config("retain"), str(tmp_path))
    stage(t, 1, "reach-left", out=tmp_path)
    stage(t, 2, "reach-right", out=tmp_path)
    t.save_checkpoint(str(tmp_path / "ckpt"))
    r = Trainer(config("retain"), str(tmp_path / "r"))
    fresh = {k: v.detach().clone() for k, v in r.policy.model.named_parameters() if k.endswith("base_layer.weight")}
    now = dict(t.policy.model.named_parameters())
    assert set(t.method.merged) == set(fresh)
    assert all(torch.allclose(t.method.merged[k], now[k] - fresh[k], atol=1e-6) for k in fresh), "Σ of both tasks' λ ΔW"
    assert r.load_checkpoint(str(tmp_path / "ckpt"))
    saved, resumed = dict(t.policy.model.named_parameters()), dict(r.policy.model.named_parameters())
    # (one sum added at once rounds apart from two deltas added in turn)
    assert all(torch.allclose(resumed[k], saved[k], atol=1e-6) and not torch.allclose(resumed[k], fresh[k], atol=1e-4)
               for k in fresh)
    assert r.adapter_meta() == t.adapter_meta() and r.adapter_meta()[1]
    obs = batch()
    with torch.no_grad():
        assert torch.allclose(r.policy.dist_log_probs(obs), t.policy.dist_log_probs(obs), atol=1e-5)
