import math

import numpy as np
import pytest

from onboard.geometry import Grid
from onboard.infomaps import ExactMaps, as_distribution, reference
from onboard.infomaps.correlate import OffsetCorrelator
from onboard.sensors import BearingSensor, FovSensor, RssiSensor
from tests.conftest import random_belief

KINDS = ["dirichlet", "peaked", "sparse"]


def assert_close(fast, ref, rtol=1e-9):
    scale = np.abs(ref).max()
    assert fast.shape == ref.shape
    assert np.abs(fast - ref).max() <= rtol * scale, np.abs(fast - ref).max() / scale


@pytest.mark.parametrize("n", [5, 8])
def test_correlator_matches_loop(rng, n):
    kernels = rng.normal(size=(3, 2 * n - 1, 2 * n - 1))
    b = rng.random((n, n))
    out = OffsetCorrelator(kernels)(b)
    for c in range(3):
        for i in range(n):
            for j in range(n):
                want = sum(
                    b[a, bb] * kernels[c, a - i + n - 1, bb - j + n - 1]
                    for a in range(n)
                    for bb in range(n)
                )
                assert abs(out[c, i, j] - want) <= 1e-12 * np.abs(kernels).sum()


@pytest.mark.parametrize("kind", KINDS)
def test_bearing_mi_scalar_loop_n9(rng, kind):
    grid = Grid(size_m=90.0, n=9)
    sensor = BearingSensor(sigma_deg=rng.uniform(4.0, 25.0))
    b = random_belief(rng, 9, kind)
    assert_close(
        ExactMaps(grid, sensor).raw(b, "mutual"), reference.bearing_mi(b, grid, sensor, True)
    )


@pytest.mark.parametrize("n", [9, 21, 28, 10])
@pytest.mark.parametrize("kind", KINDS)
def test_bearing_mi(rng, n, kind):
    grid = Grid(n=n)
    sensor = BearingSensor()
    b = random_belief(rng, n, kind)
    assert_close(ExactMaps(grid, sensor).raw(b, "mutual"), reference.bearing_mi(b, grid, sensor))


@pytest.mark.parametrize("n", [9, 21, 12])
@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize(
    "sensor",
    [FovSensor(), FovSensor(p_front=0.8, p_side=0.45, p_back=0.2, front_deg=50, back_deg=110)],
    ids=["default", "asymmetric"],
)
def test_fov_mi(rng, n, kind, sensor):
    grid = Grid(n=n)
    b = random_belief(rng, n, kind)
    assert_close(ExactMaps(grid, sensor).raw(b, "mutual"), reference.fov_mi(b, grid, sensor))


@pytest.mark.parametrize("n", [9, 14])
@pytest.mark.parametrize("kind", KINDS)
def test_bearing_fisher(rng, n, kind):
    grid = Grid(size_m=rng.uniform(50, 400), n=n)
    sensor = BearingSensor(sigma_deg=rng.uniform(5, 20))
    b = random_belief(rng, n, kind)
    assert_close(
        ExactMaps(grid, sensor).raw(b, "fisher"), reference.bearing_fisher(b, grid, sensor)
    )


def test_fov_map_is_not_a_bearing_map_at_one_heading(rng):
    grid = Grid(n=12)
    b = random_belief(rng, 12, "peaked")
    fov = ExactMaps(grid, FovSensor()).raw(b, "mutual")
    assert fov.shape == (12, 12, 36)
    # Heading matters: the map varies along the heading axis.
    assert np.ptp(fov, axis=-1).max() > 0.05


def test_fisher_rejected_for_fov():
    with pytest.raises(ValueError, match="Fisher"):
        ExactMaps(Grid(n=8), FovSensor()).raw(np.full((8, 8), 1 / 64), "fisher")


def test_distribution_sums_to_one_and_degenerate_is_uniform():
    grid = Grid(n=8)
    maps = ExactMaps(grid, BearingSensor())
    point = np.zeros((8, 8))
    point[3, 4] = 1.0
    # A belief on one cell: every bearing reading is predictable, MI is (numerically) zero.
    raw = maps.raw(point, "mutual")
    assert np.abs(raw).max() < 1e-12
    d = as_distribution(np.zeros((8, 8)))
    assert np.allclose(d, 1 / 64)
    flat = maps.distribution(np.full((8, 8), 1 / 64), "mutual")
    assert abs(flat.sum() - 1) < 1e-12 and flat.min() >= 0


# -- concentrated beliefs: the maps are of order eps; checked in 50-digit arithmetic ------------


def _concentrated(rng, n, eps):
    """All but ``eps`` of the mass on one cell, the rest spread over ten orders of magnitude."""
    b = 10.0 ** rng.uniform(-10.0, 0.0, size=(n, n))
    peak = (int(rng.integers(n)), int(rng.integers(n)))
    b[peak] = 0.0
    b *= eps / b.sum()
    b[peak] = 1.0 - eps
    return b


def _mp_reference(belief, kernels_of_offset, combine):
    """``combine(sums)`` at every sensor cell, ``sums[c] = sum_t b(t) K_c(t - x)`` in mpmath."""
    import mpmath

    n = belief.shape[0]
    out = np.zeros((n, n))
    b = [[mpmath.mpf(float(belief[a, c])) for c in range(n)] for a in range(n)]
    # The belief sums to one: its peak is one minus the rest (1 - 1e-25 is 1.0 in doubles).
    pa, pc = np.unravel_index(int(np.argmax(belief)), belief.shape)
    b[pa][pc] = 0
    b[pa][pc] = 1 - sum(sum(row) for row in b)
    for i in range(n):
        for j in range(n):
            sums = None
            for a in range(n):
                for c in range(n):
                    k = kernels_of_offset(a - i, c - j)
                    term = [b[a][c] * v for v in k]
                    sums = term if sums is None else [
                        s + t for s, t in zip(sums, term, strict=True)]
            out[i, j] = float(combine(sums))
    return out


def _mp_entropy(probs):
    import mpmath

    return -sum(mpmath.mpf(float(p)) * mpmath.log(mpmath.mpf(float(p))) for p in probs if p > 0)


@pytest.mark.parametrize("eps", [1e-9, 1e-25])
def test_concentrated_beliefs_match_high_precision(rng, eps):
    """With ``1 - eps`` of the mass on one cell the maps are of order ``eps``; they must match a
    50-digit evaluation of the formulas of docs/conventions.md §4, where the textbook
    double-precision evaluation (``H(z) - H(z | t)``, ``a c - b^2``) is round-off."""
    import mpmath

    mpmath.mp.dps = 50
    n = 7
    grid = Grid(size_m=70.0, n=n)
    b = _concentrated(rng, n, eps)
    bearing = BearingSensor(sigma_deg=rng.uniform(6.0, 20.0))
    fast = ExactMaps(grid, bearing)

    kernels = bearing.offset_kernels(grid)
    ent = [[_mp_entropy(kernels[:, o1, o2]) for o2 in range(2 * n - 1)]
           for o1 in range(2 * n - 1)]

    def mi_kernels(o1, o2):
        return [mpmath.mpf(float(v)) for v in kernels[:, o1 + n - 1, o2 + n - 1]] + [
            ent[o1 + n - 1][o2 + n - 1]]

    def mi(sums):
        return -sum(p * mpmath.log(p) for p in sums[:-1] if p > 0) - sums[-1]

    want = _mp_reference(b, mi_kernels, mi)
    assert want.max() > 0
    assert_close(fast.raw(b, "mutual"), want, rtol=1e-7)
    naive = reference.bearing_mi(b, grid, bearing)
    if eps < 1e-12:  # what the textbook evaluation gives: not the map
        assert np.abs(naive - want).max() > 10 * np.abs(want).max()

    def fisher_kernels(o1, o2):
        """``g g^T / sigma^2`` in mpmath (exactly rank one: rounded to doubles, the peak's own
        determinant would be about 1e-17 of its entries, far above an order-eps map)."""
        dn, de = mpmath.mpf(o1 * grid.cell_m), mpmath.mpf(o2 * grid.cell_m)
        r2 = dn**2 + de**2
        if r2 == 0:
            return [mpmath.mpf(0)] * 3
        w = 1 / (r2**2 * mpmath.mpf(bearing.sigma_rad) ** 2)
        return [de * de * w, -de * dn * w, dn * dn * w]

    want = _mp_reference(b, fisher_kernels, lambda s: s[0] * s[2] - s[1] * s[1])
    assert_close(fast.raw(b, "fisher"), want, rtol=1e-7)
    assert_close(as_distribution(fast.raw(b, "fisher")), as_distribution(want), rtol=1e-7)

    for fov in (FovSensor(), FovSensor(p_front=0.8, p_side=0.45, p_back=0.2, front_deg=50,
                                       back_deg=110)):
        front, back = fov.sector_kernels(grid)
        p1 = fov.p_side + (fov.p_front - fov.p_side) * front + (fov.p_back - fov.p_side) * back
        fast_fov = ExactMaps(grid, fov).raw(b, "mutual")
        for k in range(0, grid.headings, 7):

            def fov_kernels(o1, o2, k=k, p1=p1):
                p = mpmath.mpf(float(p1[k, o1 + n - 1, o2 + n - 1]))
                return [p, 1 - p, -p * mpmath.log(p) - (1 - p) * mpmath.log(1 - p)]

            def fov_mi(sums):
                return -sum(q * mpmath.log(q) for q in sums[:2] if q > 0) - sums[2]

            assert_close(fast_fov[..., k], _mp_reference(b, fov_kernels, fov_mi), rtol=1e-7)


# -- RSSI: the received strength, its transmit power marginalised over the prior ----------------

RSSI_SENSORS = {
    "default": lambda rng: RssiSensor(),
    "random": lambda rng: RssiSensor(sigma_db=float(rng.uniform(2.0, 9.0)),
                                     path_loss_exponent=float(rng.uniform(1.6, 3.5)),
                                     d_min_m=float(rng.uniform(0.5, 5.0)),
                                     p0_levels=int(rng.integers(2, 9)),
                                     bins=int(rng.integers(8, 40))),
    "known-power": lambda rng: RssiSensor(p0_dbm=float(rng.uniform(-60.0, -10.0))),
}


@pytest.mark.parametrize("n", [5, 7, 10])
@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("name", sorted(RSSI_SENSORS))
def test_rssi_mi(rng, n, kind, name):
    grid = Grid(size_m=float(rng.uniform(20.0, 400.0)), n=n)
    sensor = RSSI_SENSORS[name](rng)
    b = random_belief(rng, n, kind)
    want = reference.rssi_mi(b, grid, sensor)
    assert want.min() > 0
    assert_close(ExactMaps(grid, sensor).raw(b, "mutual"), want, rtol=1e-10)


def test_rssi_kernels_are_the_scalar_outcomes(rng):
    """The offset kernels against ``reference.rssi_outcome``, every offset of a small grid."""
    grid = Grid(size_m=90.0, n=6)
    sensor = RSSI_SENSORS["random"](rng)
    kernels = sensor.offset_kernels(grid)
    di, dj = grid.offsets_cells
    for a in range(2 * grid.n - 1):
        for c in range(2 * grid.n - 1):
            d = grid.cell_m * math.hypot(di[a, c], dj[a, c])
            want = reference.rssi_outcome(sensor, d)
            assert np.allclose(kernels[:, a, c], want, rtol=1e-12, atol=1e-300)


@pytest.mark.parametrize("eps", [1e-9, 1e-25])
def test_rssi_concentrated_beliefs_match_high_precision(rng, eps):
    """As for the other maps: with ``1 - eps`` of the mass on one cell the map is of order
    ``eps`` and must match a 50-digit evaluation of ``H(Z | s) - sum_x b(x) H(Z | x, s)``."""
    import mpmath

    mpmath.mp.dps = 50
    n = 7
    grid = Grid(size_m=70.0, n=n)
    b = _concentrated(rng, n, eps)
    sensor = RssiSensor(sigma_db=float(rng.uniform(3.0, 6.0)))
    kernels = sensor.offset_kernels(grid)
    # Each kernel row rounded to doubles sums to one only to 1e-16; in 50 digits it must
    # sum to one exactly, or an order-eps map would drown in it.
    rows = {}
    for o1 in range(2 * n - 1):
        for o2 in range(2 * n - 1):
            p = [mpmath.mpf(float(v)) for v in kernels[:, o1, o2]]
            total = sum(p)
            p = [v / total for v in p]
            rows[o1, o2] = p + [-sum(v * mpmath.log(v) for v in p if v > 0)]

    def mi(sums):
        return -sum(p * mpmath.log(p) for p in sums[:-1] if p > 0) - sums[-1]

    want = _mp_reference(b, lambda o1, o2: rows[o1 + n - 1, o2 + n - 1], mi)
    assert want.max() > 0
    assert_close(ExactMaps(grid, sensor).raw(b, "mutual"), want, rtol=1e-7)
    if eps < 1e-12:  # the textbook evaluation gives round-off (or zero), not the map
        naive = reference.rssi_mi(b, grid, sensor)
        assert np.abs(naive - want).max() > 0.5 * np.abs(want).max()


def test_fisher_rejected_for_rssi():
    with pytest.raises(ValueError, match="Fisher"):
        ExactMaps(Grid(n=8), RssiSensor()).raw(np.full((8, 8), 1 / 64), "fisher")


def test_rssi_map_favours_the_near_field_of_the_belief(rng):
    """Path loss changes fastest close to the emitter: a reading from beside a compact belief
    tells its cells apart better than one from across the field."""
    grid = Grid(n=14)
    i, j = np.meshgrid(np.arange(14), np.arange(14), indexing="ij")
    b = np.exp(-((i - 4.0) ** 2 + (j - 9.0) ** 2) / (2 * 1.5**2))
    info = ExactMaps(grid, RssiSensor()).raw(b / b.sum(), "mutual")
    assert info[4, 9] > info[13, 0] * 2
