"""The default VLA policy, its PEFT adapters, and the trainer's update/skip/checkpoint paths."""
import json

import numpy as np
import pytest
import torch

from crl.config import default_config
from crl.policies import load_policy, vla

torch.set_num_threads(2)
SMALL = {"width": 64, "depth": 2, "heads": 2}


@pytest.fixture(scope="module")
def base_ckpt(tmp_path_factory):
    torch.manual_seed(0)
    net = vla.VLANet(image_size=16, proprio_dim=4, **SMALL)
    path = tmp_path_factory.mktemp("base") / "fixture-vla.pt"
    vla.save_base(net, path)
    return str(path)


def cfg_for(base, **kw):
    args = dict(suite__name="fixture", suite__image_size=16, policy__base=base,
                policy__options=dict(SMALL), policy__lora_rank=4, policy__lora_alpha=8,
                grpo__temperature=1.3, grpo__lr=1e-2)
    return default_config(**{**args, **kw})


def obs_batch(n=6, seed=0):
    rng = np.random.default_rng(seed)
    words = ["move the dot left", "push the zorblax cube next to the plate", "up", "move the dot to the right"]
    return {"rgb": rng.integers(0, 256, (n, 16, 16, 3), dtype=np.uint8),
            "proprio": rng.normal(size=(n, 4)).astype(np.float32),
            "instruction": [words[i % len(words)] for i in range(n)]}


def perturb_adapter(policy, seed=1):
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for _, p in policy.trainable_parameters():
            p.add_(torch.randn(p.shape, generator=g) * 0.05)


def test_load_policy_errors(base_ckpt, tmp_path):
    c = cfg_for(base_ckpt)
    c["policy"]["entry"] = "crl.policies.nope:make"
    with pytest.raises(ImportError, match="crl.policies.nope:make"):
        load_policy(c)
    c["policy"]["entry"] = "crl.policies.vla:nope"
    with pytest.raises(ImportError, match="crl.policies.vla:nope"):
        load_policy(c)
    c = cfg_for(base_ckpt)
    c["policy"]["options"] = {"width": 64, "dpeth": 2}
    with pytest.raises(ValueError, match="dpeth"):
        load_policy(c)
    c = cfg_for(str(tmp_path / "missing.pt"))
    with pytest.raises(FileNotFoundError, match="learner pretrain"):
        load_policy(c)
    per_word = torch.load(base_ckpt, weights_only=True)   # a base of the per-word network: no "film" in arch
    del per_word["arch"]["film"]
    torch.save(per_word, tmp_path / "per-word.pt")
    with pytest.raises(ValueError, match="older crl.*learner pretrain"):
        load_policy(cfg_for(str(tmp_path / "per-word.pt")))


def test_shapes_params_and_unseen_words(base_ckpt):
    p = load_policy(cfg_for(base_ckpt))
    obs = obs_batch()
    tokens, logp, actions = p.act(obs, greedy=False, seed=3)
    assert tokens.shape == (6, 7) and tokens.dtype == np.int64
    assert logp.shape == (6, 7) and logp.dtype == np.float32 and (logp <= 0).all()
    assert actions.shape == (6, 1, 7) and (np.abs(actions) <= 1).all()   # one env step per decision
    t2, l2, _ = p.act(obs, greedy=False, seed=3)
    np.testing.assert_array_equal(tokens, t2)                     # seeded sampling is reproducible
    total, trainable = p.num_parameters()
    assert 0 < trainable < total
    names = [n for n, _ in p.trainable_parameters()]
    assert all("lora_" in n for n in names) and any("head" in n for n in names)
    assert vla.encode_instruction("zorblax") != vla.encode_instruction("plate")
    assert vla.encode_instruction("plates")[0] != vla.encode_instruction("plate")[0]


def test_default_size_is_a_few_million():
    net = vla.VLANet(image_size=64, proprio_dim=4)
    n = sum(p.numel() for p in net.parameters())
    assert 2e6 < n < 6e6


def test_recomputed_log_probs_match_behaviour(base_ckpt):
    p = load_policy(cfg_for(base_ckpt))
    perturb_adapter(p)
    obs = obs_batch(8)
    tokens, logp, _ = p.act(obs, greedy=False, seed=11)
    # the learner sees the steps in another order and other batch sizes
    perm = np.random.default_rng(0).permutation(8)
    sub = {"rgb": obs["rgb"][perm], "proprio": obs["proprio"][perm],
           "instruction": [obs["instruction"][i] for i in perm]}
    re = p.log_probs(sub, tokens[perm]).detach().numpy()
    assert np.abs(re - logp[perm]).max() < 1e-5
    one = p.log_probs({k: v[:1] for k, v in obs.items()}, tokens[:1]).detach().numpy()
    assert np.abs(one - logp[:1]).max() < 1e-5
    # greedy reports the log-prob of the argmax under the same (tempered) distribution
    gt, gl, _ = p.act(obs, greedy=True)
    assert np.abs(p.log_probs(obs, gt).detach().numpy() - gl).max() < 1e-5


def test_adapter_bytes_round_trip(base_ckpt):
    a = load_policy(cfg_for(base_ckpt))
    perturb_adapter(a)
    data, cfg_json = a.adapter_state()
    assert isinstance(data, bytes) and json.loads(cfg_json)["r"] == 4
    b = load_policy(cfg_for(base_ckpt))
    obs = obs_batch()
    assert not torch.allclose(a.logits(obs), b.logits(obs))
    b.load_adapter_state(data, cfg_json)
    assert torch.equal(a.logits(obs), b.logits(obs))
    c = load_policy(cfg_for(base_ckpt, policy__lora_rank=8))
    with pytest.raises(ValueError, match="does not match"):
        c.load_adapter_state(data, cfg_json)


def test_an_actors_policy_acts_as_pefts_without_importing_it(base_ckpt):
    """Actors build the policy acting_only (crl.policies.lora, no PEFT): the same parameter
    names, the same adapter bytes accepted, and the same distribution as PEFT's forward."""
    trained = load_policy(cfg_for(base_ckpt))  # the learner's: PEFT
    perturb_adapter(trained)
    data, cfg_json = trained.adapter_state()
    actor = load_policy(cfg_for(base_ckpt), acting_only=True)
    assert actor.peft_config is None and type(actor.model).__module__ == "crl.policies.lora"
    # PEFT's parameters carry the adapter's name ("lora_A.default.weight"), its state dict does not.
    assert ({n for n, _ in actor.model.named_parameters()}
            == {n.replace(".default.", ".") for n, _ in trained.model.named_parameters()})
    obs = obs_batch()
    assert not torch.allclose(actor.dist_log_probs(obs), trained.dist_log_probs(obs))
    actor.load_adapter_state(data, cfg_json)
    torch.testing.assert_close(actor.dist_log_probs(obs), trained.dist_log_probs(obs), atol=1e-5, rtol=1e-5)
    # Its own (untrained) adapter is the base policy, in a form the learner's policy loads.
    fresh = load_policy(cfg_for(base_ckpt), acting_only=True)
    own, own_cfg = fresh.adapter_state()
    trained.load_adapter_state(own, own_cfg)
    base = load_policy(cfg_for(base_ckpt))
    with torch.no_grad(), base.model.disable_adapter():
        torch.testing.assert_close(trained.dist_log_probs(obs), base.dist_log_probs(obs), atol=1e-6, rtol=1e-6)
    with pytest.raises(ValueError, match="does not match"):
        load_policy(cfg_for(base_ckpt, policy__lora_rank=8), acting_only=True).load_adapter_state(data, cfg_json)
    from safetensors.torch import load, save

    with pytest.raises(ValueError, match="missing adapter keys"):
        actor.load_adapter_state(save(dict(list(load(data).items())[1:])), cfg_json)


def test_an_actor_host_starts_without_peft_transformers_or_dynamo(base_ckpt):
    """What an actor process imports to act: not PEFT (~6 s of CPU per start), nor what it
    pulls in."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    code = ("import json, sys; from crl.engine import ActorEngine; h = ActorEngine(sys.argv[1]); "
            "print(json.dumps([m for m in ('peft', 'transformers', 'torch._dynamo') if m in sys.modules]))")
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    out = subprocess.run([sys.executable, "-c", code, json.dumps(cfg_for(base_ckpt))], capture_output=True,
                         text=True, env=env, timeout=300)
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout.strip().splitlines()[-1]) == []


def test_save_adapter_loads_with_peft(base_ckpt, tmp_path):
    from peft import PeftModel

    a = load_policy(cfg_for(base_ckpt))
    perturb_adapter(a)
    a.save_adapter(tmp_path / "ad")
    assert (tmp_path / "ad" / "adapter_config.json").exists()
    assert (tmp_path / "ad" / "adapter_model.safetensors").exists()
    model = PeftModel.from_pretrained(vla.load_base_net(base_ckpt), str(tmp_path / "ad"))
    model.eval()
    obs = obs_batch()
    with torch.no_grad():
        ref = model(*vla.encode_obs(obs))
    assert torch.equal(ref, a.logits(obs))
    # the bytes published on the wire are the file PEFT writes
    from safetensors.torch import load

    on_disk = load((tmp_path / "ad" / "adapter_model.safetensors").read_bytes())
    wire = load(a.adapter_state()[0])
    assert sorted(on_disk) == sorted(wire) and all(torch.equal(on_disk[k], wire[k]) for k in wire)


def trainer_batch(policy, n=12, seed=0):
    obs = obs_batch(n, seed)
    tokens, logp, _ = policy.act(obs, greedy=False, seed=seed)
    adv = np.where(np.arange(n) < n // 2, 1.0, -1.0).astype(np.float32)
    return {**obs, "tokens": tokens, "logp": logp, "advantages": adv,
            "episode": (np.arange(n) // 3).astype(np.int64), "task": ["reach-left"] * n}


def test_minibatches_cut_each_pass_into_that_many_optimiser_steps(base_ckpt, tmp_path):
    """grpo.minibatches = k: k optimiser steps per pass over the batch, however many decisions
    it holds (the paper's code: 8 per update); grpo.minibatch: steps of that many decisions."""
    from crl.trainer import Trainer

    for grpo, steps in [({"grpo__minibatches": 5}, 5), ({"grpo__minibatches": 4, "grpo__epochs": 2}, 8),
                        ({"grpo__minibatch": 5}, 3), ({}, 1)]:
        tr = Trainer(cfg_for(base_ckpt, **grpo), str(tmp_path))
        tr.begin_stage(0, ["reach-left"])
        sizes = []
        tr.loss_terms.append(lambda trainer, mb: (sizes.append(len(mb["tokens"])), (torch.tensor(0.0), {}))[1])
        calls = []
        real_step = tr.optimizer.step
        tr.optimizer.step = lambda *a, **k: (calls.append(1), real_step(*a, **k))[1]
        stats = tr.update(trainer_batch(tr.policy))
        assert not stats["skipped"] and len(calls) == steps, (grpo, len(calls), sizes)
        assert sum(sizes) == 12 * max(1, grpo.get("grpo__epochs", 1)), (grpo, sizes)


def test_update_nan_skip_and_checkpoint(base_ckpt, tmp_path):
    from crl.trainer import Trainer

    tr = Trainer(cfg_for(base_ckpt, grpo__epochs=2, grpo__minibatch=5), str(tmp_path))
    tr.begin_stage(0, ["reach-left"])
    batch = trainer_batch(tr.policy)
    before = tr.adapter_state()[0]
    stats = tr.update(batch)
    assert not stats["skipped"] and stats["version"] == tr.version == 1 and stats["steps"] == 12
    assert all(isinstance(stats[k], float) for k in ("loss", "clip_frac", "approx_kl", "grad_norm"))
    after = tr.adapter_state()[0]
    assert after != before
    # a NaN advantage: skipped, adapter and version unchanged
    bad = dict(batch, advantages=batch["advantages"].copy())
    bad["advantages"][3] = np.nan
    s = tr.update(bad)
    assert s["skipped"] and "non-finite" in s["reason"] and s["version"] == tr.version == 1
    assert tr.adapter_state()[0] == after
    # a NaN produced inside the loss (after an optimizer step in an earlier minibatch)
    calls = {"n": 0}

    def poison(trainer, mb):
        calls["n"] += 1
        return (torch.tensor(float("nan")) if calls["n"] == 3 else torch.tensor(0.0)), {}

    tr.loss_terms.append(poison)
    s = tr.update(batch)
    assert s["skipped"] and "loss" in s["reason"] and tr.version == 1
    assert tr.adapter_state()[0] == after
    tr.loss_terms.clear()
    # checkpoint round trip
    tr.save_checkpoint(str(tmp_path / "ckpt"))
    tr2 = Trainer(cfg_for(base_ckpt, grpo__epochs=2, grpo__minibatch=5), str(tmp_path))
    assert not tr2.load_checkpoint(str(tmp_path / "nothing"))
    assert tr2.load_checkpoint(str(tmp_path / "ckpt"))
    assert tr2.version == 1 and tr2.adapter_state()[0] == after
    s1, s2 = tr.update(batch), tr2.update(batch)
    assert s1["loss"] == pytest.approx(s2["loss"], abs=1e-6)
    assert tr.adapter_state()[0] == tr2.adapter_state()[0]
    tr.end_stage(0, str(tmp_path / "stage-0"))
    assert (tmp_path / "stage-0" / "adapter_model.safetensors").exists()


def test_full_finetune_trains_everything(base_ckpt, tmp_path):
    from crl.trainer import Trainer

    tr = Trainer(cfg_for(base_ckpt, policy__full_finetune=True), str(tmp_path))
    total, trainable = tr.policy.num_parameters()
    assert total == trainable
    assert not tr.update(trainer_batch(tr.policy))["skipped"]
    data, cfg = tr.adapter_state()
    other = load_policy(cfg_for(base_ckpt, policy__full_finetune=True))
    other.load_adapter_state(data, cfg)
    obs = obs_batch()
    assert torch.equal(other.logits(obs), tr.policy.logits(obs))


def test_mlp_trunk_is_the_small_policy_ablation(tmp_path):
    """`policy.options.trunk = "mlp"`: the paper's small CNN policy with an MLP head (no
    attention), with the same protocol: LoRA on fc1/fc2/head, behaviour log-probs recomputed."""
    from crl.config import default_config
    from crl.policies.vla import VLANet, VLAPolicy, base_path

    cfg = default_config(suite__name="fixture", suite__image_size=16,
                         policy__options={"width": 32, "trunk": "mlp"}, grpo__temperature=0.7)
    net = VLANet(16, 4, width=32, trunk="mlp")
    assert not any(isinstance(m, torch.nn.MultiheadAttention) or "blocks" in n for n, m in net.named_modules())
    pol = VLAPolicy(cfg, net=net)
    assert pol.peft_config.target_modules == {"fc1", "fc2", "head"}
    rng = np.random.default_rng(0)
    obs = {"rgb": rng.integers(0, 255, (5, 16, 16, 3), dtype=np.uint8),
           "proprio": rng.normal(size=(5, 4)).astype(np.float32), "instruction": ["move the dot to the left"] * 5}
    tokens, logp, actions = pol.act(obs, greedy=False, seed=3)
    assert tokens.shape == (5, 7) and actions.shape == (5, 1, 7)
    assert float((pol.log_probs(obs, torch.as_tensor(tokens)) - torch.as_tensor(logp)).abs().max()) < 1e-5
    assert "-mlp-" in base_path(cfg).name          # its own cached base, never the transformer's
    with pytest.raises(ValueError, match="trunk"):
        VLANet(16, 4, trunk="lstm")


def test_film_lets_the_instruction_steer_the_cnn():
    """FiLM starts as the identity (γ = β = 0) and, once trained, changes the image features
    with the instruction; film = false builds the plain CNN; a non-bool is an error."""
    torch.manual_seed(0)
    net = vla.VLANet(16, 4, width=32, depth=1, heads=2, film=True)
    obs = {"rgb": np.random.default_rng(0).integers(0, 255, (2, 16, 16, 3), dtype=np.uint8),
           "proprio": np.zeros((2, 4), np.float32),
           "instruction": ["pick up the red cube", "pick up the blue cube"]}
    feats = {}
    hook = net.grid_in.register_forward_hook(lambda m, i, o: feats.__setitem__("grid", i[0].detach()))
    net(*vla.encode_obs({**obs, "rgb": obs["rgb"][[0, 0]]}))
    assert torch.allclose(feats["grid"][0], feats["grid"][1])      # identity at init
    torch.nn.init.normal_(net.film.weight, std=0.5)
    net(*vla.encode_obs({**obs, "rgb": obs["rgb"][[0, 0]]}))
    assert not torch.allclose(feats["grid"][0], feats["grid"][1])  # same image, other words
    hook.remove()
    assert not hasattr(vla.VLANet(16, 4, width=32, depth=1, heads=2, film=False), "film")
    with pytest.raises(ValueError, match="film"):
        vla.check_options({"film": 1})


def test_pretrain_steps_shorten_the_recipe_and_name_another_base():
    """policy.pretrain_steps = n trains the base n steps and names it apart; 0 keeps the
    suite's recipe and the base's name (the shipped quickstart base is still found)."""
    from crl.config import default_config
    from crl.policies import checkpoint

    cfg = default_config(suite__name="tabletop", suite__image_size=32)
    short = default_config(suite__name="tabletop", suite__image_size=32, policy__pretrain_steps=50)
    assert checkpoint.recipe("tabletop", cfg) == checkpoint.recipe("tabletop") and checkpoint.recipe("tabletop")["steps"] == 6000
    assert checkpoint.recipe("tabletop", short)["steps"] == 50 and checkpoint.recipe("tabletop", short)["eval_every"] == 50
    assert checkpoint.base_key(cfg) == {**checkpoint.base_key(cfg), "recipe": checkpoint.recipe("tabletop")}
    assert checkpoint.base_key(short) != checkpoint.base_key(cfg)


def test_pretrain_steps_build_a_short_base_only_where_the_checkout_ships_none(monkeypatch):
    """A miniature's policy.pretrain_steps trains the quickstart's network from the shipped
    base (its full recipe), and names a short base of its own for any other network."""
    from crl.config import default_config
    from crl.policies import checkpoint

    monkeypatch.delenv("CRL_BUILD_BASE", raising=False)
    quick = {"width": 96, "depth": 2, "heads": 4}
    full = checkpoint.base_path(default_config(suite__name="tabletop", suite__image_size=32, policy__options=quick))
    assert checkpoint.shipped_base(full) is not None, full
    mini = default_config(suite__name="tabletop", suite__image_size=32, policy__options=quick, policy__pretrain_steps=20)
    assert checkpoint.base_path(mini) == full
    wide = default_config(suite__name="tabletop", suite__image_size=32, policy__options={**quick, "width": 192},
                          policy__pretrain_steps=20)
    assert checkpoint.base_path(wide) == checkpoint.recipe_base_path(wide)
    assert checkpoint.shipped_base(checkpoint.base_path(wide)) is None
    monkeypatch.setenv("CRL_BUILD_BASE", "1")   # building bases: the short recipe is built, under its own name
    assert checkpoint.base_path(mini) == checkpoint.recipe_base_path(mini) != full


def test_every_shipped_base_was_built_by_its_recipe(tmp_path, monkeypatch):
    """The bases in assets/base/ carry the recipe their name's hash stands for, load as
    weights only, and ensure_base copies one into the cache instead of building it."""
    from pathlib import Path

    from crl.policies import checkpoint
    from crl.pretrain import ensure_base

    shipped = sorted(checkpoint.SHIPPED_DIR.glob("*.pt"))
    assert shipped, f"no base in {checkpoint.SHIPPED_DIR}"
    for p in shipped:
        summary = json.loads(Path(str(p) + ".json").read_text())
        ckpt = torch.load(p, map_location="cpu", weights_only=True)
        assert ckpt["meta"]["args"] == summary["args"]
        r = checkpoint.recipe(summary["suite"])
        assert {k: r[k] for k in summary["args"]} == summary["args"], p.name
        # The weights are the ones the sidecar measured: greedy success on its states, task
        # by task, and the parameter count (a checkpoint with other weights fails here).
        if summary["suite"] == "tabletop" and "head" not in summary:
            from crl.config import default_config
            from crl.policies import vla
            from crl.rollout import evaluate_tasks

            cfg = default_config(suite__name="tabletop", suite__image_size=32, policy__base=str(p),
                                 policy__options={"width": 96, "depth": 2, "heads": 4})
            policy = vla.make(cfg)
            base = vla.load_base_net(str(p), cfg["policy"]["options"])
            assert sum(t.numel() for t in base.parameters()) == summary["params"]
            tasks = ["place-red-plate", "place-green-bowl", "push-red-left"]
            cache: dict = {}
            try:
                got = evaluate_tasks(policy, cfg, tasks, list(range(summary["eval_states"])), cache)
            finally:
                for envs in cache.values():
                    envs.close()
            recorded = {**summary["train_success"], **summary["held_out_success"]}
            assert got == {t: recorded[t] for t in tasks}, (p.name, got)
    fake = tmp_path / "cache" / shipped[0].name
    monkeypatch.setattr("crl.pretrain.base_path", lambda cfg: fake)
    monkeypatch.delenv("CRL_BUILD_BASE", raising=False)
    said = []
    assert ensure_base({"policy": {}, "suite": {"name": "tabletop"}}, progress=said.append) == str(fake)
    assert fake.read_bytes() == shipped[0].read_bytes() and "copied from the checkout" in said[0], said
