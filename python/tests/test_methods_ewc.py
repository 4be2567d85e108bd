"""EWC (`crl/methods/ewc.py`, `crl/methods/fisher.py`): the penalty (λ / 2) Σ F (θ − θ*)², the
Fisher from the task's last steps, its sum over tasks, and the chunked per-sample estimate that
must equal one pass per step or decline."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from crl.config import default_config
from crl.trainer import Trainer
from method_fixtures import batch, config, stage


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
