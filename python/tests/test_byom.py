"""Bring your own model: a tiny Hugging Face transformers model (random weights from a config,
nothing downloaded) wrapped by PEFT, through a GRPO update and an adapter publish."""
import numpy as np
import pytest
import torch

from crl.config import default_config
from crl.policies import load_policy
from crl.trainer import Trainer


def cfg():
    return default_config(run={"name": "byom", "seed": 3, "method": "seqft"},
                          suite={"name": "fixture", "train": ["reach-left"], "held_out": [], "image_size": 16},
                          policy={"entry": "crl.policies.hf:make", "lora_rank": 4, "lora_alpha": 8},
                          grpo={"lr": 1e-2, "group_size": 2})


def obs(n=6, seed=0):
    r = np.random.default_rng(seed)
    return {"rgb": r.integers(0, 255, (n, 16, 16, 3), dtype=np.uint8),
            "proprio": r.uniform(-1, 1, (n, 4)).astype(np.float32),
            "instruction": ["move the dot to the left"] * n}


def test_a_transformers_model_trains_with_grpo_and_its_adapter_travels(tmp_path):
    t = Trainer(cfg(), str(tmp_path))
    o = obs()
    tokens, logp, _ = t.policy.act(o, greedy=False, seed=0)
    batch = {**o, "tokens": tokens, "logp": logp, "advantages": np.array([1, 1, 1, -1, -1, -1], np.float32),
             "episode": np.array([0, 0, 0, 1, 1, 1]), "task": ["reach-left"] * 6}
    before = t.policy.log_probs(o, tokens).detach()
    s = t.update(batch)
    assert not s["skipped"] and t.version == 1, s
    after = t.policy.log_probs(o, tokens).detach()
    # GRPO moved the likelihood of the positive episode up and of the negative one down.
    assert float((after - before)[:3].sum()) > 0 > float((after - before)[3:].sum())
    # The adapter on the wire: an actor's copy (same seed, same random base) acts the same.
    st, c = t.adapter_state()
    actor = load_policy(cfg())
    assert not torch.allclose(actor.dist_log_probs(o), t.policy.dist_log_probs(o))
    actor.load_adapter_state(st, c)
    assert torch.allclose(actor.dist_log_probs(o), t.policy.dist_log_probs(o), atol=1e-6)
    # And on disk, loadable by PEFT onto the base model.
    t.end_stage(1, str(tmp_path / "stage-1"))
    from peft import PeftModel

    from crl.policies.hf import HFNet, encode

    torch.manual_seed(3)
    base = HFNet(32, 1, 2)
    m = PeftModel.from_pretrained(base, str(tmp_path / "stage-1"))
    with torch.no_grad():
        assert torch.allclose(m(*encode(o)), t.policy.logits(o), atol=1e-5)


def test_a_transformers_model_decodes_a_chunk_in_parallel_as_openvla_oft(tmp_path):
    """policy.head = "chunked" on the transformers backbone: H·7 action queries after the
    observation's tokens, one pass, a chunk of H actions; the learner recomputes the actor's
    log-probs and GRPO moves them."""
    c = cfg()
    c["policy"].update(head="chunked", chunk=3)
    t = Trainer(c, str(tmp_path))
    o = obs()
    tokens, logp, actions = t.policy.act(o, greedy=False, seed=0)
    assert tokens.shape == (6, 3, 7) and logp.shape == (6, 21) and actions.shape == (6, 3, 7)
    np.testing.assert_allclose(t.policy.log_probs(o, tokens).detach().numpy(), logp, atol=1e-5, rtol=0)
    # a row's chunk does not depend on the other rows of the batch
    one = {"rgb": o["rgb"][4:5], "proprio": o["proprio"][4:5], "instruction": o["instruction"][4:5]}
    np.testing.assert_allclose(t.policy.log_probs(one, tokens[4:5]).detach().numpy(), logp[4:5], atol=1e-5, rtol=0)
    batch = {**o, "tokens": tokens, "logp": logp, "advantages": np.array([1, 1, 1, -1, -1, -1], np.float32),
             "episode": np.array([0, 0, 0, 1, 1, 1]), "task": ["reach-left"] * 6}
    before = t.policy.log_probs(o, tokens).detach()
    assert not t.update(batch)["skipped"]
    after = t.policy.log_probs(o, tokens).detach()
    assert float((after - before)[:3].sum()) > 0 > float((after - before)[3:].sum())
    actor = load_policy(c)
    actor.load_adapter_state(*t.adapter_state())
    torch.testing.assert_close(actor.log_probs(o, tokens), after, atol=1e-5, rtol=0)
    c["policy"].update(head="ar", chunk=0)
    with pytest.raises(ValueError, match="decodes tokens in parallel"):
        load_policy(c)
