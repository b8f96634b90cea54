"""Planners respect the vehicle's limits and the field; the lawnmower covers the field."""

import math

import numpy as np
import pytest

from onboard.geometry import Grid, wrap_deg
from onboard.mappers import ExactMapper
from onboard.planning import DEFAULT_PLANNER, LawnmowerPlanner, make_planner
from onboard.sensors import BearingSensor, FovSensor, Pose, RssiSensor
from onboard.simulate import Kinematics, simulate_search
from tests.conftest import random_belief

GRID = Grid(size_m=200.0, n=14, headings=36)
SENSORS = {"bearing": BearingSensor(), "fov": FovSensor(), "rssi": RssiSensor()}
KIN = Kinematics()


def check_waypoints(wps, pose, yaw_limited=True):
    prev = pose
    for k, w in enumerate(wps):
        assert w.t_s == pytest.approx((k + 1) * KIN.dt_s)
        assert 0.0 <= w.north_m <= GRID.size_m and 0.0 <= w.east_m <= GRID.size_m
        step = math.hypot(w.north_m - prev.north_m, w.east_m - prev.east_m)
        assert step <= KIN.speed_mps * KIN.dt_s + 1e-9
        if yaw_limited:
            assert abs(wrap_deg(w.yaw_deg - prev.yaw_deg)) <= KIN.yaw_rate_dps * KIN.dt_s + 1e-6
        prev = Pose(w.north_m, w.east_m, w.yaw_deg)


class FixedMaps:
    """A map provider that is neither exact nor network: the planner must not care."""

    name = "fixed"

    def __init__(self, inner, belief):
        self.grid, self.sensor, self.metric, self.basis = (
            inner.grid,
            inner.sensor,
            inner.metric,
            inner.basis,
        )
        self._coef = inner.coefficients(belief)

    def coefficients(self, belief):
        return self._coef

    def map(self, belief):
        raise AssertionError("the planner only needs coefficients")


@pytest.mark.parametrize("modality", ["bearing", "fov"])
@pytest.mark.parametrize("turn", [None, 45.0], ids=["free-travel", "turn-limited"])
def test_ergodic_plan_respects_limits_and_field(modality, turn, rng):
    sensor = SENSORS[modality]
    exact = ExactMapper(GRID, sensor, "mutual")
    planner = make_planner(
        "ergodic", GRID, sensor, exact, horizon=12, turn_rate_dps=turn, max_fun=15
    )
    # Corners and edges facing outward are where limits and the field bite.
    poses = [
        Pose(1.0, 1.0, 225.0),
        Pose(199.0, 100.0, 0.0),
        Pose(100.0, 0.0, 270.0),
        Pose(60.0, 130.0, 30.0),
    ]
    for pose in poses:
        planner.reset()
        belief = random_belief(rng, GRID.n, "peaked")
        wps = planner.plan(belief, pose)
        assert len(wps) == 12
        check_waypoints(wps, pose)
        inside = min(
            pose.north_m, pose.east_m, GRID.size_m - pose.north_m, GRID.size_m - pose.east_m
        )
        # Facing out at an edge, a turn-limited first step cannot stay in: checked inside only.
        if turn is not None and modality == "bearing" and inside > 30.0:
            dirs = [
                math.atan2(b.east_m - a.east_m, b.north_m - a.north_m)
                for a, b in zip([pose, *wps][:-1], wps, strict=True)
            ]
            for a, b in zip(dirs[:-1], dirs[1:], strict=True):
                assert abs(wrap_deg(math.degrees(b - a))) <= turn + 1e-6


@pytest.mark.parametrize("modality", ["bearing", "fov", "rssi"])
def test_ergodic_in_the_loop_stays_in_field_and_uses_any_provider(modality, rng):
    sensor = SENSORS[modality]
    maps = FixedMaps(ExactMapper(GRID, sensor, "mutual"), random_belief(rng, GRID.n, "peaked"))
    planner = make_planner("ergodic", GRID, sensor, maps, horizon=10, replan_every=3, max_fun=10)
    res = simulate_search(
        GRID,
        sensor,
        planner,
        (50.0, 150.0),
        Pose(5.0, 5.0, 200.0),
        30,
        rng,
        replan_every=planner.replan_every,
    )
    prev = Pose(5.0, 5.0, 200.0)
    for p in res.poses:
        assert 0.0 <= p.north_m <= GRID.size_m and 0.0 <= p.east_m <= GRID.size_m
        # The plan itself is feasible, so the vehicle moves a full step every second.
        assert math.hypot(p.north_m - prev.north_m, p.east_m - prev.east_m) == pytest.approx(
            5.0, abs=1e-6
        )
        prev = p
    assert len(res.plan_ms) == 10


def test_fov_ergodic_steers_heading(rng):
    """The SE(2) plan changes the antenna heading (Dressel's planner left it unchanged)."""
    sensor = SENSORS["fov"]
    planner = make_planner("ergodic", GRID, sensor, ExactMapper(GRID, sensor, "mutual"), horizon=12)
    wps = planner.plan(random_belief(rng, GRID.n, "peaked"), Pose(100.0, 100.0, 0.0))
    assert np.ptp([w.yaw_deg for w in wps]) > 10.0


@pytest.mark.parametrize("modality", ["bearing", "fov"])
def test_lawnmower_covers_the_field(modality):
    sensor = SENSORS[modality]
    planner = LawnmowerPlanner(GRID, sensor)
    start = Pose(37.0, 181.0, 90.0)
    res = simulate_search(
        GRID,
        sensor,
        planner,
        (100.0, 100.0),
        start,
        190,
        np.random.default_rng(0),
        replan_every=planner.replan_every,
    )
    pos = np.array([[p.north_m, p.east_m] for p in res.poses])
    steps = np.hypot(*np.diff(np.vstack([[start.north_m, start.east_m], pos]), axis=0).T)
    assert np.all(steps <= 5.0 + 1e-9) and steps.mean() > 4.9
    # Every point of the field lies within half a lane spacing (plus a step) of the path.
    probe = np.stack(np.meshgrid(np.linspace(0, 200, 21), np.linspace(0, 200, 21)), -1).reshape(
        -1, 2
    )
    dist = np.hypot(probe[:, None, 0] - pos[None, :, 0], probe[:, None, 1] - pos[None, :, 1]).min(
        axis=1
    )
    assert dist.max() <= planner.spacing_m / 2 * math.sqrt(2) + 5.0
    # Yaw along track: the heading points where the vehicle went (after turns settle).
    travel = np.degrees(np.arctan2(np.diff(pos[:, 1]), np.diff(pos[:, 0])))
    yaw = np.array([p.yaw_deg for p in res.poses[1:]])
    assert np.median(np.abs(wrap_deg(travel - yaw))) < 1.0


def test_lawnmower_lanes_are_spaced_and_inside():
    planner = LawnmowerPlanner(GRID)
    corners = planner.corners
    east = np.unique(corners[:, 1])
    assert np.allclose(np.diff(east), 50.0) and east[0] == 25.0
    assert corners.min() >= 0 and corners.max() <= GRID.size_m


def test_factory_and_defaults():
    for modality, name in DEFAULT_PLANNER.items():
        sensor = SENSORS[modality]
        planner = make_planner(name, GRID, sensor, ExactMapper(GRID, sensor, "mutual"))
        assert planner.plan(np.full((GRID.n, GRID.n), 1.0 / GRID.n**2), Pose(10.0, 20.0, 0.0))
    with pytest.raises(ValueError, match="unknown planner"):
        make_planner("spiral", GRID, SENSORS["fov"])
    with pytest.raises(ValueError, match="map provider"):
        make_planner("ergodic", GRID, SENSORS["fov"])


@pytest.mark.parametrize("name", ["greedy", "ergodic", "lawnmower"])
def test_every_planner_flies_an_rssi_search(name):
    """RSSI: the R^2 basis, no heading; each planner flies full steps inside the field and the
    closed-world filter (with its transmit-power hypotheses) closes in on the emitter.

    Forty RSSI readings leave a broad belief whose mean can lie anywhere in it, so closing in is
    judged on the probability within 30 m of the emitter, on three seeds: above its uniform
    share after every search, and four times that share in the median search."""
    sensor = RssiSensor(true_p0_dbm=-40.0)
    mapper = ExactMapper(GRID, sensor, "mutual")
    target = (120.0, 70.0)
    north, east = GRID.centres_ne_m
    near = np.hypot(north - target[0], east - target[1]) <= 30.0
    masses = []
    for seed in range(3):
        planner = make_planner(name, GRID, sensor, mapper,
                               **({"max_fun": 10} if name == "ergodic" else {}))  # fmt: skip
        res = simulate_search(GRID, sensor, planner, target, Pose(20.0, 20.0, 0.0), 40,
                              np.random.default_rng(seed), replan_every=planner.replan_every)
        pos = np.array([[p.north_m, p.east_m] for p in res.poses])
        assert pos.min() >= 0.0 and pos.max() <= GRID.size_m
        masses.append(float(res.final_belief[near].sum()))
    share = float(near.mean())
    assert min(masses) > share and np.median(masses) > 4.0 * share, (masses, share)
