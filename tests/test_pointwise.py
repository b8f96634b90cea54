"""Mutual information at off-grid poses (the greedy planner's objective) against loops written
from the definition, against the exact map at cell centres, and, for beliefs concentrated on one
cell, against 50-digit arithmetic."""

import math

import numpy as np
import pytest

from onboard.geometry import Grid, bearing_deg
from onboard.infomaps import ExactMaps, reference
from onboard.infomaps.pointwise import mutual_information_at
from onboard.sensors import COLOCATED_M, BearingSensor, FovSensor, Pose, RssiSensor
from tests.conftest import random_belief

SENSORS = {
    "bearing": lambda: BearingSensor(sigma_deg=12.0),
    "fov": lambda: FovSensor(),
    "fov-asymmetric": lambda: FovSensor(p_front=0.8, p_side=0.45, p_back=0.2, front_deg=50,
                                        back_deg=110),
    "rssi": lambda: RssiSensor(sigma_db=5.0, p0_levels=6),
}


def _outcome_probs(sensor, pose: Pose, north: float, east: float) -> list[float]:
    """``P(z | t, x)`` of one target cell centre, from docs/conventions.md §2 one cell at a time."""
    colocated = math.hypot(north - pose.north_m, east - pose.east_m) < COLOCATED_M
    if sensor.modality == "rssi":
        return reference.rssi_outcome(sensor, math.hypot(north - pose.north_m,
                                                         east - pose.east_m))
    if sensor.modality == "bearing":
        if colocated:
            return [1.0 / sensor.bins] * sensor.bins
        beta = float(bearing_deg(pose.north_m, pose.east_m, north, east))
        return list(sensor.bin_probabilities(beta))
    p1 = float(sensor.p_one(float(bearing_deg(pose.north_m, pose.east_m, north, east)),
                            pose.yaw_deg, colocated))
    return [1.0 - p1, p1]


def _loop_mi(belief, pose, grid, sensor, number=float, log=math.log) -> float:
    """``H(z) - sum_t b(t) H(z | t)``, every sum a loop; ``number``/``log`` pick the arithmetic."""
    north, east = grid.centres_ne_m
    n = grid.n
    mass = [[number(float(belief[i, j])) for j in range(n)] for i in range(n)]
    # The belief sums to one: its peak is one minus the rest (in doubles a peak of 1 - 1e-25
    # is stored as 1.0).
    pi, pj = np.unravel_index(int(np.argmax(belief)), belief.shape)
    mass[pi][pj] = 0
    mass[pi][pj] = 1 - sum(sum(row) for row in mass)
    p_z = None
    h_cond = number(0)
    for i in range(n):
        for j in range(n):
            b = mass[i][j]
            lik = [number(v) for v in _outcome_probs(sensor, pose, north[i, j], east[i, j])]
            # Summing to one in this arithmetic: doubles do to 1e-16, which an MI of order
            # eps far below that could not survive.
            total = sum(lik)
            lik = [v / total for v in lik]
            p_z = [b * v for v in lik] if p_z is None else [
                s + b * v for s, v in zip(p_z, lik, strict=True)]
            h_cond += b * -sum(v * log(v) for v in lik if v > 0)
    return -sum(v * log(v) for v in p_z if v > 0) - h_cond


def _random_poses(rng, grid, count):
    poses = [Pose(float(rng.uniform(0, grid.size_m)), float(rng.uniform(0, grid.size_m)),
                  float(rng.uniform(0, 360))) for _ in range(count)]
    north, east = grid.centres_ne_m
    poses.append(Pose(float(north[2, 3]), float(east[2, 3]), 30.0))  # co-located with a cell
    return poses


@pytest.mark.parametrize("name", sorted(SENSORS))
@pytest.mark.parametrize("kind", ["dirichlet", "peaked", "sparse"])
def test_matches_loop(rng, name, kind):
    grid = Grid(size_m=60.0, n=6)
    sensor = SENSORS[name]()
    belief = random_belief(rng, grid.n, kind)
    poses = _random_poses(rng, grid, 5)
    got = mutual_information_at(belief, poses, grid, sensor)
    want = np.array([_loop_mi(belief, p, grid, sensor) for p in poses])
    assert got.shape == (len(poses),)
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("name", sorted(SENSORS))
def test_matches_exact_map_at_cell_centres(rng, name):
    grid = Grid(size_m=80.0, n=8)
    sensor = SENSORS[name]()
    belief = random_belief(rng, grid.n, "peaked")
    exact = ExactMaps(grid, sensor).raw(belief, "mutual")
    north, east = grid.centres_ne_m
    cells = [tuple(rng.integers(grid.n, size=2)) for _ in range(6)]
    if sensor.modality in ("bearing", "rssi"):
        poses = [Pose(float(north[c]), float(east[c]), 0.0) for c in cells]
        want = np.array([exact[c] for c in cells])
    else:
        ks = rng.integers(grid.headings, size=len(cells))
        poses = [Pose(float(north[c]), float(east[c]), float(grid.headings_deg[k]))
                 for c, k in zip(cells, ks, strict=True)]
        want = np.array([exact[c][k] for c, k in zip(cells, ks, strict=True)])
    np.testing.assert_allclose(mutual_information_at(belief, poses, grid, sensor), want,
                               rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("eps", [1e-9, 1e-25])
@pytest.mark.parametrize("name", sorted(SENSORS))
def test_concentrated_beliefs_match_high_precision(rng, name, eps):
    """All but ``eps`` of the mass on one cell: the MI is of order ``eps`` and must keep its
    relative precision, where ``H(z) - H(z | t)`` in doubles is round-off (and the greedy
    planner's choice would be noise)."""
    import mpmath

    mpmath.mp.dps = 50
    grid = Grid(size_m=50.0, n=5)
    sensor = SENSORS[name]()
    b = 10.0 ** rng.uniform(-10.0, 0.0, size=(grid.n, grid.n))
    peak = (int(rng.integers(grid.n)), int(rng.integers(grid.n)))
    b[peak] = 0.0
    b *= eps / b.sum()
    b[peak] = 1.0 - eps
    poses = _random_poses(rng, grid, 4)
    got = mutual_information_at(b, poses, grid, sensor)
    want = np.array([float(_loop_mi(b, p, grid, sensor, mpmath.mpf, mpmath.log))
                     for p in poses])
    assert want.max() > 0
    np.testing.assert_allclose(got, want, rtol=1e-7)
    if eps < 1e-12:  # the double-precision loop loses the MI (zero or noise)
        naive = np.array([_loop_mi(b, p, grid, sensor) for p in poses])
        assert np.abs(naive - want).max() > 0.5 * np.abs(want).max()
