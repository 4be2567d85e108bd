"""Each continual-learning method's own mechanism, checked directly on the fixture suite's
small policy (paper, appendix "Evaluation Algorithms")."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from crl.config import default_config
from crl.pretrain import ensure_base
from crl.trainer import Trainer


def config(method: str, **sections):
    cfg = default_config(run={"name": "t", "seed": 0, "method": method},
                         suite={"name": "fixture", "train": ["reach-left", "reach-right"],
                                "held_out": ["reach-up-left"], "image_size": 16},
                         policy={"lora_rank": 4, "lora_alpha": 8, "options": {"width": 32, "depth": 1, "heads": 2}},
                         grpo={"group_size": 4, "groups_per_update": 1, "lr": 1e-2})
    for k, v in sections.items():
        cfg[k].update(v)
    ensure_base(cfg)
    return cfg


def batch(task: str = "reach-left", n_ep: int = 4, steps: int = 5, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    n = n_ep * steps
    return {"rgb": rng.integers(0, 255, (n, 16, 16, 3), dtype=np.uint8),
            "proprio": rng.normal(size=(n, 4)).astype(np.float32),
            "instruction": ["move the dot to the left"] * n,
            "tokens": rng.integers(0, 256, (n, 7)).astype(np.int64),
            "logp": np.full((n, 7), -np.log(256), np.float32),
            "advantages": np.repeat(np.array([1.0, -1.0] * (n_ep // 2), np.float32), steps),
            "episode": np.repeat(np.arange(n_ep), steps).astype(np.int64),
            "task": [task] * n}


def stage(t: Trainer, k: int, task: str, updates: int = 2, out=None):
    t.begin_stage(k, [task])
    for i in range(updates):
        s = t.update(batch(task, seed=10 * k + i))
        assert not s["skipped"], s
    t.end_stage(k, str(out / f"stage-{k}"))


def test_ewc_penalty_is_zero_at_the_anchor_and_pulls_towards_it(tmp_path):
    t = Trainer(config("ewc", methods={**default_config()["methods"], "ewc": {"lambda": 10.0, "fisher_samples": 64}}), str(tmp_path))
    stage(t, 1, "reach-left", out=tmp_path)
    ewc = t.method
    assert ewc.fisher and all(float(f.sum()) > 0 for f in ewc.fisher.values())
    assert float(ewc.penalty(t)) == pytest.approx(0.0, abs=1e-12)
    name, p = next((n, p) for n, p in t.policy.trainable_parameters() if float(ewc.fisher[n].sum()) > 0)
    with torch.no_grad():
        p.add_(0.1)
    pen = ewc.penalty(t)
    assert float(pen) > 0
    (g,) = torch.autograd.grad(pen, [p])
    # −∇ points back to the anchor: moving along it reduces the distance to θ*.
    delta = (p - ewc.anchor[name]).detach()
    assert float((g * delta).sum()) > 0


def test_slca_optimizer_carries_the_configured_learning_rates(tmp_path):
    t = Trainer(config("slca"), str(tmp_path))
    t.begin_stage(1, ["reach-left"])
    lrs = {g.get("name"): g["lr"] for g in t.optimizer.param_groups}
    assert lrs == {"trunk": 4e-6, "head": 4e-5}
    names = {id(p): n for n, p in t.policy.trainable_parameters()}
    head = next(g for g in t.optimizer.param_groups if g["name"] == "head")
    assert head["params"] and all("head" in names[id(p)].split(".") for p in head["params"])


def test_retain_merges_base_plus_lambda_delta_and_restarts_the_adapter(tmp_path):
    t = Trainer(config("retain"), str(tmp_path))
    t.begin_stage(1, ["reach-left"])
    for i in range(2):
        t.update(batch(seed=i))
    from crl.methods.retain import lora_layers

    name, layer = next(iter(lora_layers(t.policy.model)))
    w0 = layer.base_layer.weight.detach().clone()
    delta = layer.get_delta_weight("default").detach().clone()
    assert float(delta.abs().sum()) > 0
    t.end_stage(1, str(tmp_path / "stage-1"))
    assert torch.allclose(layer.base_layer.weight, w0 + 0.5 * delta, atol=1e-6)
    assert float(layer.get_delta_weight("default").abs().sum()) == 0.0, "a fresh adapter starts the next task"
    slot, base_delta = t.adapter_meta()
    from safetensors.torch import load

    assert torch.allclose(load(base_delta)[f"{name}.base_layer.weight"], 0.5 * delta, atol=1e-6)


def test_dwe_task_two_leaves_task_ones_adapter_unchanged(tmp_path):
    t = Trainer(config("dwe"), str(tmp_path))
    stage(t, 1, "reach-left", out=tmp_path)
    one = (tmp_path / "stage-1" / "adapter_model.safetensors").read_bytes()
    slot1, _ = t.adapter_meta()
    stage(t, 2, "reach-right", out=tmp_path)
    slot2, _ = t.adapter_meta()
    assert (slot1, slot2) == ("reach-left", "reach-right")
    from peft import get_peft_model_state_dict
    from safetensors.torch import load, save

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


def test_with_loggers_every_update_reports_entropy_and_kl_to_the_base(tmp_path):
    """logging.backends set: after each update the trainer measures the policy's entropy and
    its KL to the base (adapter disabled) on the update's batch, averaged as the loss averages
    (tokens, then steps by w_t); without loggers (and with grpo.entropy = grpo.kl = 0) it
    spends no forward pass on them."""
    from crl.trainer import batch_tensors

    plain = Trainer(config("seqft"), str(tmp_path / "plain"))
    plain.begin_stage(1, ["reach-left"])
    s = plain.update(batch())
    assert "entropy" not in s and "kl_ref" not in s
    t = Trainer(config("seqft", logging={"backends": ["tensorboard"]}), str(tmp_path / "watched"))
    t.begin_stage(1, ["reach-left"])
    b = batch()
    s = t.update(b)
    obs, tokens, _, _, w = batch_tensors(b)
    with torch.no_grad():
        logp, ent = t.policy.log_probs_entropy(obs, tokens)
        d = t.policy.reference_log_probs(obs, tokens) - logp
    w = w / w.sum()
    assert s["entropy"] == pytest.approx(float((ent.mean(1) * w).sum()), rel=1e-5)
    assert s["kl_ref"] == pytest.approx(float(((torch.exp(d) - d - 1).mean(1) * w).sum()), rel=1e-4)
    assert s["kl_ref"] > 0, "the update moved the adapter away from the base"


def test_ewc_fisher_from_one_pass_per_chunk_equals_one_pass_per_step(tmp_path):
    """The per-sample squared gradients recovered from each linear layer's inputs and output
    gradients (crl.methods.fisher) are the per-step loop's, on the VLA's LoRA layers."""
    t = Trainer(config("ewc", methods={**default_config()["methods"], "ewc": {"lambda": 10.0, "fisher_samples": 30}}), str(tmp_path))
    t.begin_stage(1, ["reach-left"])
    t.update(batch("reach-left", n_ep=4, steps=5, seed=1))
    t.update(batch("reach-left", n_ep=4, steps=5, seed=2))   # 40 steps kept; the last 30 count
    ewc = t.method
    params = dict(t.policy.trainable_parameters())
    steps = [(b, i) for b in ewc._recent for i in range(len(b["tokens"]))][-30:]
    slow = ewc.estimate_fisher_per_step(t, params, steps)
    ewc.estimate_fisher_per_step = lambda *a: pytest.fail("the VLA's LoRA layers fell back to one pass per step")
    fast = ewc.estimate_fisher(t)
    assert set(fast) == set(slow) and any(float(v.sum()) > 0 for v in slow.values())
    for k in slow:
        assert torch.allclose(fast[k], slow[k], rtol=1e-4, atol=1e-9), k


def test_the_chunked_fisher_declines_what_it_cannot_do_exactly():
    """A trainable parameter outside a linear layer, or a layer used without being called (its
    weight read directly), sends EWC back to one pass per step."""
    from crl.methods.fisher import squared_grads

    torch.manual_seed(0)
    emb, lin = torch.nn.Embedding(5, 3), torch.nn.Linear(3, 2)
    model = torch.nn.ModuleDict({"emb": emb, "lin": lin})
    ids = torch.tensor([0, 1, 2, 3])
    params = dict(model.named_parameters())
    assert squared_grads(model, params, 4, lambda r: lin(emb(ids[r])).sum()) is None, "an embedding's rows"
    params = {k: p for k, p in params.items() if k.startswith("lin.")}
    x = torch.randn(4, 3)
    bypass = lambda r: torch.nn.functional.linear(x[r], lin.weight, lin.bias).pow(2).sum()  # noqa: E731
    assert squared_grads(model, params, 4, bypass) is None, "a weight read without calling its layer"
    called = lambda r: lin(x[r]).pow(2).sum()  # noqa: E731
    got = squared_grads(model, params, 4, called, chunk=3)
    want = {k: torch.zeros_like(p) for k, p in params.items()}
    for i in range(4):
        for k, g in zip(params, torch.autograd.grad(lin(x[i:i + 1]).pow(2).sum(), list(params.values()))):
            want[k] += g ** 2
    assert all(torch.allclose(got[k], want[k], rtol=1e-5) for k in want)
