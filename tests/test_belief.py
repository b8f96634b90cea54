import math

import numpy as np
import pytest

from onboard.belief import (
    DEFAULT_NOISE_WEIGHTS,
    HistogramFilter,
    entropy_nats,
    estimate,
    outside_points,
    radius90,
    radius_subdivision,
    validate_belief,
)
from onboard.geometry import Grid
from onboard.sensors import BearingSensor, FovSensor, Pose, RssiSensor

SENSORS = [BearingSensor(), FovSensor()]
# The open world's reference loops cover the RSSI sensor and its transmit-power hypotheses too.
OPEN_SENSORS = [*SENSORS, RssiSensor(p0_levels=4)]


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
        assert np.all(np.isfinite(f.log_joint))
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
    before = f.log_joint.copy()
    with pytest.raises(ValueError):
        f.update(bad, Pose(20, 20))
    assert np.array_equal(before, f.log_joint)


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
    assert e.map_cell == (2, 7) and e.entropy_nats == 0.0
    # One cell holding everything: its mass spread over the 10 m square (16 x 16 points); the
    # disc that holds 90 % of a square's area has a radius of 0.5575 of its side.
    assert e.radius90_m == pytest.approx(5.575, abs=10.0 / 32)
    u = np.full((10, 10), 0.01)
    e = estimate(u, grid)
    assert e.entropy_nats == pytest.approx(math.log(100))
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


# -- the open world: outside, absent, noise levels, outliers -----------------------------------

OPEN = dict(outside_prior=0.15, absent_prior=0.1, outlier_weight=0.07, noise_levels=(1.0, 2.0),
            outside_band_m=40.0, subdivision=2, squares=True)


def rssi_density(sensor, z, d, sigma):
    """The RSSI model's density at ``z`` from distance ``d``, scalar: the Gaussian around
    ``mu = P0 - 10 n log10(max(d, d_min))`` truncated to the range, mixed evenly over the
    sensor's ``P0`` values (one when it is fixed)."""

    def mass(lo, hi):  # Phi(hi) - Phi(lo)
        if lo > 0:
            return 0.5 * (math.erfc(lo / math.sqrt(2)) - math.erfc(hi / math.sqrt(2)))
        return 0.5 * (math.erfc(-hi / math.sqrt(2)) - math.erfc(-lo / math.sqrt(2)))

    loss = 10 * sensor.path_loss_exponent * math.log10(max(d, sensor.d_min_m))
    total = 0.0
    for p0 in sensor.p0s_dbm:
        mu = float(p0) - loss
        inside = mass((sensor.z_min_dbm - mu) / sigma, (sensor.z_max_dbm - mu) / sigma)
        total += math.exp(-0.5 * ((z - mu) / sigma) ** 2) / (sigma * math.sqrt(2 * math.pi)
                                                              * inside)
    return total / len(sensor.p0s_dbm)


def scalar_likelihood(sensor, z, pose, north, east):
    """``P(z | emitter at (north, east))`` from the sensor's scalar model."""
    colocated = math.hypot(north - pose.north_m, east - pose.east_m) < 1e-9
    if sensor.modality == "rssi":
        d = math.hypot(north - pose.north_m, east - pose.east_m)
        return rssi_density(sensor, z, d, sensor.sigma_db)
    beta = math.degrees(math.atan2(east - pose.east_m, north - pose.north_m)) % 360
    if sensor.modality == "bearing":
        return float(sensor.density(z, beta, colocated))
    p1 = float(sensor.p_one(beta, pose.yaw_deg, colocated))
    return p1 if z == 1 else 1 - p1


def scalar_square_likelihood(sensor, z, pose, north, east, size):
    """The reading's probability from a square's emitter, as ``log_likelihood_square`` has it
    (docs/belief.md): FOV averaged over 2 x 2 points (8 x 8 within 4 sides of the pose),
    bearing and RSSI with the square's spread."""
    d = math.hypot(north - pose.north_m, east - pose.east_m)
    if sensor.modality == "rssi":  # |dL/dd| size / sqrt(12), the slope at max(d, d_min, size/2)
        r = max(d, sensor.d_min_m, size / 2)
        spread = 10 * sensor.path_loss_exponent * size / (math.sqrt(12) * math.log(10) * r)
        return rssi_density(sensor, z, d, math.hypot(sensor.sigma_db, spread))
    if sensor.modality == "fov":
        k = 8 if d < 4 * size else 2
        offsets = [(i + 0.5) / k - 0.5 for i in range(k)]
        return sum(scalar_likelihood(sensor, z, pose, north + a * size, east + b * size)
                   for a in offsets for b in offsets) / k**2
    if d < size / 2:
        return 1 / 360
    sigma = min(math.hypot(sensor.sigma_deg, math.degrees(size / (math.sqrt(12) * d))), 120.0)
    beta = math.degrees(math.atan2(east - pose.east_m, north - pose.north_m))
    w = (z - beta + 180) % 360 - 180
    return sum(math.exp(-0.5 * ((w + 360 * j) / sigma) ** 2)
               for j in range(-3, 4)) / (sigma * math.sqrt(2 * math.pi))


def reference_open_posterior(f, sensor, readings):
    """Every hypothesis by hand: prior, then the product of its likelihoods, normalised."""
    grid = f.grid
    q = OPEN["subdivision"]
    fine = grid.cell_m / q
    c = [(i + 0.5) * fine for i in range(grid.n * q)]
    points = [(a, b, fine) for a in c for b in c]
    band = OPEN["outside_band_m"]
    spacing = 2 * grid.cell_m
    rings = math.ceil(band / spacing)
    k = 2 * rings + math.ceil(grid.size_m / spacing)
    axis = [-rings * spacing + (a + 0.5) * spacing for a in range(k)]
    outside = [(n, e, spacing) for n in axis for e in axis
               if not (0 < n < grid.size_m and 0 < e < grid.size_m)]
    levels = OPEN["noise_levels"]
    field_p = 1 - OPEN["outside_prior"] - OPEN["absent_prior"]
    u = {"bearing": 1 / 360, "fov": 0.5}.get(sensor.modality)
    if sensor.modality == "rssi":
        u = 1 / (sensor.z_max_dbm - sensor.z_min_dbm)
    w = OPEN["outlier_weight"]
    # Every noise level of every sensor hypothesis (RSSI: a transmit power each).
    variants = [(lev, h, s) for lev in levels
                for h, s in enumerate(sensor.noisier(lev).hypotheses())]
    post = {}
    for lev, h, s in variants:
        for idx, (n, e, size) in enumerate(points + outside):
            prior = (field_p / (len(variants) * len(points)) if idx < len(points)
                     else OPEN["outside_prior"] / (len(variants) * len(outside)))
            lp = math.log(prior)
            for z, pose in readings:
                lik = scalar_square_likelihood(s, z, pose, n, e, size)
                lp += math.log((1 - w) * lik + w * u)
            post[(lev, h, idx)] = lp
    post["absent"] = math.log(OPEN["absent_prior"]) + len(readings) * math.log(u)
    top = max(post.values())
    total = sum(math.exp(v - top) for v in post.values())
    post = {key: math.exp(v - top) / total for key, v in post.items()}
    cells = np.zeros((grid.n, grid.n))
    for (_, _, idx), v in ((key, v) for key, v in post.items() if key != "absent"):
        if idx < len(points):  # a sub-cell: its cell holds it
            i, j = divmod(idx, grid.n * q)
            cells[i // q, j // q] += v
    p_out = sum(v for key, v in post.items() if key != "absent" and key[2] >= len(points))
    by_level = [sum(v for key, v in post.items() if key != "absent" and key[0] == lev)
                for lev in levels]
    by_power = [sum(v for key, v in post.items() if key != "absent" and key[1] == h)
                for h in range(len(sensor.hypotheses()))]
    return (cells / cells.sum(), p_out, post["absent"],
            np.array(by_level) / sum(by_level), len(outside), np.array(by_power) / sum(by_power))


@pytest.mark.parametrize("sensor", OPEN_SENSORS, ids=lambda s: s.modality)
def test_open_world_update_matches_reference_loop(rng, sensor):
    grid = Grid(size_m=100.0, n=6)
    f = HistogramFilter(grid, sensor, floor=0.0, **OPEN)
    target = rng.uniform(-30, 130, 2)
    readings = []
    for _ in range(6):
        pose = Pose(*rng.uniform(0, 100, 2), rng.uniform(0, 360))
        z = sensor.sample(pose, target, rng)
        readings.append((z, pose))
        f.update(z, pose)
    cells, p_out, p_abs, levels, n_outside, powers = reference_open_posterior(f, sensor,
                                                                                readings)
    assert f.shape == (2 * len(sensor.hypotheses()), 36 * 4 + n_outside)
    assert np.allclose(f.belief, cells, rtol=1e-9, atol=1e-300)
    assert f.p_outside == pytest.approx(p_out, rel=1e-9, abs=1e-300)
    assert f.p_absent == pytest.approx(p_abs, rel=1e-9, abs=1e-300)
    assert np.allclose(f.noise_posterior(), levels, rtol=1e-9)
    assert np.allclose(f.power_posterior(), powers, rtol=1e-9)
    assert f.p_field + f.p_outside + f.p_absent == pytest.approx(1.0)


def test_outside_points_ring_the_field():
    grid = Grid(size_m=100.0, n=10)
    north, east, spacing = outside_points(grid, 25.0)
    assert spacing == 20.0
    inside = (north > 0) & (north < 100) & (east > 0) & (east < 100)
    assert not inside.any()
    assert north.min() == pytest.approx(-30.0) and north.max() == pytest.approx(130.0)
    assert len(north) == 9 * 9 - 5 * 5


def test_radius90_matches_a_loop_over_sub_points(rng):
    for _ in range(5):
        k = int(rng.integers(1, 30))
        north, east = rng.uniform(-50, 150, k), rng.uniform(-50, 150, k)
        size = rng.uniform(1, 20, k)
        mass = rng.dirichlet(np.ones(k)) * rng.uniform(0.9, 1.0)
        centre = (float(rng.uniform(0, 100)), float(rng.uniform(0, 100)))
        subs = []
        q = radius_subdivision(k)  # 16 a side for so few squares
        for n, e, c, m in zip(north, east, size, mass, strict=True):
            for a in range(q):
                for b in range(q):
                    sn, se = n + c * ((a + 0.5) / q - 0.5), e + c * ((b + 0.5) / q - 0.5)
                    subs.append((math.hypot(sn - centre[0], se - centre[1]), m / q**2))
        subs.sort()
        acc, want = 0.0, None
        for d, m in subs:
            acc += m
            if acc >= 0.9 - 1e-12:
                want = d
                break
        assert radius90(north, east, size, mass, centre) == pytest.approx(want, rel=1e-12)
    assert radius90([0.0], [0.0], 1.0, [0.85], (0.0, 0.0)) is None  # 15 % is elsewhere


def test_radius90_is_within_a_32nd_of_a_square_of_the_continuous_one(rng):
    """Against each square's mass spread finely (64 x 64 sub-points)."""
    for _ in range(5):
        k = int(rng.integers(1, 6))
        north, east = rng.uniform(0, 30, k), rng.uniform(0, 30, k)
        mass = rng.dirichlet(np.ones(k))
        centre = (float((mass * north).sum()), float((mass * east).sum()))
        g = (np.arange(64) + 0.5) / 64 - 0.5
        sn = (north[:, None, None] + 10 * g[None, :, None]) * np.ones((1, 1, 64))
        se = (east[:, None, None] + 10 * g[None, None, :]) * np.ones((1, 64, 1))
        d = np.hypot(sn - centre[0], se - centre[1]).ravel()
        m = np.repeat(mass / 4096, 4096)
        order = np.argsort(d)
        fine = d[order][np.searchsorted(np.cumsum(m[order]), 0.9)]
        assert abs(radius90(north, east, 10.0, mass, centre) - fine) <= 10.0 / 32


def test_blurred_radius_matches_the_rice_integral(rng):
    """Each point's probability within r integrated straight from the Rice density, and r by
    bisection."""
    from scipy.integrate import quad
    from scipy.special import i0e

    from onboard.belief import blurred_radius

    def within(r, d, s):  # P(|d + e| <= r), e ~ N(0, s^2 I): the Rice density from 0 to r
        pdf = lambda x: x / s**2 * math.exp(-((x - d) ** 2) / (2 * s**2)) * i0e(x * d / s**2)  # noqa: E731
        return quad(pdf, 0.0, r, points=[d] if 0 < d < r else None, limit=200)[0]

    for _ in range(4):
        k = int(rng.integers(1, 8))
        dist = rng.uniform(0.0, 60.0, k) * rng.choice([0.05, 1.0], k)  # near and far (> 20 sigma)
        sigma = rng.uniform(0.3, 3.0, k)
        mass = rng.dirichlet(np.ones(k))
        lo, hi = 0.0, float(dist.max() + 10 * sigma.max())
        for _ in range(50):
            mid = (lo + hi) / 2
            held = sum(m * within(mid, d, s) for d, s, m in zip(dist, sigma, mass, strict=True))
            lo, hi = (mid, hi) if held < 0.9 else (lo, mid)
        assert blurred_radius(dist, mass, sigma) == pytest.approx(lo, abs=2e-3 * sigma.min())


@pytest.mark.parametrize("sigma_m", [0.15, 0.6, 2.5])
def test_the_disc_with_the_vehicles_position_error_holds_90_percent(rng, sigma_m):
    """Places drawn from the belief (uniformly within their squares of 0.5 m) moved by the
    position error: 90 % of them within the radius, whether the error is finer than the
    squares (sub-points) or wider (each square a Gaussian)."""
    k = int(rng.integers(1, 12))
    north, east = rng.normal(0.0, 0.8, k), rng.normal(0.0, 0.8, k)
    mass = rng.dirichlet(np.ones(k))
    centre = (float((mass * north).sum()), float((mass * east).sum()))
    r = radius90(north, east, 0.5, mass, centre, sigma_m=sigma_m)
    count = 400_000
    i = rng.choice(k, size=count, p=mass)
    sn = north[i] + rng.uniform(-0.25, 0.25, count) + rng.normal(0.0, sigma_m, count)
    se = east[i] + rng.uniform(-0.25, 0.25, count) + rng.normal(0.0, sigma_m, count)
    held = float(np.mean(np.hypot(sn - centre[0], se - centre[1]) <= r))
    assert held == pytest.approx(0.9, abs=0.006), (r, held)  # 0.0005 of sampling, 1 % of r
    assert r > radius90(north, east, 0.5, mass, centre)


def test_a_position_error_below_the_sub_points_spacing_leaves_the_disc_as_it_is(rng):
    north, east = rng.normal(0.0, 3.0, 40), rng.normal(0.0, 3.0, 40)
    mass = rng.dirichlet(np.ones(40))
    plain = radius90(north, east, 0.5, mass, (0.0, 0.0))
    assert radius90(north, east, 0.5, mass, (0.0, 0.0), sigma_m=0.01) == plain


def test_a_fix_waits_until_the_open_hypotheses_are_below_fix_p():
    """A 90 % disc with 5 % still on no emitter is no estimate under fix_p 0.01; with the
    open mass below fix_p (or fix_p 1) it is."""
    grid = Grid(n=8)
    kw = dict(outside_prior=0.1, absent_prior=0.1)
    for p_absent, fix_p, want in ((0.05, 0.01, "unresolved"), (0.05, 1.0, "located"),
                                  (0.005, 0.01, "located")):
        f = HistogramFilter(grid, BearingSensor(), fix_p=fix_p, **kw)
        joint = np.full(f.shape, -60.0)
        joint[0, 3 * grid.n + 4] = math.log1p(-p_absent)  # one square; the rest ~1e-23
        f.set_state(joint, math.log(p_absent))
        e = f.estimate()
        assert e.radius90_m is not None and e.status == want, (p_absent, fix_p, e)


def test_the_disc_is_of_the_emitter_if_there_is_one(rng):
    """With probability on "no emitter" the disc still holds 90 % of the located hypotheses'
    probability (a loop over their points, each spread finely over its square), so it says
    where the emitter is if it is anywhere; the status says there is no estimate yet. Once no
    emitter is the likelier (status absent) there is no disc."""
    grid = Grid(n=8)
    for p_absent in (0.05, 0.3, 0.45, 0.7):
        f = HistogramFilter(grid, BearingSensor(), outside_prior=0.1, absent_prior=0.1,
                            subdivision=1, fix_p=0.01)
        joint = np.log(rng.dirichlet(np.full(f.shape[1], 0.05), size=f.shape[0])
                       * (1 - p_absent) / f.shape[0])
        f.set_state(joint, math.log(p_absent))
        e = f.estimate()
        assert e.p_absent == pytest.approx(p_absent)
        if p_absent >= f.warn_p:
            assert e.status == "absent" and e.radius90_m is None, e
            continue
        assert e.status in ("unresolved", "outside"), e
        mass = np.exp(joint).sum(axis=0)
        mass /= mass.sum()
        gn, ge = np.meshgrid(*2 * [(np.arange(32) + 0.5) / 32 - 0.5], indexing="ij")
        size = f.point_size_m[:, None, None]
        sn = f.points_north_m[:, None, None] + size * gn
        se = f.points_east_m[:, None, None] + size * ge
        d = np.hypot(sn - e.mean_north_m, se - e.mean_east_m).ravel()
        m = np.repeat(mass / 1024, 1024)
        order = np.argsort(d)
        want = d[order][np.searchsorted(np.cumsum(m[order]), 0.9)]
        assert abs(e.radius90_m - want) <= f.point_size_m.max() / 16, (p_absent, e)


def test_an_emitter_beyond_the_edge_is_found_outside(rng):
    grid = Grid()
    sensor = BearingSensor()
    f = HistogramFilter(grid, sensor, outside_prior=0.1, absent_prior=0.1, outlier_weight=0.05)
    target = (100.0, 260.0)  # 60 m east of the field
    for k in range(40):
        pose = Pose(20.0 + 4.0 * k, 150.0)
        f.update(sensor.sample(pose, target, rng), pose)
    e = f.estimate()
    assert e.status == "outside" and e.p_outside > 0.9
    assert e.mean_east_m > 200.0


def test_uniform_readings_are_found_absent(rng):
    grid = Grid()
    for sensor in SENSORS:
        f = HistogramFilter(grid, sensor, outside_prior=0.1, absent_prior=0.1,
                            outlier_weight=0.05, noise_levels=None)
        for _ in range(80):
            pose = Pose(*rng.uniform(0, 200, 2), rng.uniform(0, 360))
            z = rng.uniform(0, 360) if sensor.modality == "bearing" else int(rng.integers(2))
            f.update(z, pose)
        e = f.estimate()
        assert e.status == "absent" and e.p_absent > 0.9, (sensor.modality, e)


def test_a_noisier_sensor_is_learnt(rng):
    grid = Grid()
    f = HistogramFilter(grid, BearingSensor(), noise_levels=(1.0, 2.0, 3.0))
    truth = BearingSensor(sigma_deg=20.0)
    target = (80.0, 120.0)
    for _ in range(80):
        pose = Pose(*rng.uniform(0, 200, 2))
        f.update(truth.sample(pose, target, rng), pose)
    assert int(np.argmax(f.noise_posterior())) == 1


def test_noise_weights_set_each_levels_prior():
    """Each level's prior is its weight normalised; places stay uniform within the field and
    the ring; outside and absent keep theirs. RSSI's powers share their level's weight."""
    grid = Grid(n=6)
    for sensor, levels, weights in ((BearingSensor(), (1.0, 2.0, 3.0), (3.0, 2.0, 1.0)),
                                    (RssiSensor(), (1.0, 1.5), (0.7, 0.3))):
        f = HistogramFilter(grid, sensor, outside_prior=0.15, absent_prior=0.1,
                            noise_levels=levels, noise_weights=weights)
        prior = np.exp(f._log_prior)
        w = np.asarray(weights) / sum(weights)
        rows = np.repeat(w / f.hypotheses, f.hypotheses)
        for row, want in zip(prior, rows, strict=True):
            assert np.allclose(row[: f.cells], 0.75 * want / f.cells)
            assert np.allclose(row[f.cells:], 0.15 * want / (row.size - f.cells))
        assert np.isclose(np.exp(f._log_prior_absent), 0.1)
        assert np.allclose(f.noise_posterior(), w)
        assert np.isclose(prior.sum() + 0.1, 1.0)


def test_default_noise_weights_follow_the_modality():
    """Default levels come with the modality's default weights; levels given without weights
    are alike."""
    grid = Grid(n=6)
    fov = HistogramFilter(grid, FovSensor(), noise_levels=None)
    assert np.allclose(fov.noise_posterior(), DEFAULT_NOISE_WEIGHTS["fov"])
    bearing = HistogramFilter(grid, BearingSensor(), noise_levels=None)
    assert np.allclose(bearing.noise_posterior(), 0.25)
    even = HistogramFilter(grid, FovSensor(), noise_levels=(1.0, 1.33))
    assert np.allclose(even.noise_posterior(), 0.5)
    # Levels alike: the uniform prior bit for bit (the filters of one noise level unchanged).
    alike = HistogramFilter(grid, BearingSensor(), noise_levels=(1.0, 2.0, 3.0),
                            noise_weights=(2.5, 2.5, 2.5))
    for f in (bearing, even, alike, HistogramFilter(grid, RssiSensor())):
        assert np.all(f._log_prior == math.log(1.0 / (len(f.variants) * f.cells)))


def test_state_round_trip_and_checks(rng):
    grid = Grid(n=8)
    f = HistogramFilter(grid, BearingSensor(), **OPEN)
    f.update(30.0, Pose(10.0, 10.0))
    g = HistogramFilter(grid, BearingSensor(), **OPEN)
    g.set_state(f.log_joint, f.log_absent)
    assert np.array_equal(g.log_joint, f.log_joint) and g.log_absent == f.log_absent
    with pytest.raises(ValueError, match="shape"):
        g.set_state(f.log_joint[:, :-1], f.log_absent)
    with pytest.raises(ValueError, match="normalised"):
        g.set_state(f.log_joint + 1.0, f.log_absent)


@pytest.mark.parametrize("bad,msg", [
    (dict(outside_prior=0.6, absent_prior=0.5), "sum below 1"),
    (dict(outlier_weight=1.0), "outlier_weight"),
    (dict(noise_levels=(0.5,)), "noise_levels"),
    (dict(noise_levels=()), "noise_levels"),
    (dict(noise_levels=(1.0, 2.0), noise_weights=(1.0,)), "one weight per noise level"),
    (dict(noise_levels=None, noise_weights=(1.0, 1.0)), "one weight per noise level"),
    (dict(noise_weights=(0.0,)), "noise_weights"),
    (dict(noise_weights=(float("nan"),)), "noise_weights"),
    (dict(outside_prior=0.1, outside_band_m=-1.0), "outside_band_m"),
    (dict(warn_p=0.0), "warn_p"),
    (dict(fix_p=0.0), "fix_p"),
])
def test_bad_parameters_are_named(bad, msg):
    with pytest.raises(ValueError, match=msg):
        HistogramFilter(Grid(), BearingSensor(), **bad)


def test_bearing_density_matches_the_full_wrap_sum(rng):
    """Three periods for sigma up to 40 degrees, seven beyond: the same as seven everywhere."""
    s = BearingSensor()
    z = float(rng.uniform(0, 360))
    beta = rng.uniform(0, 360, 500)
    sigma = rng.uniform(1, 120, 500)
    d = (z - beta + 180) % 360 - 180
    want = sum(np.exp(-0.5 * ((d + 360 * k) / sigma) ** 2) for k in range(-3, 4))
    want /= sigma * math.sqrt(2 * math.pi)
    assert np.allclose(s.density(z, beta, sigma_deg=sigma), want, rtol=1e-14, atol=0)


def test_square_likelihoods_against_loops_over_the_square(rng):
    """FOV: the mean over 2 x 2 points of each square (8 x 8 near the pose); bearing: the
    square's angular spread added to the noise."""
    fov, bearing = FovSensor(), BearingSensor()
    north, east = rng.uniform(0, 50, 40), rng.uniform(0, 50, 40)
    size = rng.uniform(0.5, 15, 40)
    pose = Pose(*rng.uniform(0, 50, 2), rng.uniform(0, 360))
    for z in (0, 1):
        got = fov.log_likelihood_square(z, pose, north, east, size)
        for k in range(40):
            want = scalar_square_likelihood(fov, z, pose, north[k], east[k], size[k])
            assert got[k] == pytest.approx(math.log(want), rel=1e-12)
    z = float(rng.uniform(0, 360))
    got = bearing.log_likelihood_square(z, pose, north, east, size)
    for k in range(40):
        want = scalar_square_likelihood(bearing, z, pose, north[k], east[k], size[k])
        assert got[k] == pytest.approx(math.log(want), rel=1e-12)


def test_logsumexp_matches_scipy(rng):
    from scipy.special import logsumexp as reference

    from onboard.belief import logsumexp

    a = rng.normal(0, 300, (4, 50))
    a[0, :3] = -np.inf
    assert logsumexp(a) == pytest.approx(reference(a), rel=1e-14)
    for axis in (0, 1, (0, 1)):
        assert np.allclose(logsumexp(a, axis=axis), reference(a, axis=axis), rtol=1e-14)


# -- RSSI: the transmit power as a persistent hypothesis ---------------------------------------


def test_bearing_and_fov_carry_one_row_per_noise_level():
    for sensor in SENSORS:
        f = HistogramFilter(Grid(n=6), sensor, noise_levels=(1.0, 2.0))
        assert sensor.hypotheses() == (sensor,) and f.hypotheses == 1
        assert f.shape == (2, 36) and f.variants == (sensor, sensor.noisier(2.0))
        assert f.power_posterior().tolist() == [1.0]


def test_heading_offsets_are_persistent_bearing_hypotheses(rng):
    """Each offset a variant whose likelihood is the wrapped Gaussian of the reading less the
    offset (against the density written out), and a compass bias is found by the filter."""
    sensor = BearingSensor(heading_offsets_deg=(-6.0, 0.0, 6.0))
    f = HistogramFilter(Grid(n=6), sensor, noise_levels=(1.0, 2.0))
    assert f.shape == (6, 36) and [v.offset_deg for v in f.variants] == [-6.0, 0.0, 6.0] * 2
    assert [v.offset_deg for v in BearingSensor(offset_deg=2.0, heading_offsets_deg=(
        -6.0, 0.0, 6.0)).hypotheses()] == [-4.0, 2.0, 8.0]  # added to a known offset
    assert [v.sigma_deg for v in f.variants] == [10.0] * 3 + [20.0] * 3
    pose, north, east = Pose(3.0, 4.0), rng.uniform(0, 100, 20), rng.uniform(0, 100, 20)
    z = float(rng.uniform(0, 360))
    for v in f.variants:
        beta = np.degrees(np.arctan2(east - pose.east_m, north - pose.north_m))
        d = (z - v.offset_deg - beta + 180.0) % 360.0 - 180.0
        want = sum(np.exp(-0.5 * ((d + 360.0 * k) / v.sigma_deg) ** 2) for k in range(-3, 4))
        want /= v.sigma_deg * math.sqrt(2 * math.pi)
        assert np.allclose(v.log_likelihood_at(z, pose, north, east), np.log(want), atol=1e-12)
    biased = BearingSensor(offset_deg=6.0)
    draws = np.array([biased.sample(Pose(0.0, 0.0), (100.0, 0.0), rng) for _ in range(4000)])
    assert np.mean((draws + 180) % 360 - 180) == pytest.approx(6.0, abs=0.5)
    circling = HistogramFilter(Grid(), sensor, noise_levels=(1.0, 2.0), squares=True)
    for k in range(150):
        a = 0.1 * k
        here = Pose(100 + 60 * math.cos(a), 100 + 60 * math.sin(a))
        circling.update(biased.sample(here, (120.0, 70.0), rng), here)
    assert circling.power_posterior()[2] > 0.99
    with pytest.raises(ValueError, match="heading_offsets_deg"):
        BearingSensor(heading_offsets_deg=(0.0, 50.0))


def test_rssi_variants_are_noise_levels_times_powers():
    sensor = RssiSensor(p0_levels=5)
    f = HistogramFilter(Grid(n=6), sensor, noise_levels=(1.0, 1.5))
    assert f.shape == (10, 36)
    assert [v.p0_dbm for v in f.variants] == [-60.0, -47.5, -35.0, -22.5, -10.0] * 2
    assert [v.sigma_db for v in f.variants] == [4.0] * 5 + [6.0] * 5
    assert np.allclose(f.power_posterior(), 0.2) and np.allclose(f.noise_posterior(), 0.5)
    known = HistogramFilter(Grid(n=6), RssiSensor(p0_dbm=-30.0), noise_levels=(1.0, 1.5))
    assert known.shape == (2, 36) and known.power_posterior().tolist() == [1.0]


def test_rssi_density_integrates_to_one_over_the_range():
    for sensor in (RssiSensor(), RssiSensor(p0_dbm=-10.0), RssiSensor(sigma_db=9.0)):
        z = np.linspace(sensor.z_min_dbm, sensor.z_max_dbm, 24001)
        for d in (0.0, 3.0, 40.0, 500.0):
            dens = np.exp(sensor.log_density(z, np.full(z.shape, sensor.path_loss_db(d))))
            assert abs(np.trapezoid(dens, z) - 1.0) < 1e-6, (sensor, d)
    assert RssiSensor().log_uniform() == pytest.approx(-math.log(120.0))


def test_rssi_samples_follow_the_model(rng):
    sensor = RssiSensor(true_p0_dbm=-25.0)
    z = np.array([sensor.sample(Pose(0.0, 0.0), (30.0, 40.0), rng) for _ in range(20000)])
    assert z.mean() == pytest.approx(-25.0 - 20 * math.log10(50.0), abs=0.1)
    assert z.std() == pytest.approx(4.0, abs=0.1)
    # Near the emitter the mean lies above the range's top: the readings are truncated to it.
    top = np.array([sensor.sample(Pose(0.0, 0.0), (0.5, 0.0), rng) for _ in range(2000)])
    assert top.max() <= sensor.z_max_dbm and top.min() >= sensor.z_min_dbm
    assert RssiSensor().simulated_p0_dbm == -35.0


@pytest.mark.parametrize("bad", [-131.0, -9.9, math.nan, math.inf, "x", None, True])
def test_bad_rssi_rejected_and_belief_kept(bad):
    f = HistogramFilter(Grid(n=6), RssiSensor())
    before = f.log_joint.copy()
    with pytest.raises(ValueError, match="rssi"):
        f.update(bad, Pose(10.0, 10.0))
    assert np.array_equal(f.log_joint, before)


def test_rssi_square_likelihood_against_the_scalar_model(rng):
    sensor = RssiSensor(sigma_db=3.0, p0_levels=3)
    north, east = rng.uniform(0, 50, 40), rng.uniform(0, 50, 40)
    size = rng.uniform(0.5, 15, 40)
    pose = Pose(*rng.uniform(0, 50, 2))
    for z in (-100.0, -55.0, -12.0):
        got = sensor.log_likelihood_square(z, pose, north, east, size)
        centre = sensor.log_likelihood_at(z, pose, north, east)
        for k in range(40):
            want = scalar_square_likelihood(sensor, z, pose, north[k], east[k], size[k])
            assert got[k] == pytest.approx(math.log(want), rel=1e-12)
            want = scalar_likelihood(sensor, z, pose, north[k], east[k])
            assert centre[k] == pytest.approx(math.log(want), rel=1e-12)


def test_the_transmit_power_is_learnt(rng):
    sensor = RssiSensor()
    truth = RssiSensor(true_p0_dbm=-25.0)
    f = HistogramFilter(Grid(), sensor, outside_prior=0.1, absent_prior=0.1, outlier_weight=0.05,
                        noise_levels=None, subdivision=2, squares=True)
    target = (80.0, 120.0)
    for _ in range(80):
        pose = Pose(*rng.uniform(0, 200, 2))
        f.update(truth.sample(pose, target, rng), pose)
    power = f.power_posterior()
    assert sensor.p0_grid_dbm[int(np.argmax(power))] == -25.0 and power.max() > 0.9
    e = f.estimate()
    assert e.status == "located" and math.hypot(e.mean_north_m - 80, e.mean_east_m - 120) < 10


def test_uniform_rssi_readings_are_found_absent(rng):
    sensor = RssiSensor()
    f = HistogramFilter(Grid(), sensor, outside_prior=0.1, absent_prior=0.1,
                        outlier_weight=0.05, noise_levels=None)
    for _ in range(80):
        f.update(float(rng.uniform(sensor.z_min_dbm, sensor.z_max_dbm)),
                 Pose(*rng.uniform(0, 200, 2)))
    e = f.estimate()
    assert e.status == "absent" and e.p_absent > 0.9, e


def test_rssi_state_round_trip_and_set_belief(rng):
    sensor = RssiSensor(p0_levels=4)
    f = HistogramFilter(Grid(n=8), sensor, **OPEN)
    f.update(-70.0, Pose(10.0, 10.0))
    g = HistogramFilter(Grid(n=8), sensor, **OPEN)
    g.set_state(f.log_joint, f.log_absent)
    assert np.array_equal(g.log_joint, f.log_joint)
    assert np.array_equal(g.power_posterior(), f.power_posterior())
    b = np.zeros((8, 8))
    b[2, 5] = 1.0
    g.set_belief(b)
    assert g.belief[2, 5] == pytest.approx(1.0)
    assert np.allclose(g.power_posterior(), 0.25) and np.allclose(g.noise_posterior(), 0.5)
