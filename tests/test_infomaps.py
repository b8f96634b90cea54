import numpy as np
import pytest

from onboard.geometry import Grid
from onboard.infomaps import ExactMaps, as_distribution, reference
from onboard.infomaps.correlate import OffsetCorrelator
from onboard.sensors import BearingSensor, FovSensor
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
