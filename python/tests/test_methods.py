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


# -- the registry and the shared behaviour-cloning term

def test_an_unknown_method_is_refused_with_every_known_one_named():
    from crl.methods import METHODS, make

    with pytest.raises(ValueError) as e:
        make({"run": {"method": "ewc2"}})
    assert str(e.value) == f"unknown method 'ewc2': {', '.join(METHODS)}"
    assert "seqft, multitask, ewc, er, der, dwe, slca, retain, sft" in str(e.value)


@pytest.mark.parametrize("method", ["seqft", "multitask"])
def test_sequential_fine_tuning_adds_nothing_and_acts_in_the_default_slot(tmp_path, method):
    t = Trainer(config(method), str(tmp_path))
    assert type(t.method).__name__ == "Method"
    assert t.adapter_meta() == ("default", b"") and t.method.state_dict() == {}
    assert t.method.loss(t, {}) is None and t.method.param_groups(t) is None


def test_behaviour_cloning_is_the_rollout_distributions_nll_on_tokens_and_the_heads_own_loss_on_actions(tmp_path):
    """Token targets: −mean log π(a | s) at the rollouts' temperature (not the raw logits'
    cross-entropy, which pretraining uses); continuous targets (the flow head): the head's
    flow-matching loss."""
    from crl.methods.base import demo_nll
    from crl.policies import load_policy, vla

    tokens_cfg = config("seqft", grpo={"group_size": 4, "groups_per_update": 1, "lr": 1e-2, "temperature": 0.5})
    p = load_policy(tokens_cfg)
    b = batch()
    obs, tok = {k: b[k] for k in ("rgb", "proprio", "instruction")}, b["tokens"]
    got = demo_nll(p, obs, tok.astype(np.int32))   # any integer dtype is a token target
    assert float(got) == pytest.approx(float(-p.log_probs(obs, torch.as_tensor(tok)).mean()), rel=1e-6)
    assert float(got) != pytest.approx(float(p.bc_loss(obs, tok)), rel=1e-3), "the temperature is the rollouts'"
    torch.manual_seed(0)
    net = vla.VLANet(16, 4, width=32, depth=1, heads=2, head="flow", chunk=1)
    vla.save_base(net, tmp_path / "flow.pt")
    flow_cfg = config("seqft")
    flow_cfg["policy"].update(head="flow", chunk=1, base=str(tmp_path / "flow.pt"))
    f = load_policy(flow_cfg)
    actions = np.random.default_rng(0).uniform(-1, 1, (len(tok), 1, 7)).astype(np.float32)
    torch.manual_seed(1)
    got = demo_nll(f, obs, actions)
    torch.manual_seed(1)
    assert float(got) == pytest.approx(float(f.bc_loss(obs, actions)), rel=1e-6)


# -- EWC

def test_ewc_penalty_is_half_lambda_times_the_fisher_weighted_squared_distance(tmp_path):
    """L_EWC = (λ / 2) Σ_i F_i (θ_i − θ*_i)², term by term, and the loss reports it."""
    t = Trainer(config("ewc", methods={**default_config()["methods"], "ewc": {"lambda": 10.0, "fisher_samples": 64}}), str(tmp_path))
    ewc = t.method
    assert ewc.loss(t, {}) is None, "no task boundary yet: no penalty"
    g = torch.Generator().manual_seed(0)
    params = dict(t.policy.trainable_parameters())
    ewc.fisher = {k: torch.rand(p.shape, generator=g) for k, p in params.items()}
    ewc.anchor = {k: p.detach() + torch.randn(p.shape, generator=g) * 0.1 for k, p in params.items()}
    want = 0.5 * 10.0 * sum(float((ewc.fisher[k] * (p.detach() - ewc.anchor[k]) ** 2).sum()) for k, p in params.items())
    loss, stats = ewc.loss(t, {})
    assert float(loss) == pytest.approx(want, rel=1e-5) and stats == {"ewc_penalty": pytest.approx(want, rel=1e-5)}


@pytest.mark.parametrize("samples, want", [(30, [(20, 1), (40, 2), (40, 2)]), (20, [(20, 1), (20, 1), (20, 1)])])
def test_ewc_keeps_the_last_fisher_samples_steps_of_the_task_and_starts_afresh_at_its_end(tmp_path, samples, want):
    t = Trainer(config("ewc", methods={**default_config()["methods"], "ewc": {"lambda": 10.0, "fisher_samples": samples}}), str(tmp_path))
    ewc = t.method
    t.begin_stage(1, ["reach-left"])
    assert all(float(v.abs().sum()) == 0 for v in ewc.estimate_fisher(t).values()), "no step seen: a zero Fisher"
    kept = []
    for i in range(3):   # batches of 20 steps: the oldest is dropped while the rest still hold `samples`
        ewc.observe(t, batch(seed=i))
        kept.append((ewc._kept, len(ewc._recent)))
    assert kept == want
    assert np.array_equal(ewc._recent[-1]["tokens"], batch(seed=2)["tokens"]), "the newest batch stays"
    t.end_stage(1, str(tmp_path / "stage-1"))
    assert (ewc._kept, ewc._recent) == (0, [])
    ewc.observe(t, batch(seed=5))
    assert ewc._kept == 20


def test_ewc_fishers_of_successive_tasks_add_up_and_a_resumed_learner_keeps_them(tmp_path):
    m = {**default_config()["methods"], "ewc": {"lambda": 10.0, "fisher_samples": 64}}
    t = Trainer(config("ewc", methods=m), str(tmp_path))
    stage(t, 1, "reach-left", out=tmp_path)
    first = {k: v.clone() for k, v in t.method.fisher.items()}
    t.begin_stage(2, ["reach-right"])
    for i in range(2):
        t.update(batch("reach-right", seed=20 + i))
    second = t.method.estimate_fisher(t)
    assert any(float(v.sum()) > 0 for v in second.values())
    t.end_stage(2, str(tmp_path / "stage-2"))
    assert all(torch.allclose(t.method.fisher[k], first[k] + second[k]) for k in first)
    t.save_checkpoint(str(tmp_path / "ckpt"))
    r = Trainer(config("ewc", methods=m), str(tmp_path / "r"))
    assert r.load_checkpoint(str(tmp_path / "ckpt"))
    for k in first:
        assert torch.equal(r.method.fisher[k], t.method.fisher[k]) and torch.equal(r.method.anchor[k], t.method.anchor[k]), k
    assert float(r.method.loss(r, {})[0]) == float(t.method.loss(t, {})[0]) == 0.0, "both at the anchor"


def test_ewc_on_a_full_fine_tune_takes_one_pass_per_step(tmp_path):
    """Every weight trains (norms and embeddings too, some unused by the head): the chunked
    estimate declines, and the per-step one gives each parameter its mean squared gradient."""
    m = {**default_config()["methods"], "ewc": {"lambda": 10.0, "fisher_samples": 6}}
    cfg = config("ewc", methods=m)
    cfg["policy"]["full_finetune"] = True
    t = Trainer(cfg, str(tmp_path))
    t.begin_stage(1, ["reach-left"])
    t.method.observe(t, batch(n_ep=2, steps=3))
    got = t.method.estimate_fisher(t)
    params = dict(t.policy.trainable_parameters())
    b = t.method._recent[0]
    want = {k: torch.zeros_like(p) for k, p in params.items()}
    for i in range(6):
        logp = t.policy.log_probs({k: b[k][i:i + 1] for k in ("rgb", "proprio")} | {"instruction": b["instruction"][i:i + 1]},
                                  b["tokens"][i:i + 1]).sum()
        for k, g in zip(params, torch.autograd.grad(logp, list(params.values()), allow_unused=True)):
            if g is not None:
                want[k] += g ** 2
    assert set(got) == set(params)
    assert all(torch.allclose(got[k], want[k] / 6, rtol=1e-4, atol=1e-10) for k in params)


def test_the_chunked_fisher_is_exact_for_a_root_layer_a_reused_layer_an_unused_one_and_in_double_precision():
    from crl.methods.fisher import squared_grads

    torch.manual_seed(0)
    x = torch.randn(5, 3, dtype=torch.float64)

    def per_step(model, params, f):
        want = {k: torch.zeros_like(p) for k, p in params.items()}
        for i in range(5):
            for k, g in zip(params, torch.autograd.grad(f(slice(i, i + 1)), list(params.values()), allow_unused=True)):
                if g is not None:
                    want[k] += g ** 2
        return want

    root = torch.nn.Linear(3, 3).double()            # the model is the layer: names have no prefix
    twice = lambda r: root(torch.tanh(root(x[r]))).pow(2).sum()  # noqa: E731 (applied twice per sample)
    params = dict(root.named_parameters())
    got, want = squared_grads(root, params, 5, twice, chunk=2), per_step(root, params, twice)
    assert got is not None and all(got[k].dtype == torch.float64 for k in got)
    assert all(torch.allclose(got[k], want[k], rtol=1e-12, atol=1e-14) for k in want)
    model = torch.nn.ModuleDict({"used": torch.nn.Linear(3, 2).double(), "unused": torch.nn.Linear(3, 2).double()})
    params = dict(model.named_parameters())
    f = lambda r: model["used"](x[r]).pow(2).sum()  # noqa: E731
    got = squared_grads(model, params, 5, f)
    assert got is not None and all(float(got[k].abs().sum()) == 0 for k in got if k.startswith("unused."))
    assert all(torch.allclose(got[k], v, rtol=1e-12) for k, v in per_step(model, params, f).items() if k.startswith("used."))
    assert squared_grads(model, {**params, "elsewhere": torch.zeros(2, requires_grad=True)}, 5, f) is None, \
        "a parameter the model does not hold"


def test_the_chunked_fisher_declines_a_layer_that_takes_the_batch_on_another_axis():
    """Time-major inputs [T, B, ·]: the per-sample split is wrong although it sums to the chunk's
    gradient, and only the first-sample check sees it."""
    from crl.methods.fisher import squared_grads

    torch.manual_seed(0)
    lin = torch.nn.Linear(3, 2)
    x = torch.randn(4, 2, 3)                         # [B, T, 3]
    time_major = lambda r: lin(x[r].transpose(0, 1)).pow(2).sum()  # noqa: E731
    assert squared_grads(lin, dict(lin.named_parameters()), 4, time_major) is None


# -- SFT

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


# -- DWE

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


# -- ER and DER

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


def test_demonstrations_collected_inside_the_learner_print_no_progress(tmp_path, capfd):
    m = {**default_config()["methods"]}
    m["er"] = {"weight": 0.03, "trajectories": 2, "batch": 16}
    m["sft"] = {"demos_per_task": 2, "steps": 4, "batch": 8, "noise": 0.0}
    for method in ("er", "sft"):
        t = Trainer(config(method, methods=m), str(tmp_path / method))
        t.method.trained = ["reach-left"] if method == "er" else None
        capfd.readouterr()
        t.begin_stage(2, ["reach-right"])
        assert capfd.readouterr().out == "", method
