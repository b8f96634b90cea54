"""Ergodic objectives and rollout: vectorised values and gradients against loops and finite
differences, built straight from the equations (docs/conventions.md §5)."""

import numpy as np
import pytest
from scipy.special import jv

from onboard.fourier import CosineBasis, Se2Basis
from onboard.geometry import Grid
from onboard.planning.ergodic import barrier, rollout, rollout_gradient
from onboard.planning.objectives import R2Objective, RadialTable, Se2Objective

GRID = Grid(size_m=200.0, n=12, headings=36)


@pytest.fixture(scope="module")
def se2():
    basis = Se2Basis(GRID, order=6)
    return basis, RadialTable(basis)


def random_coefficients(rng, basis):
    """Coefficients of a random map over the basis's states (a distribution)."""
    if isinstance(basis, CosineBasis):
        phi = rng.dirichlet(np.ones(GRID.n**2)).reshape(GRID.n, GRID.n)
    else:
        phi = rng.dirichlet(np.ones(GRID.n**2 * GRID.headings)).reshape(GRID.n, GRID.n, -1)
    return basis.coefficients(phi)


def random_states(rng, T, dims):
    x = rng.uniform(0.0, GRID.size_m, (T, dims))
    if dims == 3:
        x[:, 2] = rng.uniform(-np.pi, 3 * np.pi, T)
    return x


def finite_difference(f, x, h=1e-5):
    g = np.zeros_like(x)
    for idx in np.ndindex(x.shape):
        a, b = x.copy(), x.copy()
        a[idx] += h
        b[idx] -= h
        g[idx] = (f(a) - f(b)) / (2 * h)
    return g


def test_radial_table_matches_scipy_bessel(se2, rng):
    """Tabulated P_ls against e^{il psi} J_|l|(j_ls r / R) / h_ls from scipy, value and gradient."""
    basis, table = se2
    north, east = rng.uniform(0, GRID.size_m, 20), rng.uniform(0, GRID.size_m, 20)
    p, dpn, dpe = table.position_factors(north, east, gradient=True)
    exact = basis.position_factors(north, east)
    assert np.abs(p - exact).max() < 1e-5 * np.abs(exact).max()
    h = 1e-4
    fd_n = (basis.position_factors(north + h, east) - basis.position_factors(north - h, east)) / (
        2 * h
    )
    fd_e = (basis.position_factors(north, east + h) - basis.position_factors(north, east - h)) / (
        2 * h
    )
    assert np.abs(dpn - fd_n).max() < 1e-4 * np.abs(fd_n).max()
    assert np.abs(dpe - fd_e).max() < 1e-4 * np.abs(fd_e).max()


def test_radial_table_at_the_centre(se2):
    """r = 0 (the field centre) is a valid state: finite gradient, J_0 only."""
    basis, table = se2
    c = GRID.size_m / 2
    p, dpn, dpe = table.position_factors(np.array([c]), np.array([c]), gradient=True)
    assert np.all(np.isfinite(dpn)) and np.all(np.isfinite(dpe))
    expected = jv(np.abs(basis.l_values)[:, None], 0.0) / basis.h
    assert np.allclose(p.reshape(expected.shape), expected, atol=1e-12)


@pytest.mark.parametrize("info_weight", [0.0, 0.7], ids=["ergodic", "ergodic+info"])
def test_r2_objective_against_loops_and_fd(rng, info_weight):
    basis = CosineBasis(GRID, order=5)
    phi = random_coefficients(rng, basis)
    obj = R2Objective(basis, phi, info_weight)
    past, w = random_states(rng, 6, 2), rng.random(6)
    obj.set_past(past, w)
    x = random_states(rng, 9, 2)
    # c_k = (sum_past w F_k + sum_t F_k) / (sum w + T), from the definition of F_k.
    K, L = basis.order, GRID.size_m
    c = np.zeros((K + 1, K + 1))
    e_k = lambda k: 1.0 if k == 0 else 0.5  # noqa: E731
    for k1 in range(K + 1):
        for k2 in range(K + 1):
            h = np.sqrt(L**2 * e_k(k1) * e_k(k2))

            def f(n, e, k1=k1, k2=k2, h=h):
                return np.cos(k1 * np.pi * n / L) * np.cos(k2 * np.pi * e / L) / h

            c[k1, k2] = np.sum(w * f(past[:, 0], past[:, 1])) + np.sum(f(x[:, 0], x[:, 1]))
    c /= w.sum() + len(x)
    erg = np.sum(basis.weights * (c - phi) ** 2)
    recon = np.array([L**2 * np.sum(phi * basis.evaluate([n], [e])[0]) for n, e in x])
    expected = erg / np.sum(basis.weights * phi**2) - info_weight * recon.mean()
    j, g = obj.value_grad(x)
    assert j == pytest.approx(expected, rel=1e-10)
    assert obj.value(x) == pytest.approx(expected, rel=1e-10)
    fd = finite_difference(obj.value, x)
    assert np.abs(g - fd).max() < 1e-6 * np.abs(fd).max()


@pytest.mark.parametrize("info_weight", [0.0, 0.7], ids=["ergodic", "ergodic+info"])
def test_se2_objective_against_full_spectrum_and_fd(se2, rng, info_weight):
    """Half spectrum (q >= 0, doubled) equals the full-spectrum metric of Se2Basis."""
    basis, table = se2
    phi = random_coefficients(rng, basis)
    obj = Se2Objective(table, phi, info_weight)
    past, w = random_states(rng, 5, 3), rng.random(5)
    obj.set_past(past, w)
    x = random_states(rng, 8, 3)
    conj_f = lambda s: np.conj(basis.evaluate(s[:, 0], s[:, 1], s[:, 2]))  # noqa: E731
    c = (np.tensordot(w, conj_f(past), axes=1) + conj_f(x).sum(axis=0)) / (w.sum() + len(x))
    erg = basis.ergodic_metric(c, phi)
    scale = basis.ergodic_metric(np.zeros_like(phi), phi)
    # Reconstruction at a state: (L^2 2 pi) sum over the full spectrum of phi_k F_k, real.
    recon = (
        GRID.size_m**2
        * 2
        * np.pi
        * np.einsum(
            "k,tk->t", phi.ravel(), basis.evaluate(x[:, 0], x[:, 1], x[:, 2]).reshape(len(x), -1)
        )
    )
    assert np.abs(recon.imag).max() < 1e-8 * np.abs(recon.real).max()
    expected = erg / scale - info_weight * recon.real.mean()
    j, g = obj.value_grad(x)
    assert j == pytest.approx(expected, rel=1e-6)
    fd = finite_difference(obj.value, x)
    assert np.abs(g - fd).max() < 1e-6 * np.abs(fd).max()


def test_info_ratio_is_the_reconstruction(se2, rng):
    """The info term is the map's reconstruction over its uniform level, at cell centres."""
    basis, table = se2
    phi_map = rng.dirichlet(np.ones(GRID.n**2 * GRID.headings)).reshape(GRID.n, GRID.n, -1)
    obj = Se2Objective(table, basis.coefficients(phi_map))
    recon = basis.reconstruct(basis.coefficients(phi_map))
    north, east = GRID.centres_ne_m
    i, j, k = 3, 8, 11
    state = np.array([[north[i, j], east[i, j], np.radians(GRID.headings_deg[k])]])
    assert obj.info_ratio(state)[0] == pytest.approx(
        recon[i, j, k] * GRID.n**2 * GRID.headings, rel=1e-5
    )


def test_rollout_and_its_gradient(rng):
    x0, theta0, step = np.array([50.0, 60.0]), 0.3, 5.0
    turns = rng.uniform(-0.8, 0.8, 7)
    pos = rollout(x0, theta0, turns, step)
    # Loop: heading accumulates the turns, each step is `step` metres long.
    p, th = x0.copy(), theta0
    for t in range(7):
        th += turns[t]
        p = p + step * np.array([np.cos(th), np.sin(th)])
        assert np.allclose(pos[t], p)
    w = rng.normal(size=(7, 2))
    g = rollout_gradient(theta0, turns, step, w)
    fd = finite_difference(lambda u: float((rollout(x0, theta0, u, step) * w).sum()), turns)
    assert np.allclose(g, fd, atol=1e-6)


def test_barrier_gradient(rng):
    x = rng.uniform(-20, 220, (10, 2))
    value, g = barrier(x, 2.0, 198.0, 5.0)
    fd = finite_difference(lambda y: barrier(y, 2.0, 198.0, 5.0)[0], x)
    assert np.allclose(g, fd, atol=1e-5)
    assert barrier(np.full((3, 2), 100.0), 2.0, 198.0, 5.0)[0] == 0.0
