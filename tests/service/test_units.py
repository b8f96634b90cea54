"""Engagement, vehicle tracking and the MAVLink codec, without sockets."""

import math
import os

import numpy as np
import pytest

os.environ["MAVLINK20"] = "1"

from onboard.engagement import Conditions, Engagement, State  # noqa: E402
from onboard.geometry import GeoOrigin  # noqa: E402
from onboard.mavlink import codec  # noqa: E402
from onboard.mavlink.codec import mavlink  # noqa: E402
from onboard.vehicle import PoseRejected, VehicleTracker  # noqa: E402

OK = dict(vehicle_known=True, armed=True, airborne=True, guided=True, position_fresh=True,
          health=())  # fmt: skip


def cond(**kw):
    return Conditions(**{**OK, **kw})


def test_engagement_happy_path_and_latch():
    e = Engagement()
    assert e.update(cond(position_fresh=False)) is None and e.state == State.WAITING
    assert e.update(cond(guided=False)).new == State.READY
    assert e.update(cond(guided=False)) is None
    assert e.update(cond()).new == State.ENGAGED and e.commanding
    t = e.update(cond(guided=False))
    assert t.new == State.DISENGAGED and "not in guided mode" in t.reason and not e.commanding
    # Back in guided, but never seen out of it since the latch: no. Out, then in: yes.
    e2 = Engagement()
    e2.update(cond(guided=False))
    e2.update(cond())
    e2.update(cond(position_fresh=False))
    assert e2.state == State.DISENGAGED
    assert e2.update(cond()) is None and e2.state == State.DISENGAGED  # still guided: latched
    assert e2.update(cond(guided=False)) is None
    assert e2.update(cond()).new == State.ENGAGED


@pytest.mark.parametrize(
    "broken,reason",
    [("armed", "disarmed"), ("airborne", "not airborne"), ("position_fresh", "stale position"),
     ("health", "no EKF_STATUS_REPORT"), ("vehicle_known", "heartbeat")],
)  # fmt: skip
def test_every_blocker_disengages(broken, reason):
    e = Engagement()
    e.update(cond(guided=False))
    e.update(cond())
    t = e.update(cond(**{broken: ("no EKF_STATUS_REPORT",) if broken == "health" else False}))
    assert t.new == State.DISENGAGED and reason in t.reason


def _encoder():
    return mavlink.MAVLink(None, srcSystem=1, srcComponent=1)


def _parse(msg, enc):
    buf = msg.pack(enc)
    parser = mavlink.MAVLink(None)
    return parser.parse_char(bytearray(buf))


def test_position_target_codec_round_trip():
    enc = _encoder()
    msg = codec.encode_position_target_global(
        enc, 12345, 1, 1, -35.3612345, 149.1654321, 30.0, 270.0
    )
    got = _parse(msg, enc)
    assert got.get_type() == "SET_POSITION_TARGET_GLOBAL_INT"
    assert got.type_mask == 0x09F8 == codec.POSITION_YAW_TYPEMASK
    assert got.coordinate_frame == mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
    assert got.lat_int == -353612345 and got.lon_int == 1491654321 and got.alt == 30.0
    assert got.yaw == pytest.approx(math.radians(-90.0))


def test_telemetry_decoding_units():
    enc = _encoder()
    gpi = _parse(enc.global_position_int_encode(5000, -353632610, 1491652300, 614000, 30000,
                                                 250, -100, 5, 27000), enc)  # fmt: skip
    p = codec.decode_global_position(gpi)
    assert (p.lat_deg, p.lon_deg) == pytest.approx((-35.363261, 149.16523))
    assert (p.alt_m, p.relative_alt_m, p.vn_mps, p.ve_mps, p.heading_deg) == pytest.approx(
        (614.0, 30.0, 2.5, -1.0, 270.0)
    )
    att = codec.decode_attitude(
        _parse(enc.attitude_encode(10, 0.1, 0.0, -math.pi / 2, 0, 0, 0), enc)
    )
    assert att.yaw_deg == pytest.approx(270.0)
    hb = codec.decode_heartbeat(
        _parse(
            enc.heartbeat_encode(
                mavlink.MAV_TYPE_QUADROTOR,
                mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                mavlink.MAV_MODE_FLAG_SAFETY_ARMED | mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                4,
                4,
            ),
            enc,
        )
    )
    assert hb.armed and hb.guided and hb.mode == "GUIDED"
    px4 = codec.Heartbeat(mavlink.MAV_AUTOPILOT_PX4, 2, codec.px4_custom_mode(6), True, 4)
    assert px4.guided and px4.mode == "OFFBOARD"
    loiter = codec.Heartbeat(mavlink.MAV_AUTOPILOT_PX4, 2, codec.px4_custom_mode(4, 3), True, 4)
    assert not loiter.guided and loiter.mode == "AUTO.LOITER"


def _tracker_with_track():
    origin = GeoOrigin(-35.363261, 149.16523, 584.0)
    tr = VehicleTracker(origin, max_age_ms=2000, future_ms=500, max_speed_mps=500.0)  # 100 m/s
    enc = _encoder()
    tr.handle(_parse(enc.heartbeat_encode(2, 3, 0, 4, 4), enc), 0.0)
    for k in range(11):  # north 0 -> 100 m over 1 s, yaw 350 -> 10 deg
        t = 1000 + 100 * k
        lat, lon, _ = origin.ned_to_geodetic(10.0 * k, 50.0)
        msg = enc.global_position_int_encode(
            t, int(round(float(lat) * 1e7)), int(round(float(lon) * 1e7)), 614000, 30000, 0, 0, 0, 0
        )
        tr.handle(_parse(msg, enc), t / 1000)  # fmt: skip
        yaw = math.radians(350 + 2 * k)
        tr.handle(_parse(enc.attitude_encode(t, 0, 0, yaw, 0, 0, 0), enc), t / 1000)
    return tr


def test_pose_interpolation_in_vehicle_time():
    tr = _tracker_with_track()
    p = tr.pose_at(1550)
    assert p.north_m == pytest.approx(55.0, abs=0.02) and p.east_m == pytest.approx(50.0, abs=0.02)
    assert p.yaw_deg == pytest.approx(1.0, abs=1e-4)  # 350 + 11 deg, wrapped (float32 radians)
    assert tr.pose_at(2000).north_m == pytest.approx(100.0, abs=0.02)


@pytest.mark.parametrize(
    "t_ms,reason",
    [(2300, "pending"), (2600, "future"), (500, "outside_history"), (900, "too_old")],
)
def test_pose_rejections(t_ms, reason):
    tr = _tracker_with_track()
    tr.max_age_ms = 1000 if t_ms == 900 else tr.max_age_ms
    with pytest.raises(PoseRejected) as e:
        tr.pose_at(t_ms)
    assert e.value.reason == reason


def test_staleness_uses_vehicle_time_and_link_silence():
    tr = _tracker_with_track()
    assert tr.position_age_ms(2.0) == pytest.approx(0.0)
    enc = _encoder()
    # Attitude keeps coming (GPS lost): the position grows stale on the vehicle's clock.
    tr.handle(_parse(enc.attitude_encode(3500, 0, 0, 0, 0, 0, 0), enc), 3.5)
    assert tr.position_age_ms(3.5) == pytest.approx(1500.0)
    # Nothing at all for 2 s of local time: stale even without vehicle time.
    assert tr.position_age_ms(5.5) >= 2000.0
    assert np.isinf(VehicleTracker(GeoOrigin()).position_age_ms(0.0))


def test_a_pause_of_this_computer_is_not_the_links_silence():
    tr = _tracker_with_track()  # the newest message arrived at local 2.0 s
    for k in range(11):  # the loop runs every 10 ms and hears nothing
        tr.clock.note_tick(2.0 + 0.01 * k)
    assert tr.position_age_ms(2.1) == pytest.approx(100.0)
    # The computer stalls 3 s; the first tick after it comes before the link thread has read.
    assert tr.clock.note_tick(5.1) == pytest.approx(3.0)
    assert tr.position_age_ms(5.1) == pytest.approx(100.0)
    # Nothing comes after it either: the link is judged on the time the loop has listened.
    for k in range(1, 101):
        tr.clock.note_tick(5.1 + 0.01 * k)
    assert tr.position_age_ms(6.1) == pytest.approx(1100.0)
    assert tr.heartbeat_age_ms(6.1) >= 1100.0


def test_pauses_over_and_over_delay_a_dead_links_verdict_by_one_pause_at_most():
    tr = _tracker_with_track()
    tr.clock.note_tick(2.0)
    for k in range(1, 6):  # every run of the loop 0.6 s after the last, nothing heard
        tr.clock.note_tick(2.0 + 0.6 * k)
        assert tr.position_age_ms(2.0 + 0.6 * k) == pytest.approx(600.0 * (k - 1))
    # A brute-force count of the same: listened time is the local time minus the last pause.
    c = VehicleTracker(GeoOrigin()).clock
    rng = np.random.default_rng()
    c.observe(0.0, 0)
    c.note_tick(0.0)
    ticks = np.cumsum(rng.choice([0.01, 0.02, 0.4, 1.5], size=200, p=[0.6, 0.3, 0.07, 0.03]))
    pause = None
    for prev, t in zip(np.concatenate([[0.0], ticks[:-1]]), ticks, strict=True):
        c.note_tick(float(t))
        if t - prev > c.LOOP_PAUSE_S:
            pause = (prev, t)
        expected = t - (0.0 if pause is None else pause[1] - max(pause[0], 0.0))
        assert c.silence_s(float(t)) == pytest.approx(expected)


def test_vehicle_clock_at_a_speed_up_judges_no_jump_while_it_learns_the_rate():
    from onboard.vehicle import VehicleClock

    c = VehicleClock()
    verdicts = [c.observe(0.005 * k, 100 * k) for k in range(400)]  # 20x: 100 ms per 5 ms
    assert set(verdicts) == {"ok"} and c.rate == pytest.approx(20.0, rel=1e-6)
    assert c.observe(2.0, 40_000 + 10**6) == "outlier"  # one wild sample
    assert c.observe(2.005, 40_100) == "ok" and c.latest_ms == 40_100
    assert c.observe(2.010, 500) == "outlier"  # a reboot: the first new sample ...
    assert c.observe(2.015, 600) == "reset"  # ... and the second, which agrees with it
    assert c.latest_ms == 600 and c.resets == 1 and c.outliers == 2


def test_the_latch_clears_only_when_the_vehicle_is_seen_out_of_guided():
    e = Engagement(State.DISENGAGED)  # as resumed after a restart
    assert e.update(cond(vehicle_known=False, guided=False)) is None  # no heartbeat yet
    assert not e.latch_cleared
    assert e.update(cond()) is None and e.state == State.DISENGAGED  # still latched
    e.update(cond(guided=False))
    assert e.latch_cleared and e.update(cond()).new == State.ENGAGED

