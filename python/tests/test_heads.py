"""The VLA's action heads (policy.head = parallel | ar | chunked | flow) behind the policy
protocol: shapes, behaviour log-probs the learner recomputes, seeding, the ar head's causality,
Flow-SDE's transitions, demo targets, behaviour cloning and adapters."""
import math

import numpy as np
import pytest
import torch

from crl.config import default_config
from crl.policies import checkpoint, vla
from crl.policies.base import ACTION_DIM, demo_chunks, obs_rows, tokens_to_actions
from test_policy import obs_batch   # random observations with known and unseen words

SMALL = {"width": 32, "depth": 1, "heads": 2}
HEADS = ["parallel", "ar", "chunked", "flow"]


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """Tiny nets: a second intra-op thread only adds waits (many, on a busy machine)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def cfg_for(head: str, base: str = "", chunk: int = 0, **kw) -> dict:
    """A fixture config for a tiny net of ``head`` (the head keys set as plain dict keys)."""
    c = default_config(suite__name="fixture", suite__image_size=16, policy__base=base, policy__options=dict(SMALL),
                       policy__lora_rank=4, policy__lora_alpha=8, grpo__temperature=1.3, **kw)
    c["policy"].update(head=head, chunk=chunk)
    return c


@pytest.fixture(scope="module")
def bases(tmp_path_factory):
    """A random base checkpoint of every head (flow with a chunk of 2, to see H in its shapes)."""
    out = {}
    for head in HEADS:
        chunk = 2 if head == "flow" else 0
        torch.manual_seed(0)
        net = vla.VLANet(16, 4, **SMALL, head=head, chunk=chunk)
        path = tmp_path_factory.mktemp("base") / f"{head}.pt"
        vla.save_base(net, path)
        out[head] = cfg_for(head, str(path), chunk)
    return out


def perturb_adapter(policy, seed=1, scale=0.05):
    """Moves the trainable weights, so that an adapter (or a fine-tune) is not the identity."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for _, p in policy.trainable_parameters():
            p.add_(torch.randn(p.shape, generator=g) * scale)


def expected_shapes(policy, n):
    """(sample, logp, actions) shapes of the protocol for ``policy``'s head."""
    h, s = policy.chunk, policy.flow_steps
    sample = {"parallel": (n, 7), "ar": (n, 7), "chunked": (n, h, 7), "flow": (n, s + 1, h, 7)}[policy.head]
    length = {"parallel": 7, "ar": 7, "chunked": h * 7, "flow": s}[policy.head]
    return sample, (n, length), (n, h, 7)


@pytest.mark.parametrize("head", HEADS)
def test_act_shapes_and_recomputed_log_probs(bases, head):
    """The protocol's shapes; the learner recomputes the behaviour log-probs from the sample
    (other order, other batch size) within 1e-5; seeded sampling and greedy are reproducible."""
    p = vla.make(bases[head])
    assert p.head == head and p.chunk == {"parallel": 1, "ar": 1, "chunked": 8, "flow": 2}[head]
    perturb_adapter(p)
    obs = obs_batch(8)
    sample, logp, actions = p.act(obs, greedy=False, seed=11)
    s_shape, l_shape, a_shape = expected_shapes(p, 8)
    assert sample.shape == s_shape and sample.dtype == (np.float32 if head == "flow" else np.int64)
    assert logp.shape == l_shape and logp.dtype == np.float32 and np.isfinite(logp).all()
    assert actions.shape == a_shape and actions.dtype == np.float32 and (np.abs(actions) <= 1).all()
    if head == "flow":
        np.testing.assert_array_equal(actions, np.clip(sample[:, -1], -1, 1))
    else:
        assert (logp <= 0).all()
        np.testing.assert_array_equal(actions, tokens_to_actions(sample).reshape(a_shape))
    # the learner recomputes them: other order, other batch sizes, 1e-5
    perm = np.random.default_rng(0).permutation(8)
    re = p.log_probs(obs_rows(obs, perm), sample[perm])
    assert re.requires_grad and tuple(re.shape) == l_shape
    assert np.abs(re.detach().numpy() - logp[perm]).max() < 1e-5
    one = p.log_probs(obs_rows(obs, [0]), sample[:1]).detach().numpy()
    assert np.abs(one - logp[:1]).max() < 1e-5
    lp, ent = p.log_probs_entropy(obs, sample)
    assert tuple(ent.shape) == l_shape and torch.isfinite(ent).all()
    assert tuple(p.reference_log_probs(obs, sample).shape) == l_shape
    # seeded sampling is reproducible, another seed samples another action
    s2, l2, a2 = p.act(obs, greedy=False, seed=11)
    np.testing.assert_array_equal(sample, s2)
    np.testing.assert_array_equal(logp, l2)
    assert not np.array_equal(sample, p.act(obs, greedy=False, seed=12)[0])
    # greedy is deterministic (no seed) and reports the greedy sample's log-probs (flow: zeros)
    g1, gl1, ga1 = p.act(obs, greedy=True)
    g2, gl2, ga2 = p.act(obs, greedy=True)
    np.testing.assert_array_equal(g1, g2)
    np.testing.assert_array_equal(ga1, ga2)
    assert g1.shape == s_shape and gl1.shape == l_shape and ga1.shape == a_shape
    if head == "flow":
        assert (gl1 == 0).all()
    else:
        assert np.abs(p.log_probs(obs, g1).detach().numpy() - gl1).max() < 1e-5


@pytest.mark.parametrize("head", HEADS)
def test_a_row_samples_from_its_own_stream_whatever_shares_its_batch(bases, head):
    """Seeded per row (as an actor seeds each episode's decision), rows 2 and 5 give bitwise
    the same sample and log-probs when every other row of the batch holds another observation
    with another seed: an episode's samples are its own, whatever episodes share its calls
    (``crl.engine`` pads every call to its slot count, so the batch's size is fixed; whether a
    row may also change place is what the engine probes, in test_engine)."""
    p = vla.make(bases[head])
    perturb_adapter(p)
    obs, other = obs_batch(8, seed=0), obs_batch(8, seed=1)
    seeds = [1000 + 17 * b for b in range(8)]
    sample, logp, _ = p.act(obs, greedy=False, seed=seeds)
    mixed = {k: (list(v) if isinstance(v, list) else np.array(v)) for k, v in other.items()}
    mixed_seeds = [9_999 + b for b in range(8)]
    for row in (2, 5):
        for k in mixed:
            mixed[k][row] = obs[k][row]
        mixed_seeds[row] = seeds[row]
    s2, l2, _ = p.act(mixed, greedy=False, seed=mixed_seeds)
    np.testing.assert_array_equal(s2[[2, 5]], sample[[2, 5]])
    np.testing.assert_array_equal(l2[[2, 5]], logp[[2, 5]])
    # the other rows' samples are their own: another observation and seed, another sample
    assert not np.array_equal(np.delete(s2, [2, 5], 0), np.delete(sample, [2, 5], 0))
    with pytest.raises(ValueError, match="one per row"):
        p.act(obs, greedy=False, seed=seeds[:3])


def test_categorical_draws_each_bin_at_its_probability_and_never_an_empty_one():
    """The inverse-CDF draw behind every token head's sampling: over 40,000 uniforms each bin
    comes up at its probability (within 4 s.e.), a bin of zero mass never, and u = 0 or
    u just below 1 still land in bins with mass."""
    probs = torch.tensor([0.0, 0.1, 0.0, 0.6, 0.3, 0.0])
    u = torch.rand(40_000, generator=torch.Generator().manual_seed(0))
    draws = vla.categorical(probs.expand(len(u), -1), u)
    freq = torch.bincount(draws, minlength=6).double() / len(u)
    se = (probs.double() * (1 - probs.double()) / len(u)).sqrt()
    assert ((freq - probs.double()).abs() <= 4 * se + 1e-12).all(), freq
    edges = vla.categorical(probs.expand(2, -1), torch.tensor([0.0, 1.0 - 2**-24]))
    assert edges.tolist() == [1, 4]


def test_ar_token_d_conditions_only_the_tokens_after_it(bases):
    """Changing token d leaves the distributions of tokens ≤ d (and the log-probs of tokens
    < d) as they were and changes the log-probs of every token after it."""
    p = vla.make(bases["ar"])
    perturb_adapter(p, scale=0.3)
    obs = obs_batch(4)
    tokens, logp, _ = p.act(obs, greedy=False, seed=5)
    base_lp = p.log_probs(obs, tokens).detach()
    base_dist = p.dist_log_probs(obs, tokens).detach()
    for d in (0, 3, 5):
        changed = tokens.copy()
        changed[:, d] = (changed[:, d] + 97) % 256
        lp = p.log_probs(obs, changed).detach()
        dist = p.dist_log_probs(obs, changed).detach()
        assert torch.equal(dist[:, :d + 1], base_dist[:, :d + 1])     # π(· | tokens < d') for d' ≤ d
        assert torch.equal(lp[:, :d], base_lp[:, :d])
        assert (lp[:, d + 1:] - base_lp[:, d + 1:]).abs().amax(0).min() > 1e-4   # every later token
    # the last token conditions nothing
    changed = tokens.copy()
    changed[:, 6] = (changed[:, 6] + 1) % 256
    assert torch.equal(p.dist_log_probs(obs, changed).detach(), base_dist)


def test_flow_sde_chain_is_a_chain_of_gaussian_transitions(bases):
    """Each x_{k+1} of a sampled chain is N(μ_k, σ_k² δ) with RLinf's flow_sde mean and noise,
    computed here by hand from the net's velocity; greedy is the Euler ODE from x_0 = 0."""
    p = vla.make(bases["flow"])
    perturb_adapter(p)
    obs = obs_batch(5)
    chain, logp, actions = p.act(obs, greedy=False, seed=3)
    S, eta = p.flow_steps, p.noise_level
    assert (S, eta) == (checkpoint.DEFAULT_FLOW["steps"], checkpoint.DEFAULT_FLOW["noise_level"]) == (4, 0.5)
    chain = torch.as_tensor(chain, dtype=torch.float64)
    with torch.no_grad():
        h = p.net.features(*vla.encode_obs(obs))
        for k in range(S):
            tau, tau_next, delta = 1 - k / S, 1 - (k + 1) / S, 1 / S
            sigma = eta * math.sqrt(tau / (1 - (1 - 1 / S if k == 0 else tau)))
            x = chain[:, k]
            v = p.net.velocity(h, x.float(), tau).double()
            a_hat, eps_hat = x - v * tau, x + v * (1 - tau)
            mu = a_hat * (1 - tau_next) + eps_hat * (tau_next - sigma**2 * delta / (2 * tau))
            std = math.sqrt(delta) * sigma
            by_hand = torch.distributions.Normal(mu, std).log_prob(chain[:, k + 1]).sum((1, 2))
            np.testing.assert_allclose(logp[:, k], by_hand.numpy(), atol=1e-5, rtol=0)
            ent = p.log_probs_entropy(obs, chain.float().numpy())[1][:, k]
            np.testing.assert_allclose(ent.numpy(), torch.distributions.Normal(mu, std).entropy().sum((1, 2)).numpy(),
                                       atol=1e-5)
        # greedy: x_0 = 0, x_{k+1} = x_k - v δ
        g, gl, ga = p.act(obs, greedy=True)
        x = torch.zeros(5, p.chunk, ACTION_DIM)
        for k in range(S):
            x = x - p.net.velocity(h, x, 1 - k / S) / S
            np.testing.assert_allclose(g[:, k + 1], x.numpy(), atol=1e-6)
        np.testing.assert_allclose(ga, np.clip(x.numpy(), -1, 1), atol=1e-6)


def test_flow_noise_level_zero_samples_the_ode(bases):
    """policy.flow.noise_level = 0: sampling follows the Euler ODE from its x_0 (log-probs 0)."""
    cfg = dict(bases["flow"], policy={**bases["flow"]["policy"], "flow": {"steps": 4, "noise_level": 0.0}})
    p = vla.make(cfg)
    obs = obs_batch(3)
    chain, logp, _ = p.act(obs, greedy=False, seed=1)
    assert (logp == 0).all()
    x = torch.as_tensor(chain[:, 0])
    with torch.no_grad():
        h = p.net.features(*vla.encode_obs(obs))
        np.testing.assert_allclose(chain[:, 1], (x - p.net.velocity(h, x, 1.0) / 4).numpy(), atol=1e-6)


def test_chunked_demo_targets_stop_at_the_episode_end(bases):
    """A chunk holds the next steps of its own episode and repeats that episode's last step."""
    tokens = np.arange(10 * 7).reshape(10, 7)          # step t's tokens are 7t..7t+6
    episode = np.array([4, 4, 4, 7, 7, 7, 7, 7, 4, 4])  # three episodes (a repeated index is another run)
    chunks = demo_chunks(tokens, episode, 3)
    steps = chunks[..., 0] // 7
    np.testing.assert_array_equal(steps, [[0, 1, 2], [1, 2, 2], [2, 2, 2], [3, 4, 5], [4, 5, 6], [5, 6, 7],
                                          [6, 7, 7], [7, 7, 7], [8, 9, 9], [9, 9, 9]])
    np.testing.assert_array_equal(chunks, tokens[steps])
    demos = {"tokens": tokens % 256, "episode": episode}
    chunked, flow = vla.make(bases["chunked"]), vla.make(bases["flow"])
    t = chunked.demo_targets(demos)
    assert t.shape == (10, 8, 7) and t.dtype == np.int64
    np.testing.assert_array_equal(t[6, :, 0] // 7, [6, 7, 7, 7, 7, 7, 7, 7])
    a = flow.demo_targets(demos)
    assert a.shape == (10, 2, 7) and a.dtype == np.float32
    np.testing.assert_array_equal(a, tokens_to_actions(demo_chunks(tokens % 256, episode, 2)))
    np.testing.assert_array_equal(vla.make(bases["ar"]).demo_targets(demos), tokens % 256)
    with pytest.raises(KeyError, match="episode"):
        chunked.demo_targets({"tokens": tokens})


@pytest.mark.parametrize("head", HEADS)
def test_bc_loss_learns_a_few_demos(bases, head):
    """50 Adam steps of the head's behaviour-cloning loss on 12 fixed demo steps whose expert
    action depends on the instruction (the way crl.pretrain trains a base) bring the loss well
    down; the flow loss (its τ and ε drawn per call) is measured over 8 fixed draws."""
    torch.manual_seed(0)
    p = vla.VLAPolicy({**bases[head], "policy": {**bases[head]["policy"], "full_finetune": True}})
    obs = obs_batch(12, seed=3)
    per_instruction = np.random.default_rng(0).integers(0, 256, (4, 7))
    demos = {"tokens": per_instruction[np.arange(12) % 4], "episode": np.repeat([0, 1, 2], 4)}
    targets = p.demo_targets(demos)

    def loss_now():
        with torch.no_grad():
            return float(np.mean([p.bc_loss(obs, targets, seed=1000 + s).item() for s in range(8)]))

    before = loss_now()
    opt = torch.optim.Adam(p.net.parameters(), lr=1e-2)
    for step in range(50):
        loss = p.bc_loss(obs, targets, seed=step)
        opt.zero_grad()
        loss.backward()
        opt.step()
    after = loss_now()
    assert after < (0.6 if head == "flow" else 0.2) * before, (before, after)
    if head != "flow":   # cross-entropy of the raw logits, mean over the tokens
        t = torch.as_tensor(targets)
        ref = torch.nn.functional.cross_entropy(p.logits(obs, t).reshape(-1, 256), t.reshape(-1))
        assert p.bc_loss(obs, targets).item() == pytest.approx(ref.item(), abs=1e-6)


@pytest.mark.parametrize("head", HEADS)
def test_adapter_round_trip_with_peft_and_acting_only(bases, head):
    """The new heads' linear layers carry LoRA; adapter bytes reproduce the log-probs in a
    learner's (PEFT) and an actor's (acting_only) policy; reference_log_probs disables them."""
    trained = vla.make(bases[head])
    want = {"parallel": {"head"}, "ar": {"head", "qkv", "fc1"}, "chunked": {"head"},
            "flow": {"flow_in", "flow_time", "flow_out", "fc1", "fc2"}}[head]
    assert want <= set(trained.lora_targets)
    perturb_adapter(trained)
    data, cfg_json = trained.adapter_state()
    obs = obs_batch(5)
    sample, logp, _ = trained.act(obs, greedy=False, seed=2)
    for acting_only in (False, True):
        other = vla.make(bases[head], acting_only=acting_only)
        assert np.abs(other.log_probs(obs, sample).detach().numpy() - logp).max() > 1e-3
        other.load_adapter_state(data, cfg_json)
        assert np.abs(other.log_probs(obs, sample).detach().numpy() - logp).max() < 1e-5
        s2, l2, _ = other.act(obs, greedy=False, seed=2)     # an actor samples what the learner's policy samples
        if head == "flow":
            np.testing.assert_allclose(s2, sample, atol=1e-5)
        else:
            np.testing.assert_array_equal(s2, sample)
    with torch.no_grad(), trained.model.disable_adapter():
        ref = trained.log_probs(obs, sample)
    torch.testing.assert_close(trained.reference_log_probs(obs, sample), ref)


def test_full_finetune_and_save_adapter_for_a_new_head(bases, tmp_path):
    """Full fine-tune state round-trips for flow; a chunked adapter loads with PEFT."""
    from peft import PeftModel

    ff = vla.make({**bases["flow"], "policy": {**bases["flow"]["policy"], "full_finetune": True}})
    perturb_adapter(ff)
    data, cfg_json = ff.adapter_state()
    other = vla.make({**bases["flow"], "policy": {**bases["flow"]["policy"], "full_finetune": True}})
    other.load_adapter_state(data, cfg_json)
    obs = obs_batch(3)
    chain = ff.act(obs, greedy=False, seed=0)[0]
    torch.testing.assert_close(other.log_probs(obs, chain), ff.log_probs(obs, chain))
    a = vla.make(bases["chunked"])
    perturb_adapter(a)
    a.save_adapter(tmp_path / "ad")
    model = PeftModel.from_pretrained(vla.load_base_net(bases["chunked"]["policy"]["base"]), str(tmp_path / "ad"))
    with torch.no_grad():
        assert torch.equal(model(*vla.encode_obs(obs)), a.logits(obs))


def test_head_options_and_the_base_identity(bases):
    """Parallel keeps today's base names; other heads (chunk, flow steps) get their own; bad
    head options and a base of another head are errors that name the key."""
    parallel = cfg_for("parallel")
    plain = default_config(suite__name="fixture", suite__image_size=16, policy__options=dict(SMALL))
    for k in ("head", "chunk", "flow"):
        plain["policy"].pop(k, None)
    assert checkpoint.base_path(parallel) == checkpoint.base_path(plain)   # parallel: today's names
    assert "head" not in checkpoint.base_key(parallel)
    names = {h: checkpoint.base_path(cfg_for(h)).name for h in HEADS}
    assert len(set(names.values())) == 4
    assert "-ar-" in names["ar"] and "-chunked8-" in names["chunked"] and "-flow1s4-" in names["flow"]
    flow = cfg_for("flow")
    flow["policy"]["flow"] = {"steps": 8, "noise_level": 0.5}
    assert checkpoint.base_path(flow) != checkpoint.base_path(cfg_for("flow"))     # steps: another base
    flow["policy"]["flow"] = {"steps": 4, "noise_level": 0.9}
    assert checkpoint.base_path(flow) == checkpoint.base_path(cfg_for("flow"))     # noise: the same base
    assert checkpoint.head_options(cfg_for("chunked", chunk=3))["chunk"] == 3
    for bad, match in ((cfg_for("lstm"), "policy.head"), (cfg_for("ar", chunk=4), "policy.chunk"),
                       (cfg_for("flow", chunk=-1), "policy.chunk")):
        with pytest.raises(ValueError, match=match):
            checkpoint.head_options(bad)
    with pytest.raises(ValueError, match="policy.head = ar but base checkpoint"):
        vla.make({**bases["parallel"], "policy": {**bases["parallel"]["policy"], "head": "ar"}})
    with pytest.raises(ValueError, match="policy.chunk = 4 but base checkpoint"):
        vla.make({**bases["chunked"], "policy": {**bases["chunked"]["policy"], "chunk": 4}})
    assert "head" not in vla.VLANet(16, 4, **SMALL).arch                     # a parallel net's arch is today's
