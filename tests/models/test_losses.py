"""The coefficient losses against the equations they implement, on fresh random inputs."""

import numpy as np
import pytest
import torch

from models.coefs import from_vector, to_vectors, vector_size
from models.losses import (
    ClippedKL,
    Se2Reconstruction,
    clip_normalise,
    coefficient_loss,
    quarter_turn_orbits,
    reconstruction_kl_loss,
)
from onboard.mappers import ExactMapper, basis_for
from tests.conftest import random_belief


def _clipped_rows(rng, rows=5, states=300):
    """Reconstruction-like rows: a positive bulk, negative lobes, some cells under the floor."""
    rec = rng.standard_normal((rows, states))
    rec[:, : states // 3] = 10.0 * np.abs(rec[:, : states // 3])
    return torch.tensor(rec, dtype=torch.float64)


def test_clipped_kl_is_the_divergence_with_its_exact_gradient():
    """``ClippedKL`` against autograd through the plain lines (clip at ``f`` times the row's
    maximum, renormalise, ``sum p log(p / q)``), and against finite differences."""
    rng = np.random.default_rng()
    rec = _clipped_rows(rng)
    p = clip_normalise(torch.tensor(np.abs(rng.standard_normal(rec.shape))), 1e-6)
    p[0, :7] = 0.0  # empty truth cells: 0 log 0 = 0
    p = p / p.sum(1, keepdim=True)
    floor = 0.3  # high, so that many cells are clipped

    ref_rec = rec.clone().requires_grad_(True)
    q = clip_normalise(ref_rec, floor)
    logp = torch.log(torch.where(p > 0, p, 1.0))
    ref = (p * (logp - q.log())).sum(1)
    (ref_grad,) = torch.autograd.grad(ref.sum(), ref_rec)

    got_rec = rec.clone().requires_grad_(True)
    got = ClippedKL.apply(got_rec, p, floor)
    (got_grad,) = torch.autograd.grad(got.sum(), got_rec)
    torch.testing.assert_close(got, ref.detach(), rtol=1e-12, atol=1e-14)
    # The maximum's gradient sums every clipped cell's: rounding of order 1e-8 of it there.
    torch.testing.assert_close(got_grad, ref_grad, rtol=1e-6,
                               atol=1e-8 * float(ref_grad.abs().max()))
    assert torch.autograd.gradcheck(lambda r: ClippedKL.apply(r, p, floor),
                                    (rec.clone().requires_grad_(True),))


def test_quarter_turn_orbits_turn_the_position_factors_by_i_to_the_l(config):
    """Every cell once, and ``F_ls`` on orbit row ``k`` is row 0's times ``i^(l k)``: the
    identity the SE(2) loss folds in."""
    grid, sensor = config.grid_geometry, config.sensor_for("fov")
    basis = basis_for(grid, sensor)
    K = basis.order
    orbits = quarter_turn_orbits(grid)
    assert orbits.shape == (4, grid.n**2 // 4)
    assert sorted(orbits.ravel()) == list(range(grid.n**2))
    pos = basis._pos.reshape(grid.n**2, 2 * K + 1, K)
    for k in range(4):
        phase = (1j ** (basis.l_values * k))[None, :, None]
        np.testing.assert_allclose(pos[orbits[k]], pos[orbits[0]] * phase, atol=1e-12)


@pytest.mark.parametrize("q_step", [1, 2])
def test_se2_reconstruction_is_the_basis_reconstruction(config, rng, q_step):
    """``Se2Reconstruction`` of normalised vectors against ``Se2Basis.reconstruct`` of the
    coefficient arrays (``from_vector``), state by state (``states`` says which)."""
    grid, sensor = config.grid_geometry, config.sensor_for("fov")
    basis = basis_for(grid, sensor)
    K, n = basis.order, grid.n
    D = vector_size("fov", K, q_step)
    vec = rng.standard_normal((3, D))
    mean, scale = rng.standard_normal(D), 0.7
    reconstruct = Se2Reconstruction(basis, mean, scale, q_step)
    got = reconstruct(torch.tensor((vec - mean) / scale, dtype=torch.float32)).numpy()
    cell, heading = reconstruct.states.T
    assert reconstruct.headings == (grid.headings // 2 if q_step == 2 else grid.headings)
    assert got.shape == (3, n * n * reconstruct.headings)
    for y, row in zip(vec, got, strict=True):
        want = basis.reconstruct(from_vector(y, "fov", K, q_step)).reshape(n * n, -1)
        np.testing.assert_allclose(row, want[cell, heading], rtol=0,
                                   atol=2e-5 * np.abs(want).max())
        if q_step == 2:  # the headings left out repeat the ones made
            np.testing.assert_allclose(want[:, grid.headings // 2:], want[:, : grid.headings // 2],
                                       atol=1e-12 * np.abs(want).max())


@pytest.mark.parametrize("q_step", [1, 2])
def test_se2_reconstruction_kl_loss_matches_the_metric(config, rng, q_step):
    """The FOV 'kl' training loss (torch, float32) is the evaluation's reconstruction KL."""
    from models.coefs import reconstruction_kl


    grid, sensor = config.grid_geometry, config.sensor_for("fov")
    basis = basis_for(grid, sensor)
    K = basis.order
    exact = ExactMapper(grid, sensor, "mutual", basis)
    coefs = np.stack([exact.coefficients(random_belief(rng, grid.n))[K:] for _ in range(3)])
    vec = to_vectors(coefs, "fov", q_step).astype(np.float64)
    noisy = vec + 0.1 * vec.std() * rng.standard_normal(vec.shape)
    mean, scale = vec.mean(0), float(vec.std())
    loss = reconstruction_kl_loss(basis, mean, scale, l1_weight=0.0, q_step=q_step)
    got = float(loss(torch.tensor((noisy - mean) / scale, dtype=torch.float32),
                     torch.tensor((vec - mean) / scale, dtype=torch.float32)))
    want = np.mean([reconstruction_kl(basis, from_vector(a, "fov", K, q_step),
                                      from_vector(b, "fov", K, q_step))
                    for a, b in zip(vec, noisy, strict=True)])
    assert got == pytest.approx(want, rel=1e-3)




@pytest.mark.parametrize("weight", [0.0, 0.01, 0.1])
def test_kl_coefficient_loss_adds_l1_weight_times_the_l1(weight):
    """``TrainSettings.kl_l1_weight`` reaches the 'kl' loss: it is the reconstruction KL plus
    that weight times the mean absolute error of the normalised vectors."""

    from onboard.fourier.r2 import CosineBasis
    from onboard.geometry import Grid

    rng = np.random.default_rng()
    basis = CosineBasis(Grid(size_m=80.0, n=8), order=3)
    mean, scale = np.zeros(16), 1.0
    mean[0] = 1.0 / 80.0  # a positive constant term: reconstructions near uniform
    target = torch.tensor(0.002 * rng.standard_normal((4, 16)))
    pred = target + torch.tensor(0.001 * rng.standard_normal((4, 16)))
    kl_only = float(coefficient_loss("kl", basis, mean, scale, l1_weight=0.0)(pred, target))
    got = float(coefficient_loss("kl", basis, mean, scale, l1_weight=weight)(pred, target))
    assert kl_only > 0
    assert got == pytest.approx(kl_only + weight * float((pred - target).abs().mean()),
                                rel=1e-9)


@pytest.mark.parametrize("modality", ["bearing", "fov"])
def test_prepared_targets_give_the_same_loss_and_gradient(config, modality):
    """``ReconstructionKL.prepared`` on rows of ``prepare`` is the plain loss, value and
    gradient, for both bases (the training loop prepares fixed targets once)."""
    rng = np.random.default_rng()
    grid, sensor = config.grid_geometry, config.sensor_for(modality)
    basis = basis_for(grid, sensor)
    q_step = 2 if modality == "fov" else 1
    dim = vector_size(modality, basis.order, q_step)
    mean = 0.01 * rng.standard_normal(dim)
    mean[0] = 1.0
    loss = reconstruction_kl_loss(basis, mean, 0.02, l1_weight=0.1, q_step=q_step)
    target = torch.tensor(rng.standard_normal((7, dim)), dtype=torch.float32)
    pred = (target + 0.3 * torch.randn(7, dim)).requires_grad_(True)
    rows = loss.prepare(target, chunk=3)  # chunks that do not divide the rows
    assert rows.shape[1] > dim + 1
    plain = loss(pred, target)
    (g_plain,) = torch.autograd.grad(plain, pred)
    got = loss.prepared(pred, rows)
    (g_got,) = torch.autograd.grad(got, pred)
    assert plain.item() > 0
    assert got.item() == pytest.approx(plain.item(), rel=1e-6)
    torch.testing.assert_close(g_got, g_plain, rtol=1e-5, atol=1e-7 * float(g_plain.abs().max()))


def test_se2_kl_loss_under_bfloat16_autocast_stays_close_and_exact_on_the_truth(config):
    """``loss_precision="bfloat16"``: the prediction's reconstruction runs in bfloat16 (close
    to the float32 loss), the targets' does not (``prepare`` gives the same rows)."""
    rng = np.random.default_rng()
    grid, sensor = config.grid_geometry, config.sensor_for("fov")
    basis = basis_for(grid, sensor)
    dim = vector_size("fov", basis.order, 2)
    mean = 0.01 * rng.standard_normal(dim)
    mean[0] = 1.0
    loss = reconstruction_kl_loss(basis, mean, 0.02, l1_weight=0.1, q_step=2)
    target = torch.tensor(rng.standard_normal((4, dim)), dtype=torch.float32)
    pred = target + 0.3 * torch.randn(4, dim)
    exact = loss(pred, target).item()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        low = loss(pred, target)
        rows = loss.prepare(target)
    assert low.dtype == torch.float32
    assert low.item() != exact  # the bfloat16 products did run
    assert low.item() == pytest.approx(exact, rel=0.02)
    torch.testing.assert_close(rows, loss.prepare(target), rtol=0, atol=0)
