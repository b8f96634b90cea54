"""The FOV map over every hypothesis (cells, outside points, no emitter) against a loop written
from its equations, and how the map providers and the filter hand it on."""

import math

import numpy as np
import pytest

from onboard.belief import HistogramFilter, OpenBelief, field_cells, outside_points
from onboard.geometry import Grid
from onboard.infomaps import ExactMaps, as_distribution
from onboard.infomaps.open_world import FovOpenWorldInformation, SectorSums
from onboard.mappers import OPEN_WORLD_MIN, ExactMapper, NetworkMapper
from onboard.sensors import FovSensor, Pose
from tests.conftest import random_belief

SENSORS = [FovSensor(), FovSensor(p_front=0.8, p_side=0.45, p_back=0.2, front_deg=50,
                                  back_deg=110)]  # fmt: skip


def h(p):
    return -sum(q * math.log(q) for q in (p, 1.0 - p) if q > 0)


def loop_map(grid, sensor, cells, out_n, out_e, outside, p_absent):
    """I(x, k) = h(sum_h m_h p_h + a / 2) - sum_h m_h h(p_h) - a ln 2, one term at a time."""
    cn, ce = grid.centres_ne_m
    hyps = [(cn[i, j], ce[i, j], cells[i, j]) for i in range(grid.n) for j in range(grid.n)]
    hyps += list(zip(out_n, out_e, outside, strict=True))
    info = np.empty((grid.n, grid.n, grid.headings))
    for i in range(grid.n):
        for j in range(grid.n):
            for k, heading in enumerate(grid.headings_deg):
                p1, cond = 0.5 * p_absent, math.log(2.0) * p_absent
                for tn, te, m in hyps:
                    same = math.hypot(tn - cn[i, j], te - ce[i, j]) < 1e-9
                    beta = math.degrees(math.atan2(te - ce[i, j], tn - cn[i, j]))
                    p = float(sensor.p_one(beta, heading, same))
                    p1 += m * p
                    cond += m * h(p)
                info[i, j, k] = h(p1) - cond
    return info


def random_open(rng, grid, points):
    """Cells, outside points beyond the field (random places) and masses summing to one with
    a random probability of no emitter."""
    side = rng.integers(4, size=points)
    along = rng.uniform(0, grid.size_m, points)
    beyond = rng.uniform(1.0, 60.0, points)
    north = np.choose(side, [-beyond, grid.size_m + beyond, along, along])
    east = np.choose(side, [along, along, -beyond, grid.size_m + beyond])
    p_absent = float(rng.uniform(0.0, 0.5))
    p_out = float(rng.uniform(0.0, 1.0 - p_absent))
    outside = rng.dirichlet(np.ones(points)) * p_out
    cells = random_belief(rng, grid.n, "dirichlet") * (1.0 - p_absent - p_out)
    return cells, north, east, outside, p_absent


@pytest.mark.parametrize("sensor", SENSORS, ids=["default", "asymmetric"])
@pytest.mark.parametrize("n", [5, 8])
def test_open_world_map_matches_loop(rng, sensor, n):
    grid = Grid(size_m=100.0, n=n, headings=12)
    for _ in range(2):
        cells, north, east, outside, p_absent = random_open(rng, grid, 23)
        got = FovOpenWorldInformation(grid, sensor, north, east)(cells, outside, p_absent)
        want = loop_map(grid, sensor, cells, north, east, outside, p_absent)
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)


def test_sector_sums_match_loop(rng):
    """Windows of bearings that wrap through north, of every half-width the sensors use."""
    grid = Grid(size_m=50.0, n=6, headings=10)
    north, east = rng.uniform(-80, 130, (2, 40))
    mass = rng.random(40)
    cn, ce = grid.centres_ne_m
    for half, turn in ((60.0, 0.0), (25.0, 180.0), (170.0, 35.0)):
        got = SectorSums(grid, north, east, half, turn)(mass)
        for i, j, k in np.ndindex(got.shape):
            beta = np.degrees(np.arctan2(east - ce[i, j], north - cn[i, j]))
            rel = np.abs((beta - grid.headings_deg[k] - turn + 180.0) % 360.0 - 180.0)
            assert got[i, j, k] == pytest.approx(mass[rel <= half].sum(), abs=1e-12)


@pytest.mark.parametrize("sensor", SENSORS, ids=["default", "asymmetric"])
def test_without_outside_or_absent_it_is_the_field_map(rng, sensor):
    grid = Grid(size_m=200.0, n=12, headings=36)
    on, oe, _ = outside_points(grid, 100.0)
    b = random_belief(rng, grid.n, "peaked")
    got = FovOpenWorldInformation(grid, sensor, on, oe)(b, np.zeros(on.size), 0.0)
    np.testing.assert_allclose(got, ExactMaps(grid, sensor).raw(b, "mutual"), atol=1e-12)


def _open_belief(rng, grid, p_absent, p_outside):
    on, oe, _ = outside_points(grid, grid.size_m / 2)
    outside = rng.dirichlet(np.ones(on.size)) * p_outside
    return OpenBelief(cells=random_belief(rng, grid.n, "dirichlet"),
                      p_field=1.0 - p_absent - p_outside, outside=outside, outside_north_m=on,
                      outside_east_m=oe, p_absent=p_absent)  # fmt: skip


def test_providers_map_every_hypothesis_while_they_hold_probability(rng):
    cfg_grid = Grid(size_m=200.0, n=28, headings=36)
    sensor = FovSensor()
    exact = ExactMapper(cfg_grid, sensor, "mutual")
    network = NetworkMapper(cfg_grid, sensor, "mutual")
    ob = _open_belief(rng, cfg_grid, 0.3, 0.2)
    world = FovOpenWorldInformation(cfg_grid, sensor, ob.outside_north_m, ob.outside_east_m)
    want = as_distribution(world(ob.cells * ob.p_field, ob.outside, ob.p_absent))
    np.testing.assert_allclose(exact.map(ob), want, atol=1e-15)
    np.testing.assert_allclose(network.map(ob), want, atol=1e-15)
    np.testing.assert_allclose(network.coefficients(ob), exact.basis.coefficients(want),
                               atol=1e-12)
    assert network.fallbacks == 0
    # Below OPEN_WORLD_MIN each gives its map of the cells, as for a plain array.
    tiny = _open_belief(rng, cfg_grid, OPEN_WORLD_MIN / 4, OPEN_WORLD_MIN / 4)
    np.testing.assert_array_equal(exact.map(tiny), exact.map(tiny.cells))
    np.testing.assert_array_equal(network.map(tiny), network.map(tiny.cells))
    assert field_cells(tiny) is tiny.cells


def test_map_of_every_hypothesis_differs_where_absent_is_in_doubt(rng):
    """With half the probability on no emitter the map values the poses whose readings an
    emitter would predict: it is not the field map rescaled."""
    grid = Grid(size_m=200.0, n=28, headings=36)
    exact = ExactMapper(grid, FovSensor(), "mutual")
    ob = _open_belief(rng, grid, 0.5, 0.0)
    assert np.abs(exact.map(ob) - exact.map(ob.cells)).max() > 0.1 * exact.map(ob.cells).max()


def test_filter_open_belief_is_its_probabilities():
    grid = Grid(size_m=200.0, n=28, headings=36)
    f = HistogramFilter(grid, FovSensor(), outside_prior=0.2, absent_prior=0.2,
                        outlier_weight=0.05, noise_levels=(1.0, 1.33), subdivision=3,
                        squares=True)  # fmt: skip
    rng = np.random.default_rng(5)
    for _ in range(20):
        f.update(int(rng.integers(2)), Pose(*rng.uniform(0, 200, 2), rng.uniform(0, 360)))
    ob = f.open_belief()
    np.testing.assert_array_equal(ob.cells, f.belief)
    assert ob.p_field + ob.outside.sum() + ob.p_absent == pytest.approx(1.0, abs=1e-12)
    assert ob.p_absent == f.p_absent and ob.outside.sum() == pytest.approx(f.p_outside)
    assert ob.outside_north_m.shape == ob.outside.shape
