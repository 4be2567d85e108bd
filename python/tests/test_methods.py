"""The continual-learning methods' shared interface, checked directly on the fixture suite's
small policy: the registry, sequential fine-tuning's empty method, the shared behaviour-cloning
term, SLCA's two learning rates and the update's logged statistics (paper, appendix "Evaluation
Algorithms"). Each method with a mechanism of its own has its file: `test_methods_{ewc,replay,
sft,dwe,retain}.py`."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from crl.config import default_config
from crl.trainer import Trainer
from method_fixtures import batch, config


def test_slca_optimizer_carries_the_configured_learning_rates(tmp_path):
    t = Trainer(config("slca"), str(tmp_path))
    t.begin_stage(1, ["reach-left"])
    lrs = {g.get("name"): g["lr"] for g in t.optimizer.param_groups}
    assert lrs == {"trunk": 4e-6, "head": 4e-5}
    names = {id(p): n for n, p in t.policy.trainable_parameters()}
    head = next(g for g in t.optimizer.param_groups if g["name"] == "head")
    assert head["params"] and all("head" in names[id(p)].split(".") for p in head["params"])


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
