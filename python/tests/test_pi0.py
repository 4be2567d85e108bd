"""π0 from transformers as a crl policy: a tiny randomly initialised PI0ForConditionalGeneration
(nothing downloaded) speaking the flow head's protocol, with LoRA on every linear layer,
through a GRPO update, an adapter on the wire, PEFT on disk and a checkpoint directory."""
import numpy as np
import pytest
import torch

from crl.config import default_config
from crl.policies import load_policy
from crl.trainer import Trainer


def cfg(**policy):
    return default_config(run={"name": "pi0", "seed": 3, "method": "seqft"},
                          suite={"name": "fixture", "train": ["reach-left"], "held_out": [], "image_size": 16},
                          policy={"entry": "crl.policies.pi0:make", "head": "flow", "chunk": 3, "lora_rank": 4,
                                  "lora_alpha": 8, "flow": {"noise_level": 1.0}, **policy},
                          grpo={"lr": 1e-2, "group_size": 2})


def obs(n=6, seed=0):
    r = np.random.default_rng(seed)
    return {"rgb": r.integers(0, 255, (n, 16, 16, 3), dtype=np.uint8),
            "proprio": r.uniform(-1, 1, (n, 4)).astype(np.float32),
            "instruction": ["move the dot to the left"] * 3 + ["move the dot to the right"] * 3}


def test_pi0_acts_in_chunks_and_the_learner_recomputes_the_actors_log_probs():
    pol = load_policy(cfg())
    o = obs()
    chain, logp, actions = pol.act(o, greedy=False, seed=0)
    assert chain.shape == (6, 5, 3, 7) and logp.shape == (6, 4) and actions.shape == (6, 3, 7)
    np.testing.assert_array_equal(actions, np.clip(chain[:, -1], -1, 1))
    np.testing.assert_allclose(pol.log_probs(o, chain).detach().numpy(), logp, atol=1e-5, rtol=0)
    # Row by row the same: a row's log-probs do not depend on the rest of the batch.
    one = {k: v[2:3] for k, v in o.items()}
    np.testing.assert_allclose(pol.log_probs(one, chain[2:3]).detach().numpy(), logp[2:3], atol=1e-5, rtol=0)
    # Seeded sampling repeats; greedy is the deterministic ODE (log-probs 0, the same chunk every time).
    np.testing.assert_array_equal(pol.act(o, greedy=False, seed=0)[0], chain)
    g1, glp, _ = pol.act(o, greedy=True)
    assert np.all(glp == 0) and np.array_equal(g1, pol.act(o, greedy=True)[0]) and np.all(g1[:, 0] == 0)
    # The instruction reaches the action expert through the VLM's cache.
    assert not np.allclose(g1[0], g1[3])


def test_pi0_has_lora_on_every_linear_layer():
    from peft.tuners.lora import LoraLayer

    from crl.policies.pi0 import _load

    linear = {n for n, m in _load(cfg()["policy"], cfg(), 3).named_modules() if isinstance(m, torch.nn.Linear)}
    pol = load_policy(cfg())
    wrapped = {n for n, m in pol.net.named_modules() if isinstance(m, LoraLayer)}
    assert len(linear) > 20 and wrapped == linear
    # every part of π0: the vision tower, the VLM's text model, the action expert, the projections
    for part in ("vision_tower", "vlm.language_model", "dit", "action_in_proj", "state_proj", "action_out_proj",
                 "multi_modal_projector"):
        assert any(part in n for n in wrapped), part
    total, trainable = pol.num_parameters()
    assert 0 < trainable < total


def test_pi0_trains_with_grpo_and_its_adapter_travels(tmp_path):
    t = Trainer(cfg(), str(tmp_path))
    o = obs()
    chain, logp, _ = t.policy.act(o, greedy=False, seed=0)
    batch = {**o, "tokens": chain, "logp": logp, "advantages": np.array([1, 1, 1, -1, -1, -1], np.float32),
             "episode": np.array([0, 0, 0, 1, 1, 1]), "task": ["reach-left"] * 6}
    before = t.policy.log_probs(o, chain).detach()
    s = t.update(batch)
    assert not s["skipped"] and t.version == 1 and s["ratio"] == pytest.approx(1.0, abs=1e-6), s
    after = t.policy.log_probs(o, chain).detach()
    # GRPO made the positive episode's chain more likely and the negative one's less.
    assert float((after - before)[:3].sum()) > 0 > float((after - before)[3:].sum())
    # The adapter disabled is the base: the reference log-probs are the ones before the update.
    torch.testing.assert_close(t.policy.reference_log_probs(o, chain), before, atol=1e-5, rtol=0)
    # On the wire: an actor's copy (same seed, same random base) acts the same once it loads it.
    st, c = t.adapter_state()
    actor = load_policy(cfg(), acting_only=True)
    assert not torch.allclose(actor.log_probs(o, chain), after, atol=1e-3)
    actor.load_adapter_state(st, c)
    torch.testing.assert_close(actor.log_probs(o, chain), after, atol=1e-5, rtol=0)
    # On disk: PEFT loads the stage adapter onto transformers' π0.
    t.end_stage(1, str(tmp_path / "stage-1"))
    from peft import PeftModel

    from crl.policies.pi0 import _load

    base = _load(cfg()["policy"], cfg(), 3)
    m = PeftModel.from_pretrained(base, str(tmp_path / "stage-1"))
    x = torch.as_tensor(chain[:, 1])
    with torch.no_grad():
        v = m.base_model.model.velocity(m.base_model.model.features(m.base_model.model.inputs(o, "cpu")), x, 0.75)
        want = t.policy.net.velocity(t.policy._features(o), x, 0.75)
    torch.testing.assert_close(v, want, atol=1e-5, rtol=0)


def test_a_pi0_checkpoint_directory_is_loaded_and_bad_ones_are_refused(tmp_path):
    from crl.policies.pi0 import _load

    _load(cfg()["policy"], cfg(), 3).model.save_pretrained(str(tmp_path / "pi0"))   # the tiny base, as transformers saves it
    tiny, o = load_policy(cfg()), obs()
    chain, logp, _ = tiny.act(o, greedy=False, seed=1)
    loaded = load_policy(cfg(base=str(tmp_path / "pi0"), chunk=0))
    assert loaded.chunk == 3
    np.testing.assert_allclose(loaded.log_probs(o, chain).detach().numpy(), logp, atol=1e-5, rtol=0)
    with pytest.raises(ValueError, match="predicts chunks of 3"):
        load_policy(cfg(base=str(tmp_path / "pi0"), chunk=5))
    with pytest.raises(FileNotFoundError, match="checkpoint directory"):
        load_policy(cfg(base=str(tmp_path / "nothing")))
    with pytest.raises(ValueError, match='set policy.head = "flow"'):
        load_policy(cfg(head="chunked"))
    with pytest.raises(ValueError, match="unknown policy.options"):
        load_policy(cfg(options={"depth": 2}))
