import math

import numpy as np
import pytest
from scipy.special import jn_zeros, jv

from onboard.belief import HistogramFilter
from onboard.fourier import CosineBasis, Se2Basis, clip_renormalise, clipped_kl, kl_divergence
from onboard.geometry import Grid
from onboard.infomaps import ExactMaps
from onboard.sensors import FovSensor, Pose
from tests.conftest import random_belief


def r2_basis_loop(grid, K, xn, xe):
    L = grid.size_m
    out = np.zeros((K + 1, K + 1))
    for k1 in range(K + 1):
        for k2 in range(K + 1):
            e1 = 1.0 if k1 == 0 else 0.5
            e2 = 1.0 if k2 == 0 else 0.5
            hk = math.sqrt(L * L * e1 * e2)
            out[k1, k2] = math.cos(k1 * math.pi * xn / L) * math.cos(k2 * math.pi * xe / L) / hk
    return out


@pytest.mark.parametrize("n,K", [(9, 5), (28, 5), (12, 8)])
def test_r2_coefficients_and_reconstruction_match_loops(rng, n, K):
    grid = Grid(size_m=rng.uniform(50, 300), n=n)
    basis = CosineBasis(grid, K)
    phi = random_belief(rng, n, "dirichlet")
    c = grid.centres_m
    want = sum(phi[i, j] * r2_basis_loop(grid, K, c[i], c[j]) for i in range(n) for j in range(n))
    coef = basis.coefficients(phi)
    assert np.abs(coef - want).max() <= 1e-12 * np.abs(want).max()
    rec = basis.reconstruct(coef)
    for i in range(0, n, 3):
        for j in range(0, n, 2):
            v = grid.cell_m**2 * (coef * r2_basis_loop(grid, K, c[i], c[j])).sum()
            assert abs(rec[i, j] - v) <= 1e-12
    # The basis is orthonormal under the grid's midpoint rule: projecting a reconstruction
    # returns the same coefficients.
    assert np.allclose(basis.coefficients(rec), coef, atol=1e-14)


def test_r2_evaluate_gradient_and_ergodic_metric(rng):
    grid = Grid()
    basis = CosineBasis(grid, 5)
    pts = rng.uniform(0, 200, (7, 2))
    f, dfn, dfe = basis.evaluate(pts[:, 0], pts[:, 1], gradient=True)
    for t in range(7):
        assert np.allclose(f[t], r2_basis_loop(grid, 5, *pts[t]), atol=1e-15)
        eps = 1e-5
        num_n = (
            r2_basis_loop(grid, 5, pts[t, 0] + eps, pts[t, 1])
            - r2_basis_loop(grid, 5, pts[t, 0] - eps, pts[t, 1])
        ) / (2 * eps)
        assert np.allclose(dfn[t], num_n, atol=1e-9)
        num_e = (
            r2_basis_loop(grid, 5, pts[t, 0], pts[t, 1] + eps)
            - r2_basis_loop(grid, 5, pts[t, 0], pts[t, 1] - eps)
        ) / (2 * eps)
        assert np.allclose(dfe[t], num_e, atol=1e-9)
    ck = basis.trajectory_coefficients(pts[:, 0], pts[:, 1])
    phik = basis.coefficients(random_belief(rng, 28))
    want = sum(
        (1 + k1 * k1 + k2 * k2) ** -1.5 * (ck[k1, k2] - phik[k1, k2]) ** 2
        for k1 in range(6)
        for k2 in range(6)
    )
    assert abs(basis.ergodic_metric(ck, phik) - want) < 1e-15


def se2_function(basis, q, l, s, xn, xe, z):
    """F_{q,l,s} straight from the formula in onboard/fourier/se2.py."""
    L, R = basis.grid.size_m, basis.radius_m
    dn, de = xn - L / 2, xe - L / 2
    r, psi = math.hypot(dn, de), math.atan2(de, dn)
    j = jn_zeros(abs(l), s)[-1]
    h = math.sqrt(4 * math.pi**2 * R**2 / 2 * jv(abs(l) + 1, j) ** 2)
    return complex(np.exp(1j * (q * z + l * psi)) * jv(abs(l), j * r / R) / h)


def test_se2_coefficients_and_reconstruction_match_loops(rng):
    grid = Grid(size_m=120.0, n=6, headings=8)
    K = 3
    basis = Se2Basis(grid, K)
    phi = rng.dirichlet(np.ones(6 * 6 * 8)).reshape(6, 6, 8)
    coef = basis.coefficients(phi)
    c, hd = grid.centres_m, np.radians(grid.headings_deg)
    states = [(i, j, k) for i in range(6) for j in range(6) for k in range(8)]
    for q in range(-K, K + 1):
        for l in range(-K, K + 1):
            for s in range(1, K + 1):
                want = sum(
                    phi[i, j, k] * np.conj(se2_function(basis, q, l, s, c[i], c[j], hd[k]))
                    for i, j, k in states
                )
                assert abs(coef[q + K, l + K, s - 1] - want) < 1e-12
    rec = basis.reconstruct(coef)
    vol = grid.cell_m**2 * 2 * math.pi / 8
    for i, j, k in states[::7]:
        want = vol * sum(
            coef[q + K, l + K, s - 1] * se2_function(basis, q, l, s, c[i], c[j], hd[k])
            for q in range(-K, K + 1)
            for l in range(-K, K + 1)
            for s in range(1, K + 1)
        )
        assert abs(want.imag) < 1e-12
        assert abs(rec[i, j, k] - want.real) < 1e-12


def test_se2_basis_is_orthonormal_on_the_disc():
    grid = Grid()
    basis = Se2Basis(grid, 6)
    # Polar Gauss-Legendre x uniform quadrature over the disc of radius R around the centre.
    nr, na = 80, 64
    x, w = np.polynomial.legendre.leggauss(nr)
    r = (x + 1) / 2 * basis.radius_m
    wr = w / 2 * basis.radius_m * r
    a = np.arange(na) * 2 * math.pi / na
    rr, aa = np.meshgrid(r, a, indexing="ij")
    north = grid.size_m / 2 + rr * np.cos(aa)
    east = grid.size_m / 2 + rr * np.sin(aa)
    pos = basis.position_factors(north.ravel(), east.ravel())
    weights = (wr[:, None] * np.full(na, 2 * math.pi / na)).ravel()
    gram = (pos.conj().T * weights) @ pos * 2 * math.pi  # the heading factor integrates to 2 pi
    assert np.abs(gram - np.eye(gram.shape[0])).max() < 1e-9


def _fov_maps(rng, count):
    grid = Grid()
    sensor = FovSensor()
    maps = ExactMaps(grid, sensor)
    out = []
    for _ in range(count):
        f = HistogramFilter(grid, sensor)
        target = rng.uniform(0, 200, 2)
        x = rng.uniform(0, 200, 2)
        for _ in range(rng.integers(1, 20)):
            x = np.clip(x + rng.normal(0, 5, 2), 0, 200)
            pose = Pose(*x, rng.uniform(0, 360))
            f.update(sensor.sample(pose, target, rng), pose)
        out.append(maps.distribution(f.belief, "mutual"))
    return grid, out


def test_se2_reconstruction_is_real_symmetric_and_improves_with_order(rng):
    grid, phis = _fov_maps(rng, 4)
    previous = np.inf
    for K in (3, 7, 11, 17):
        basis = Se2Basis(grid, K)
        errs = []
        for phi in phis:
            coef = basis.coefficients(phi)
            Kq = K
            assert np.allclose(coef[::-1, ::-1], np.conj(coef), atol=1e-15)
            assert abs(coef[Kq, Kq, :].imag).max() < 1e-15
            rec = basis.reconstruct(coef)
            assert rec.dtype == np.float64
            errs.append(np.linalg.norm(rec - phi) / np.linalg.norm(phi))
        assert np.mean(errs) < previous
        previous = np.mean(errs)
    assert previous < 0.2


def test_se2_trajectory_coefficients_and_ergodic_metric(rng):
    grid = Grid(size_m=120.0, n=6, headings=8)
    basis = Se2Basis(grid, 3)
    pts = rng.uniform(0, 120, (5, 2))
    yaw = rng.uniform(0, 2 * math.pi, 5)
    ck = basis.trajectory_coefficients(pts[:, 0], pts[:, 1], yaw)
    K = 3
    for q, l, s in [(0, 0, 1), (2, -1, 3), (-3, 3, 2)]:
        want = np.mean([np.conj(se2_function(basis, q, l, s, *pts[t], yaw[t])) for t in range(5)])
        assert abs(ck[q + K, l + K, s - 1] - want) < 1e-12
    phik = basis.coefficients(rng.dirichlet(np.ones(288)).reshape(6, 6, 8))
    want = sum(
        (1 + q * q + l * l + s * s) ** -2.0
        * abs(ck[q + K, l + K, s - 1] - phik[q + K, l + K, s - 1]) ** 2
        for q in range(-K, K + 1)
        for l in range(-K, K + 1)
        for s in range(1, K + 1)
    )
    assert abs(basis.ergodic_metric(ck, phik) - want) < 1e-12


def test_clipped_kl():
    p = np.array([0.5, 0.5, 0.0])
    assert kl_divergence(p, p) == 0.0
    assert kl_divergence(p, np.array([0.25, 0.75, 0.0])) == pytest.approx(
        0.5 * math.log(2) + 0.5 * math.log(0.5 / 0.75)
    )
    q = clip_renormalise(np.array([1.0, -0.3, 0.5]))
    assert q.min() > 0 and abs(q.sum() - 1) < 1e-15
    assert np.isfinite(clipped_kl(p, np.array([1.0, -0.5, 1.0])))
    with pytest.raises(ValueError):
        kl_divergence(p, np.ones(4))
