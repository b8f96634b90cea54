"""Moving the belief between windows: the sparse transfer against a loop over every pair of
squares, and the filter's totals kept."""

import math

import numpy as np
import pytest

from onboard.belief import HistogramFilter
from onboard.geometry import Grid
from onboard.sensors import BearingSensor, FovSensor, Pose, RssiSensor
from onboard.window import Window, WindowedFilter, Zoom, square_transfer


def brute_transfer(old, new):
    """``T[j, i]`` straight from the definition: overlap area over old area, and the uncovered
    part to the new square whose centre is nearest (first of equals)."""
    on, oe, os_ = old
    nn, ne, ns = new
    t = np.zeros((len(nn), len(on)))
    for i in range(len(on)):
        for j in range(len(nn)):
            dn = min(on[i] + os_[i] / 2, nn[j] + ns[j] / 2) - max(on[i] - os_[i] / 2,
                                                                  nn[j] - ns[j] / 2)
            de = min(oe[i] + os_[i] / 2, ne[j] + ns[j] / 2) - max(oe[i] - os_[i] / 2,
                                                                  ne[j] - ns[j] / 2)
            if dn > 0 and de > 0:
                t[j, i] = dn * de / os_[i] ** 2
        dist = [math.hypot(on[i] - nn[j], oe[i] - ne[j]) for j in range(len(nn))]
        t[int(np.argmin(dist)), i] += max(0.0, 1.0 - t[:, i].sum())
    return t


def filter_squares(f, corner=(0.0, 0.0)):
    return (f.points_north_m + corner[0], f.points_east_m + corner[1], f.point_size_m)


@pytest.mark.parametrize("case", range(4))
def test_transfer_matches_the_pairwise_loop(case):
    rng = np.random.default_rng()
    seed = int(rng.integers(2**31))
    rng = np.random.default_rng(seed)
    size = rng.uniform(50, 400)
    old = HistogramFilter(Grid(size_m=size, n=int(rng.integers(3, 7))), BearingSensor(),
                          outside_prior=0.2, subdivision=int(rng.integers(1, 3)))  # fmt: skip
    new_size = size * rng.uniform(0.3, 2.0)
    corner = tuple(rng.uniform(-0.5, 1.0, 2) * size)
    new = HistogramFilter(Grid(size_m=new_size, n=int(rng.integers(3, 7))), BearingSensor(),
                          outside_prior=float(rng.choice([0.0, 0.2])),
                          subdivision=int(rng.integers(1, 3)))  # fmt: skip
    got = square_transfer(filter_squares(old), filter_squares(new, corner)).toarray()
    want = brute_transfer(filter_squares(old), filter_squares(new, corner))
    assert np.abs(got - want).max() < 1e-12, f"seed {seed}"
    assert np.allclose(got.sum(axis=0), 1.0, atol=1e-14, rtol=0), f"seed {seed}"


def test_transfer_onto_the_same_squares_is_the_identity():
    f = HistogramFilter(Grid(size_m=200.0, n=6), FovSensor(), outside_prior=0.2, subdivision=2)
    t = square_transfer(filter_squares(f), filter_squares(f)).toarray()
    assert np.abs(t - np.eye(t.shape[0])).max() < 1e-12


def trained(modality="bearing", steps=15, seed=1):
    rng = np.random.default_rng(seed)
    sensor = {"bearing": BearingSensor(), "fov": FovSensor(),
              "rssi": RssiSensor(p0_levels=5)}[modality]
    f = HistogramFilter(Grid(size_m=200.0, n=8), sensor, outside_prior=0.2, absent_prior=0.2,
                        outlier_weight=0.05, noise_levels=None, subdivision=2, squares=True)
    for _ in range(steps):
        pose = Pose(*rng.uniform(0, 200, 2), float(rng.uniform(0, 360)))
        f.update(sensor.sample(pose, (130.0, 70.0), rng), pose)
    return f


@pytest.mark.parametrize("modality", ["bearing", "fov", "rssi"])
def test_regridding_keeps_every_total(modality):
    f = trained(modality)
    for grid, corner in [(Grid(size_m=60.0, n=8), (100.0, 40.0)),
                         (Grid(size_m=500.0, n=8), (-150.0, -150.0)),
                         (Grid(size_m=200.0, n=8), (37.0, -12.0))]:
        g = f.regridded(grid, corner)
        assert g.p_absent == pytest.approx(f.p_absent, abs=1e-12)
        # Each noise level's (and transmit power's) total is carried as it is.
        assert np.allclose(g.noise_posterior(), f.noise_posterior(), atol=1e-12)
        assert np.allclose(g.power_posterior(), f.power_posterior(), atol=1e-12)
        assert math.exp(np.logaddexp.reduce(g.log_joint.ravel())) + g.p_absent == (
            pytest.approx(1.0, abs=1e-12))
        assert g.grid == grid and g.settings == f.settings


def test_zooming_in_keeps_the_mean_and_spreads_nothing_that_was_inside():
    f = trained("bearing", steps=40)
    est = f.estimate()
    window = Window.centred(est.mean_north_m, est.mean_east_m, 100.0)
    g = f.regridded(Grid(size_m=100.0, n=8), (window.north_m, window.east_m))
    mass_f = np.exp(np.logaddexp.reduce(f.log_joint, axis=0))
    mass_g = np.exp(np.logaddexp.reduce(g.log_joint, axis=0))
    mean_f = (mass_f * f.points_north_m).sum(), (mass_f * f.points_east_m).sum()
    mean_g = ((mass_g * (g.points_north_m + window.north_m)).sum(),
              (mass_g * (g.points_east_m + window.east_m)).sum())
    # Mass moves only within the squares it overlaps (and the few per cent the new ring does
    # not reach, to its nearest point): the mean moves by less than an old square.
    assert math.dist(mean_f, mean_g) < f.point_size_m[0]


# -- following the belief --------------------------------------------------------------------


def squares_of(window, n=8, q=2, ring=True):
    f = HistogramFilter(Grid(size_m=window.size_m, n=n), BearingSensor(),
                        outside_prior=0.2 if ring else 0.0, subdivision=q)
    north, east = window.from_grid(f.points_north_m, f.points_east_m)
    return north, east, f.point_size_m, f.cells


def test_a_concentrated_belief_zooms_in_around_its_mass_and_a_diffuse_one_stays():
    zoom = Zoom(Window(0.0, 0.0, 1000.0), min_size_m=40.0)
    north, east, size, cells = squares_of(zoom.area)
    diffuse = np.ones(north.size)
    assert zoom.next_window(zoom.area, north, east, size, diffuse, cells) is None
    mass = np.zeros(north.size)
    k = int(np.argmin(np.hypot(north[:cells] - 630.0, east[:cells] - 270.0)))
    mass[k] = 1.0
    new = zoom.next_window(zoom.area, north, east, size, mass, cells)
    # One 62.5 m square, with a quarter of margin each side: 93.75 m, snapped up to 40 x 2^1.5.
    assert new.size_m == pytest.approx(40.0 * 2**1.5)
    assert new.centre_ne_m == pytest.approx((north[k], east[k]))


def test_mass_on_the_outside_ring_doubles_the_window_toward_it():
    zoom = Zoom(Window(0.0, 0.0, 200.0), min_size_m=25.0)
    window = Window(50.0, 50.0, 100.0)
    north, east, size, cells = squares_of(window)
    mass = np.zeros(north.size)
    ring = np.arange(cells, north.size)
    east_side = ring[east[ring] > 150.0]
    mass[east_side] = 1.0
    mass[:cells] = 0.5 / cells
    new = zoom.next_window(window, north, east, size, mass, cells)
    assert new.size_m == pytest.approx(zoom.snapped(200.0))
    assert new.centre_ne_m[1] > window.centre_ne_m[1] + 30.0
    # Never past the largest side: twice the area.
    big = Window(-100.0, -100.0, 400.0)
    north, east, size, cells = squares_of(big)
    mass = np.zeros(north.size)
    mass[cells:] = 1.0
    assert zoom.next_window(big, north, east, size, mass, cells) is None


def test_sides_snap_to_a_few_allowed_values():
    zoom = Zoom(Window(0.0, 0.0, 2000.0), min_size_m=40.0)
    assert zoom.snapped(1.0) == 40.0
    assert zoom.snapped(40.0) == pytest.approx(40.0)
    assert zoom.snapped(41.0) == pytest.approx(40.0 * math.sqrt(2))
    assert zoom.snapped(1e6) == 4000.0
    with pytest.raises(ValueError, match="min_size_m"):
        Zoom(Window(0.0, 0.0, 100.0), min_size_m=200.0)
    with pytest.raises(ValueError, match="mass"):
        Zoom(Window(0.0, 0.0, 100.0), mass=1.0)


def test_the_windowed_filter_reads_poses_and_reports_estimates_in_the_area_frame():
    rng = np.random.default_rng(3)
    sensor = BearingSensor()
    area = Window(-500.0, 200.0, 1000.0)
    target = (-120.0, 610.0)
    make = lambda: HistogramFilter(Grid(size_m=1000.0, n=12), sensor, outside_prior=0.2,  # noqa: E731
                                   absent_prior=0.2, outlier_weight=0.05, subdivision=2,
                                   squares=True)
    moving = WindowedFilter(make(), Zoom(area, min_size_m=40.0, every=5))
    fixed = make()
    moved_at = None
    for k in range(60):
        pose = Pose(float(rng.uniform(-500, 500)), float(rng.uniform(200, 1200)), 0.0)
        z = sensor.sample(pose, target, rng)
        if moving.update(z, pose) and moved_at is None:
            moved_at = k
        fixed.update(z, area.to_grid(pose))
        if moved_at is None:  # the same filter until the window moves
            a, b = moving.estimate(), fixed.estimate()
            assert a.mean_north_m == pytest.approx(b.mean_north_m + area.north_m)
            assert a.mean_east_m == pytest.approx(b.mean_east_m + area.east_m)
    assert moved_at is not None and moving.window.size_m < 200.0
    est = moving.estimate()
    w = moving.window
    assert w.north_m < target[0] < w.north_m + w.size_m
    assert w.east_m < target[1] < w.east_m + w.size_m
    assert est.located and math.dist((est.mean_north_m, est.mean_east_m), target) <= est.radius90_m
    assert moving.filter.p_absent == pytest.approx(fixed.p_absent, abs=1e-6)


def test_mass_pressing_against_the_edge_moves_the_window_at_its_side():
    zoom = Zoom(Window(0.0, 0.0, 1000.0), min_size_m=40.0)
    window = Window(400.0, 400.0, 80.0)
    north, east, size, cells = squares_of(window)
    mass = np.zeros(north.size)
    # A blob 35 m wide (too wide to zoom into 40 m) reaching the window's north-east squares.
    near = np.hypot(north[:cells] - 468.0, east[:cells] - 468.0) < 22.0
    mass[:cells][near] = 1.0
    new = zoom.next_window(window, north, east, size, mass, cells)
    assert new is not None and new.size_m == window.size_m
    assert new.centre_ne_m[0] > window.centre_ne_m[0] + 10.0
    assert new.centre_ne_m[1] > window.centre_ne_m[1] + 10.0
    # The same blob in the middle stays.
    mass[:] = 0.0
    mass[:cells][np.hypot(north[:cells] - 440.0, east[:cells] - 440.0) < 22.0] = 1.0
    assert zoom.next_window(window, north, east, size, mass, cells) is None


def test_the_planner_cache_keeps_the_most_recently_used_sides():
    from onboard.config import Config, build
    from onboard.pipeline import plans

    cfg = build(Config, {"sensor": {"modality": "bearing"}, "maps": {"provider": "exact"}})
    cache = plans.PlannerCache(cfg)
    a = cache(200.0)
    assert cache(200.0) is a and a.grid.size_m == 200.0
    for side in (80.0, 40.0, 113.0):
        assert cache(side).grid.size_m == side
    assert len(cache._kept) == plans.PLANNERS_KEPT
    assert cache(200.0) is not a  # the oldest went first and is built again


def test_an_rssi_search_zooms_in_and_keeps_its_transmit_power():
    """The windowed filter over RSSI readings: the window follows the belief, and the power
    learnt before a move is still the one believed after it (checkpoints restore through
    ``restore``, the same state shape)."""
    rng = np.random.default_rng(5)
    sensor, truth = RssiSensor(), RssiSensor(true_p0_dbm=-20.0)
    area = Window(0.0, 0.0, 400.0)
    target = (250.0, 130.0)
    f = WindowedFilter(HistogramFilter(Grid(size_m=400.0, n=12), sensor, outside_prior=0.2,
                                       absent_prior=0.2, outlier_weight=0.05, subdivision=2,
                                       squares=True), Zoom(area, min_size_m=40.0, every=5))
    for _ in range(80):
        pose = Pose(float(rng.uniform(0, 400)), float(rng.uniform(0, 400)), 0.0)
        f.update(truth.sample(pose, target, rng), pose)
    assert f.window_changes > 0 and f.window.size_m < 400.0
    assert sensor.p0_grid_dbm[int(np.argmax(f.filter.power_posterior()))] == -20.0
    est = f.estimate()
    assert est.located and math.dist((est.mean_north_m, est.mean_east_m), target) <= est.radius90_m
    again = WindowedFilter(HistogramFilter(Grid(size_m=400.0, n=12), sensor,
                                           **f.filter.settings), Zoom(area, min_size_m=40.0))
    again.restore(f.window, f.filter.log_joint, f.filter.log_absent)
    assert np.array_equal(again.filter.power_posterior(), f.filter.power_posterior())
