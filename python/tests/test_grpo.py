"""GRPO loss, advantages and clipping against hand-computed numbers."""
import math

import numpy as np
import pytest
import torch

from crl import grpo


def test_group_advantages_match_the_vectors_the_rust_learner_is_tested_against():
    import json
    from pathlib import Path

    v = json.loads((Path(__file__).resolve().parent / "data" / "grpo_advantages.json").read_text())
    for case in v["cases"]:
        np.testing.assert_allclose(grpo.group_advantages(case["returns"], eps=v["eps"]), case["advantages"], atol=1e-5)


def test_group_advantages_hand_computed():
    # R = [1, 0, 0, 1]: mean 0.5, population std 0.5 -> ±1 / (1 + 2e-6)
    adv = grpo.group_advantages([1.0, 0.0, 0.0, 1.0])
    np.testing.assert_allclose(adv, [0.999998, -0.999998, -0.999998, 0.999998], rtol=0, atol=1e-6)
    # R = [1, 0, 0, 0]: mean 0.25, std sqrt(0.1875) = 0.4330127
    adv = grpo.group_advantages([1, 0, 0, 0])
    np.testing.assert_allclose(adv, [1.7320508, -0.5773503, -0.5773503, -0.5773503], atol=1e-5)
    assert not grpo.zero_variance([1, 0, 0, 0])


def test_zero_variance_group():
    np.testing.assert_array_equal(grpo.group_advantages([1, 1, 1, 1]), [0, 0, 0, 0])
    np.testing.assert_array_equal(grpo.group_advantages([0, 0, 0]), [0, 0, 0])
    assert grpo.zero_variance([1, 1, 1]) and grpo.zero_variance([0.0, 0.0])


def test_episode_weights_each_episode_counts_equally():
    w = grpo.episode_weights([0, 0, 0, 1])   # episode 0 has 3 steps, episode 1 has 1
    np.testing.assert_allclose(w.numpy(), [1 / 6, 1 / 6, 1 / 6, 1 / 2], atol=1e-7)


def test_grpo_loss_hand_computed():
    # 3 steps, 1 token each (7 tokens work the same: the mean over tokens of a step).
    # step 0 (episode 0): ratio e^0.5 = 1.6487 > 1.28, A = +1 -> clipped: min(1.6487, 1.28) = 1.28
    # step 1 (episode 0): ratio e^-0.5 = 0.6065 < 0.8, A = +1 -> min(0.6065, 0.8) = 0.6065 (unclipped side)
    # step 2 (episode 1): ratio e^-0.5 = 0.6065, A = -1 -> min(-0.6065, -0.8) = -0.8 (clipped)
    logp_old = torch.tensor([[-1.0], [-1.0], [-1.0]])
    logp = torch.tensor([[-0.5], [-1.5], [-1.5]], requires_grad=True)
    adv = torch.tensor([1.0, 1.0, -1.0])
    w = grpo.episode_weights([0, 0, 1])      # [1/4, 1/4, 1/2]
    loss, stats = grpo.grpo_loss(logp, logp_old, adv, w, 0.2, 0.28)
    e = math.exp(-0.5)
    expected = -(0.25 * 1.28 + 0.25 * e + 0.5 * -0.8)
    assert loss.item() == pytest.approx(expected, abs=1e-6)
    assert loss.item() == pytest.approx(-0.0716327, abs=1e-6)      # −(0.32 + 0.1516327 − 0.4)
    # all three ratios are outside [0.8, 1.28]
    assert stats["clip_frac"].item() == pytest.approx(1.0)
    # approx_kl (k3) = (ρ − 1) − log ρ: step0 e^.5 − 1.5 = 0.148721, steps 1, 2: e^-.5 − .5 = 0.106531
    assert stats["approx_kl"].item() == pytest.approx(0.25 * 0.148721 + 0.75 * 0.106531, abs=1e-5)
    # the mean ratio the loggers show: 0.25 · e^0.5 + 0.75 · e^-0.5
    assert stats["ratio"].item() == pytest.approx(0.25 * math.exp(0.5) + 0.75 * e, abs=1e-6)
    loss.backward()
    # gradient flows only through the unclipped term: d/dlogp of −w ρ A = −0.25 · e^-0.5 at step 1
    np.testing.assert_allclose(logp.grad.numpy()[:, 0], [0.0, -0.25 * e, 0.0], atol=1e-6)


def test_ratio_one_gives_minus_mean_advantage_and_token_mean():
    logp = torch.full((2, 7), -2.0)
    adv = torch.tensor([0.5, -1.5])
    loss, stats = grpo.grpo_loss(logp, logp.clone(), adv, grpo.episode_weights([0, 1]))
    assert loss.item() == pytest.approx(-(0.5 * 0.5 + 0.5 * -1.5))   # 0.5
    assert stats["clip_frac"].item() == 0.0 and stats["approx_kl"].item() == pytest.approx(0.0)


def test_kl_and_entropy_terms():
    logp = torch.tensor([[-1.0]])
    ref = torch.tensor([[-1.5]])
    ent = torch.tensor([[2.0]])
    base, _ = grpo.grpo_loss(logp, logp.clone(), torch.tensor([0.0]), torch.ones(1))
    with_terms, _ = grpo.grpo_loss(logp, logp.clone(), torch.tensor([0.0]), torch.ones(1),
                                   kl_coef=0.1, logp_ref=ref, entropy=ent, entropy_coef=0.01)
    d = -0.5                                                        # k3: e^d − d − 1 = 0.1065307
    assert with_terms.item() - base.item() == pytest.approx(0.1 * (math.exp(d) - d - 1) - 0.01 * 2.0, abs=1e-6)


def _loss_by_hand(logp, logp_old, adv, weights, clip_low, clip_high, kl_coef=0.0, logp_ref=None, entropy=None,
                  entropy_coef=0.0):
    """The GRPO objective (paper, appendix, GRPO) term by term in plain Python: the oracle the
    vectorised loss is checked against."""
    total_w = sum(weights)
    loss, stats = 0.0, {"clip_frac": 0.0, "ratio": 0.0, "approx_kl": 0.0, "kl_ref": 0.0, "entropy": 0.0}
    for i, w in enumerate(weights):
        w = w / total_w
        L = len(logp[i])
        surr = kl = ent = clipped = ratios = approx = 0.0
        for j in range(L):
            r = math.exp(logp[i][j] - logp_old[i][j])
            rc = min(max(r, 1.0 - clip_low), 1.0 + clip_high)
            surr += min(r * adv[i], rc * adv[i]) / L
            ref = (logp_ref or logp_old)[i][j]
            d = ref - logp[i][j]
            kl += (math.exp(d) - d - 1.0) / L
            ent += (entropy[i][j] if entropy else 0.0) / L
            clipped += (r < 1.0 - clip_low or r > 1.0 + clip_high) / L
            ratios += r / L
            approx += ((r - 1.0) - (logp[i][j] - logp_old[i][j])) / L
        loss += w * (-surr + kl_coef * kl - entropy_coef * ent)
        for k, v in (("clip_frac", clipped), ("ratio", ratios), ("approx_kl", approx), ("kl_ref", kl), ("entropy", ent)):
            stats[k] += w * v
    return loss, stats


def test_the_loss_matches_the_objective_term_by_term_with_weights_advantages_kl_and_entropy():
    # Three decisions of two factors; unnormalised weights, advantages of several sizes and
    # both signs, ratios inside the clip range and beyond it on either side.
    logp_old = [[-1.0, -2.0], [-0.5, -1.5], [-2.0, -0.3]]
    logp = [[-0.7, -2.1], [-1.2, -1.4], [-1.6, 0.1]]
    logp_ref = [[-1.1, -1.9], [-0.6, -1.6], [-1.8, -0.2]]
    entropy = [[0.9, 1.1], [0.4, 0.6], [1.3, 1.7]]
    adv, weights = [0.5, -2.0, 1.5], [1.0, 2.0, 3.0]
    T = lambda x: torch.tensor(x, dtype=torch.float64)  # noqa: E731
    for kl_coef, entropy_coef, ref in [(0.0, 0.0, None), (0.3, 0.0, None), (0.3, 0.05, logp_ref), (0.0, 0.05, None)]:
        loss, stats = grpo.grpo_loss(T(logp), T(logp_old), T(adv), T(weights), 0.2, 0.28, kl_coef,
                                     T(ref) if ref else None, T(entropy), entropy_coef)
        want, want_stats = _loss_by_hand(logp, logp_old, adv, weights, 0.2, 0.28, kl_coef, ref, entropy, entropy_coef)
        assert float(loss) == pytest.approx(want, abs=1e-9), (kl_coef, entropy_coef, ref)
        for k in ("clip_frac", "ratio", "approx_kl", "entropy"):
            assert float(stats[k]) == pytest.approx(want_stats[k], abs=1e-9), k
        assert ("kl_ref" in stats) == bool(kl_coef)
        if kl_coef:
            assert float(stats["kl_ref"]) == pytest.approx(want_stats["kl_ref"], abs=1e-9)
    # The paper's clip range and no KL or entropy term are the defaults.
    by_default, _ = grpo.grpo_loss(T(logp), T(logp_old), T(adv), T(weights), entropy=T(entropy))
    assert float(by_default) == pytest.approx(_loss_by_hand(logp, logp_old, adv, weights, 0.20, 0.28)[0], abs=1e-9)


def test_zero_variance_of_one_return_and_advantages_in_float32():
    assert grpo.zero_variance([3.0]) and grpo.zero_variance([]) and not grpo.zero_variance([1, 0])
    assert grpo.group_advantages([1, 0, 0]).dtype == np.float32


def test_decision_weights_average_episodes_or_tokens_and_step_mean_uses_them():
    ep = [0, 0, 0, 1]
    w = grpo.decision_weights(ep, "episode_mean")
    assert w.dtype == torch.float32
    torch.testing.assert_close(w, torch.tensor([1 / 6, 1 / 6, 1 / 6, 1 / 2]))
    torch.testing.assert_close(grpo.decision_weights(ep, "token_mean"), torch.full((4,), 0.25))
    torch.testing.assert_close(grpo.decision_weights(ep), w, msg="episode_mean is the default")
    torch.testing.assert_close(grpo.decision_weights([7], "token_mean"), torch.ones(1))
    with pytest.raises(ValueError, match="loss_agg"):
        grpo.decision_weights(ep, "sum")
    x = torch.tensor([[1.0, 3.0], [2.0, 2.0], [0.0, 0.0], [4.0, 8.0]])
    # Factors average first (2, 2, 0, 6), then decisions by w: (2 + 2 + 0) / 6 + 6 / 2 = 11 / 3.
    assert float(grpo.step_mean(x, w)) == pytest.approx(11 / 3)
    assert float(grpo.step_mean(x, 2 * w)) == pytest.approx(11 / 3), "weights are normalised"
