import math

import numpy as np
import pytest

from onboard.belief import HistogramFilter, entropy_nats, estimate, validate_belief
from onboard.geometry import Grid
from onboard.sensors import BearingSensor, FovSensor, Pose

SENSORS = [BearingSensor(), FovSensor()]


def reference_update(belief, z, pose, grid, sensor):
    """b(t) P(z | x, t), normalised, straight from the sensor's scalar model."""
    out = np.zeros_like(belief)
    c = grid.centres_m
    for i in range(grid.n):
        for j in range(grid.n):
            colocated = math.hypot(c[i] - pose.north_m, c[j] - pose.east_m) < 1e-9
            beta = math.degrees(math.atan2(c[j] - pose.east_m, c[i] - pose.north_m)) % 360
            if sensor.modality == "bearing":
                lik = sensor.density(z, beta, colocated)
            else:
                p1 = sensor.p_one(beta, pose.yaw_deg, colocated)
                lik = p1 if z == 1 else 1 - p1
            out[i, j] = belief[i, j] * float(lik)
    return out / out.sum()


@pytest.mark.parametrize("sensor", SENSORS, ids=lambda s: s.modality)
def test_update_matches_reference_loop(rng, sensor):
    grid = Grid(n=11)
    f = HistogramFilter(grid, sensor, floor=0.0)
    target = rng.uniform(0, 200, 2)
    b = f.belief
    for _ in range(8):
        pose = Pose(*rng.uniform(0, 200, 2), rng.uniform(0, 360))
        z = sensor.sample(pose, target, rng)
        f.update(z, pose)
        b = reference_update(b, z, pose, grid, sensor)
        assert np.allclose(f.belief, b, rtol=1e-9, atol=1e-300)


def test_bearing_density_is_a_wrapped_gaussian():
    s = BearingSensor(sigma_deg=30.0)
    z = np.linspace(0, 360, 3601)[:-1]
    dens = s.density(z, 10.0)
    assert abs(dens.sum() * 0.1 - 1.0) < 1e-9  # integrates to one over the circle
    assert dens[int(10 / 0.1)] == dens.max()


def test_bin_probabilities_are_gaussian_masses():
    s = BearingSensor(sigma_deg=10.0)
    p = s.bin_probabilities(3.0)
    assert abs(p.sum() - 1) < 1e-15
    from scipy.stats import norm

    want = norm.cdf(5, loc=3, scale=10) - norm.cdf(-5, loc=3, scale=10)
    assert p[0] == pytest.approx(want / p.sum(), rel=1e-6)
    assert np.argmax(s.bin_probabilities(351.0)) == 35


@pytest.mark.parametrize("sensor", SENSORS, ids=lambda s: s.modality)
def test_never_nan_or_zero_under_adversarial_sequences(rng, sensor):
    grid = Grid()
    f = HistogramFilter(grid, sensor)
    for step in range(400):
        pose = Pose(*rng.uniform(0, 200, 2), rng.uniform(0, 360))
        # Contradictory readings: alternate two bearings 180 degrees apart, or z flipping.
        z = (step % 2) * 180.0 + 1.0 if sensor.modality == "bearing" else step % 2
        f.update(z, pose)
        b = f.belief
        assert np.all(np.isfinite(b)) and b.sum() == pytest.approx(1.0)
        assert np.all(np.isfinite(f.log_belief))
    assert f.estimate().radius90_m > 0


def test_one_wild_reading_does_not_lock_out_the_truth(rng):
    grid = Grid()
    sensor = BearingSensor()
    f = HistogramFilter(grid, sensor)
    target = (120.0, 60.0)
    poses = [Pose(*rng.uniform(0, 200, 2)) for _ in range(30)]
    f.update(0.0 if sensor.sample(poses[0], target, rng) > 180 else 180.0, poses[0])  # wrong
    for pose in poses[1:]:
        f.update(sensor.sample(pose, target, rng), pose)
    est = f.estimate()
    assert math.hypot(est.mean_north_m - target[0], est.mean_east_m - target[1]) < 15


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -1.0, 360.0, "x", None])
def test_bad_bearing_rejected_and_belief_kept(bad):
    f = HistogramFilter(Grid(), BearingSensor())
    f.update(45.0, Pose(10, 10))
    before = f.log_belief.copy()
    with pytest.raises(ValueError):
        f.update(bad, Pose(20, 20))
    assert np.array_equal(before, f.log_belief)


@pytest.mark.parametrize("bad", [2, -1, 0.5, float("nan"), "1"])
def test_bad_fov_rejected(bad):
    f = HistogramFilter(Grid(), FovSensor())
    with pytest.raises(ValueError):
        f.update(bad, Pose(10, 10, 0))


def test_strengths_to_measurement():
    assert FovSensor.measurement_from_strengths(-60.0, -70.0) == 1
    assert FovSensor.measurement_from_strengths(-70.0, -60.0) == 0
    for bad in [(float("nan"), -60.0), (100.0, -60.0), (-60.0, None)]:
        with pytest.raises(ValueError):
            FovSensor.measurement_from_strengths(*bad)


def test_estimate_on_known_beliefs():
    grid = Grid(size_m=100.0, n=10)
    b = np.zeros((10, 10))
    b[2, 7] = 1.0
    e = estimate(b, grid)
    assert (e.mean_north_m, e.mean_east_m) == (25.0, 75.0)
    assert e.map_cell == (2, 7) and e.radius90_m == 0.0 and e.entropy_nats == 0.0
    u = np.full((10, 10), 0.01)
    e = estimate(u, grid)
    assert e.entropy_nats == pytest.approx(math.log(100))
    d = np.hypot(*(c - 50.0 for c in grid.centres_ne_m))
    assert e.radius90_m == pytest.approx(np.sort(d.ravel())[89])
    assert entropy_nats(u) == pytest.approx(math.log(100))


@pytest.mark.parametrize(
    "bad,msg",
    [
        (np.ones((3, 4)), "square"),
        (np.ones((5, 5)), "shape"),
        (-np.ones((4, 4)), "negative"),
        (np.full((4, 4), np.nan), "NaN"),
        (np.zeros((4, 4)), "zero"),
    ],
)
def test_validate_belief(bad, msg):
    with pytest.raises(ValueError, match=msg):
        validate_belief(bad, 4)


def test_set_belief_and_diffusion():
    grid = Grid(n=8)
    f = HistogramFilter(grid, BearingSensor(), diffusion=0.1)
    b = np.zeros((8, 8))
    b[1, 1] = 1.0
    f.set_belief(b)
    assert f.belief[1, 1] == pytest.approx(1.0)
    f.update(45.0, Pose(5.0, 5.0))
    assert f.belief.min() >= 0.1 / 64 * 0.99
