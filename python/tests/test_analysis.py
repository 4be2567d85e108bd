"""The analysis numbers on matrices whose effective rank and nuclear norm are known."""
import numpy as np
import pytest
import torch

from crl.analysis import effective_rank, fisher_energy, nuclear_norm


def test_effective_rank_and_nuclear_norm_of_known_matrices():
    # σ = (3, 3, 0): p = (½, ½) → exp(H) = 2; Σσ = 6.
    m = np.diag([3.0, 3.0, 0.0])
    assert effective_rank(m) == pytest.approx(2.0)
    assert nuclear_norm(m) == pytest.approx(6.0)
    # A rank-1 outer product: effective rank 1, nuclear norm ‖u‖‖v‖.
    u, v = np.array([1.0, 2.0, 2.0]), np.array([3.0, 4.0])
    assert effective_rank(np.outer(u, v)) == pytest.approx(1.0)
    assert nuclear_norm(np.outer(u, v)) == pytest.approx(3.0 * 5.0)
    # A rotation of identity 4×4: four equal singular values.
    q, _ = np.linalg.qr(np.random.default_rng(0).normal(size=(4, 4)))
    assert effective_rank(q) == pytest.approx(4.0)
    assert effective_rank(np.zeros((3, 3))) == 0.0


def test_fisher_energy_is_the_rayleigh_quotient_of_the_normalised_diagonal():
    f = {"a": torch.tensor([2.0, 0.0]), "b": torch.tensor([1.0])}
    # f / max f = (1, 0, ½); g = (1, 1, 2): (1·1 + 0·1 + ½·4) / (1 + 1 + 4) = 3 / 6.
    g = {"a": torch.tensor([1.0, 1.0]), "b": torch.tensor([2.0])}
    assert fisher_energy(f, g) == pytest.approx(0.5)
    assert fisher_energy(f, {"a": torch.tensor([0.0, 3.0]), "b": torch.tensor([0.0])}) == pytest.approx(0.0)


def test_geometry_moves_with_the_update_and_names_no_layer_that_did_not_change():
    from crl.analysis import geometry

    rng = np.random.default_rng(1)
    w0 = {"a": torch.eye(6), "b": torch.eye(6)}
    low = torch.as_tensor(rng.normal(size=(6, 2)) @ rng.normal(size=(2, 6)), dtype=torch.float32)
    one, twice = geometry({"a": low}, w0), geometry({"a": 2 * low}, w0)
    # A rank-2 ΔW: effective rank in (1, 2], the same at any scale; the norms double with ΔW.
    assert 1.0 < one["effective_rank_mean"] <= 2.0 + 1e-6
    assert twice["effective_rank_mean"] == pytest.approx(one["effective_rank_mean"], rel=1e-5)
    assert twice["nuclear_norm_mean"] == pytest.approx(2 * one["nuclear_norm_mean"], rel=1e-5)
    assert twice["nuclear_norm_rel_mean"] == pytest.approx(one["nuclear_norm_mean"] / 3.0, rel=1e-5)  # ‖I₆‖* = 6
    full = geometry({"a": torch.as_tensor(rng.normal(size=(6, 6)), dtype=torch.float32)}, w0)
    assert full["effective_rank_mean"] > 3.0
    # No ΔW at all: no layer, and no figure to report.
    none = geometry({}, w0)
    assert none["layers"] == 0 and none["effective_rank_mean"] is None and none["nuclear_norm_mean"] is None
