"""Asking for telemetry (StreamRequester) and judging the vehicle's health, without sockets."""

import os

import pytest

os.environ["MAVLINK20"] = "1"

from onboard.geometry import GeoOrigin  # noqa: E402
from onboard.mavlink import streams  # noqa: E402
from onboard.mavlink.codec import mavlink  # noqa: E402
from onboard.mavlink.streams import Request, StreamRequester, encode_request  # noqa: E402
from onboard.vehicle import VehicleTracker  # noqa: E402

WANTED = {"HEARTBEAT": 4.0, "GLOBAL_POSITION_INT": 10.0, "EKF_STATUS_REPORT": 2.0,
          "HOME_POSITION": 0.5}  # fmt: skip


def feed(req: StreamRequester, name: str, hz: float, t0_s: float, t1_s: float) -> None:
    """Arrivals of ``name`` at ``hz`` over vehicle time [t0, t1)."""
    k = 0
    while t0_s + k / hz < t1_s:
        req.observe(name, t0_s + k / hz)
        k += 1


def kinds(requests: list[Request]) -> set[tuple[str, int]]:
    return {(r.kind, r.ident) for r in requests}


def test_silent_port_is_asked_at_once_without_a_vehicle_clock():
    req = StreamRequester(WANTED)
    first = req.due(0.0, None)
    assert kinds(first) == {("interval", streams.msg_id(n)) for n in WANTED}
    assert {r.hz for r in first} == set(WANTED.values())
    assert req.due(0.5, None) == []  # backing off, not flooding


def test_only_what_does_not_arrive_at_its_rate_is_asked_again():
    req = StreamRequester(WANTED)
    req.due(0.0, None)
    feed(req, "HEARTBEAT", 4.0, 0.0, 3.0)
    feed(req, "GLOBAL_POSITION_INT", 10.0, 0.0, 3.0)
    feed(req, "EKF_STATUS_REPORT", 0.5, 0.0, 3.0)  # a quarter of the rate asked
    again = req.due(10.0, 3.0)
    names = {r.ident for r in again if r.kind == "interval"}
    assert names == {streams.msg_id("EKF_STATUS_REPORT"), streams.msg_id("HOME_POSITION")}
    assert req.missing(10.0, 3.0, grace_s=3.0) == ["HOME_POSITION"]  # slow is not missing


def test_absent_messages_fall_back_to_data_streams_and_request_message():
    req = StreamRequester(WANTED)
    seen = []
    t = 0.0
    for _ in range(streams.FALLBACK_AFTER + 1):
        seen.append(kinds(req.due(t, None)))
        t += streams.MAX_RETRY_S + 1.0
    assert all(("data_stream", mavlink.MAV_DATA_STREAM_POSITION) not in k for k in seen[:-1])
    last = seen[-1]
    assert ("data_stream", mavlink.MAV_DATA_STREAM_POSITION) in last
    assert ("data_stream", mavlink.MAV_DATA_STREAM_EXTRA3) in last
    assert ("request_message", streams.msg_id("HOME_POSITION")) in last
    assert ("request_message", streams.msg_id("HEARTBEAT")) not in last  # always 1 Hz anyway


def test_unsupported_set_message_interval_means_old_firmware():
    req = StreamRequester(WANTED)
    req.due(0.0, None)
    req.on_ack(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAV_RESULT_UNSUPPORTED)
    again = req.due(streams.MAX_RETRY_S + 1.0, None)
    assert again and all(r.kind != "interval" for r in again)
    assert ("data_stream", mavlink.MAV_DATA_STREAM_POSITION) in kinds(again)
    px4 = StreamRequester(WANTED, use_data_streams=False)
    for k in range(streams.FALLBACK_AFTER + 2):
        assert all(r.kind == "interval" for r in px4.due(k * 20.0, None))


def test_a_slow_stream_settles_then_a_stopped_one_is_asked_again():
    req = StreamRequester({"ATTITUDE": 10.0})
    t = 0.0
    for _ in range(streams.SETTLE_AFTER):
        assert req.due(t, t)
        feed(req, "ATTITUDE", 2.0, t, t + streams.MAX_RETRY_S + 1.0)
        t += streams.MAX_RETRY_S + 1.0
    assert req.due(t, t) == [] and req.slow()["ATTITUDE"][1] == pytest.approx(2.0)
    assert req.due(t + 30.0, t + 30.0) != []  # silent for 30 s: asked again


def test_vehicle_clock_going_back_is_a_reboot():
    req = StreamRequester({"GLOBAL_POSITION_INT": 10.0})
    req.due(0.0, None)
    feed(req, "GLOBAL_POSITION_INT", 10.0, 100.0, 103.0)
    assert req.due(5.0, 103.0) == []
    req.observe("GLOBAL_POSITION_INT", 1.0)  # rebooted: uptime 1 s
    assert req.due(5.1, 1.0) != []


def test_bad_wanted_table_is_refused():
    with pytest.raises(AttributeError):
        StreamRequester({"NO_SUCH_MESSAGE": 1.0})
    with pytest.raises(ValueError, match="ATTITUDE"):
        StreamRequester({"ATTITUDE": 0.0})


@pytest.mark.parametrize("kind", ["interval", "data_stream", "request_message"])
def test_requests_encode_as_mavlink(kind):
    enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=191)
    ident = mavlink.MAV_DATA_STREAM_EXTRA1 if kind == "data_stream" else 33
    msg = encode_request(enc, 7, Request(kind, ident, 2.5))
    parsed = mavlink.MAVLink(None).parse_char(bytearray(msg.pack(enc)))
    assert parsed.target_system == 7 and parsed.target_component == 1
    if kind == "interval":
        assert parsed.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL
        assert (parsed.param1, parsed.param2) == (33, 400000)
    elif kind == "data_stream":
        assert (parsed.req_stream_id, parsed.req_message_rate, parsed.start_stop) == (ident, 3, 1)
    else:
        assert parsed.command == mavlink.MAV_CMD_REQUEST_MESSAGE and parsed.param1 == 33


def _msg(enc, name, *fields):
    m = getattr(enc, f"{name.lower()}_encode")(*fields)
    return mavlink.MAVLink(None).parse_char(bytearray(m.pack(enc)))


EKF_OK = mavlink.EKF_ATTITUDE | mavlink.EKF_VELOCITY_HORIZ | mavlink.EKF_POS_HORIZ_ABS


@pytest.mark.parametrize("autopilot,estimator", [
    (mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, "EKF_STATUS_REPORT"),
    (mavlink.MAV_AUTOPILOT_PX4, "ESTIMATOR_STATUS"),
], ids=["ardupilot", "px4"])  # fmt: skip
def test_missing_or_stale_health_is_a_problem(autopilot, estimator):
    enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    tr = VehicleTracker(GeoOrigin())
    tr.handle(_msg(enc, "HEARTBEAT", 2, autopilot, 0, 0, 4), 0.0)
    tr.handle(_msg(enc, "ATTITUDE", 1000, 0, 0, 0, 0, 0, 0), 1.0)
    assert tr.health_problems(1.0, 3000) == (f"no {estimator}", "no GPS_RAW_INT")

    def report(flags, local_s):
        if estimator == "EKF_STATUS_REPORT":
            tr.handle(_msg(enc, estimator, flags, 0, 0, 0, 0, 0), local_s)
        else:
            tr.handle(_msg(enc, estimator, 0, flags, 0, 0, 0, 0, 0, 0, 0, 0), local_s)

    report(EKF_OK, 1.0)
    tr.handle(_msg(enc, "GPS_RAW_INT", 0, 2, 0, 0, 0, 0, 0, 0, 0, 5), 1.0)
    assert tr.health_problems(1.0, 3000) == ("no 3D GPS fix",)
    tr.handle(_msg(enc, "GPS_RAW_INT", 0, 3, 0, 0, 0, 0, 0, 0, 0, 9), 1.0)
    assert tr.health_problems(1.0, 3000) == ()
    report(mavlink.EKF_ATTITUDE, 1.0)
    assert tr.health_problems(1.0, 3000) == ("bad estimator",)
    report(EKF_OK, 1.0)
    # Attitude goes on, health reports stop: stale on the vehicle's clock.
    tr.handle(_msg(enc, "ATTITUDE", 5000, 0, 0, 0, 0, 0, 0), 5.0)
    assert tr.health_problems(5.0, 3000) == (f"no {estimator}", "no GPS_RAW_INT")
