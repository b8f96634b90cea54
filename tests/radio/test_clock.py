"""Epoch stamps to boot time: a companion clock that is offset and drifts, TIMESYNC round trips
with uneven link delays, SYSTEM_TIME, reboots."""

import math
import os

import numpy as np
import pytest

os.environ["MAVLINK20"] = "1"

from onboard.mavlink.codec import mavlink  # noqa: E402
from onboard.radio.clock import ClockError, EpochClocks, LinearClockFit  # noqa: E402
from onboard.vehicle import VehicleClock  # noqa: E402

MAV = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)


def timesync(tc1_ns: int, ts1_ns: int):
    return MAV.timesync_encode(tc1_ns, ts1_ns)


class World:
    """True time ``t`` (s); the autopilot's boot clock runs at ``rate`` from zero; the companion's
    epoch clock is offset by ``epoch0_s`` and drifts by ``drift`` (fractional)."""

    def __init__(self, rng, epoch0_s=1.767e9 + 12.345, drift=200e-6, rate=1.0):
        self.rng, self.epoch0_s, self.drift, self.rate = rng, epoch0_s, drift, rate

    def boot_ms(self, t):
        return t * self.rate * 1000.0

    def companion_s(self, t):
        return self.epoch0_s + t * (1.0 + self.drift)

    def round_trip(self, clocks, t):
        """One TIMESYNC exchange leaving at true time t; delays 2-40 ms each way, uneven."""
        clocks._next_request_s = -math.inf
        ts1 = clocks.request_due(self.companion_s(t))
        up, down = self.rng.uniform(0.002, 0.040, 2)
        reply = timesync(int(round(self.boot_ms(t + up) * 1e6)), ts1)
        return clocks.timesync_reply(reply, self.companion_s(t + up + down))


@pytest.mark.parametrize("rate", [1.0, 10.0])  # a real autopilot; a simulator at 10x
def test_a_drifting_offset_companion_clock_is_aligned_to_a_few_ms(rng, rate):
    world = World(rng, rate=rate)
    clocks = EpochClocks(VehicleClock())
    errors = []
    for k in range(600):  # ten minutes of true time, one round trip a second
        t = float(k)
        assert world.round_trip(clocks, t)
        if k >= 5:  # a reading stamped between two round trips
            tr = t + float(rng.uniform(0.0, 1.0))
            boot, sigma = clocks.to_boot_ms(world.companion_s(tr) * 1000.0, "companion")
            errors.append(boot - world.boot_ms(tr))
    errors = np.abs(errors)
    # Unmodelled, the drift alone would be 120 ms off by the end; the asymmetric delays bias a
    # round trip's midpoint by up to 19 ms (half their difference), which the fit averages.
    print(f"rate {rate}: alignment error median {np.median(errors):.2f} ms, "
          f"95 % {np.percentile(errors, 95):.2f} ms, max {errors.max():.2f} ms")
    assert np.median(errors) < 5.0 * rate and errors.max() < 15.0 * rate
    m = clocks.timesync.mapping
    assert m.rate == pytest.approx(rate / (1.0 + world.drift), rel=5e-5)  # the drift to 25 %
    assert 0 < sigma < 10.0 * rate


def test_only_answers_to_our_requests_are_taken():
    clocks = EpochClocks(VehicleClock())
    assert not clocks.timesync_reply(timesync(0, 123), 1.0)  # the autopilot's own request
    assert not clocks.timesync_reply(timesync(5_000_000, 123), 1.0)  # not a ts1 we sent
    ts1 = clocks.request_due(100.0)
    assert clocks.request_due(100.5) is None  # one a second
    assert clocks.timesync_reply(timesync(5_000_000, ts1), 100.01)
    assert not clocks.timesync_reply(timesync(5_000_000, ts1), 100.02)  # a duplicate answer


def test_utc_from_system_time_and_a_reboot_restarts_the_fit(rng):
    clocks = EpochClocks(VehicleClock())
    utc0 = 1.767e12
    with pytest.raises(ClockError, match="utc_unlocked"):
        clocks.to_boot_ms(utc0, "utc")
    clocks.system_time(MAV.system_time_encode(0, 1000))  # no GPS time yet: no pair
    assert clocks.utc.mapping is None
    for k in range(20):
        boot = 5000 + 1000 * k
        clocks.system_time(MAV.system_time_encode(int((utc0 + boot) * 1000), boot))
    got, sigma = clocks.to_boot_ms(utc0 + 20_500.0, "utc")
    assert got == pytest.approx(20_500.0, abs=1.0) and sigma < 2.0
    # The autopilot reboots: its boot clock starts again while UTC goes on.
    for k in range(3):
        boot = 3000 + 1000 * k
        clocks.system_time(MAV.system_time_encode(int((utc0 + 90_000 + boot) * 1000), boot))
    assert clocks.utc.restarts == 1
    assert clocks.to_boot_ms(utc0 + 90_000 + 4_500.0, "utc")[0] == pytest.approx(4_500.0, abs=1)
    with pytest.raises(ClockError, match="utc_stale"):
        clocks.to_boot_ms(utc0 + 90_000 + 5_000 + 61_000.0, "utc")


def test_before_timesync_the_vehicle_clock_stands_in():
    vc = VehicleClock()
    clocks = EpochClocks(vc)
    with pytest.raises(ClockError, match="companion_unlocked"):
        clocks.to_boot_ms(1.767e12, "companion")
    vc.observe(1000.0, 50_000)
    boot, sigma = clocks.to_boot_ms(999_500.0, "companion")  # half a second before that message
    assert boot == pytest.approx(49_500.0) and math.isnan(sigma)


def test_the_line_fit_matches_a_direct_least_squares(rng):
    fit = LinearClockFit(window=32)
    e = np.cumsum(rng.uniform(500, 1500, 40)) + 1.7e12
    b = 3.0 * (e - e[0]) + 777.0 + rng.normal(0, 2.0, e.size)
    u = rng.uniform(1.0, 10.0, e.size)
    for row in zip(e, b, u, strict=True):
        fit.add(*row)
    w = 1.0 / u[-32:] ** 2
    rate, icpt = np.polyfit(e[-32:] - e[-32], b[-32:], 1, w=np.sqrt(w))
    x = e[-1] + 100.0
    # To the stamps' own float64 resolution (2.4e-4 ms at 1.7e12 ms).
    assert fit.predict(x) == pytest.approx(rate * (x - e[-32]) + icpt, abs=2e-3)
