"""End-to-end flights over loopback TCP with a pymavlink ground station."""

from __future__ import annotations

import math

import pytest
from conftest import Client, wait_sim

from onboard.geometry import GeoOrigin
from sim_bridge.autopilot import AutopilotConfig
from sim_bridge.mav import mavlink

OK = mavlink.MAV_RESULT_ACCEPTED
TYPEMASK_POSITION_ONLY = (
    mavlink.POSITION_TARGET_TYPEMASK_VX_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_VY_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_VZ_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_AX_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_AY_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_AZ_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
)


def set_mode(c, custom_mode: int, px4_sub: int = 0):
    return c.command(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                     custom_mode, px4_sub)


def take_off(c, bridge, alt_m: float = 10.0):
    wait_sim(bridge, 1.5)
    assert set_mode(c, 4).result == OK
    assert c.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == OK
    assert c.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, alt_m).result == OK
    m = c.wait("GLOBAL_POSITION_INT", lambda m: m.relative_alt > (alt_m - 0.3) * 1000, 10.0)
    assert m is not None, "takeoff never reached altitude"
    return m


@pytest.mark.parametrize("frame", ["local_ned", "global_relative_alt_int"])
def test_guided_flight_to_target_50m_arrives_within_speed_limit_time(make_bridge, client_of,
                                                                     frame):
    bridge = make_bridge()
    c = client_of(bridge)
    take_off(c, bridge)
    hb = c.wait("HEARTBEAT", lambda m: m.get_srcComponent() == 1)
    assert hb.custom_mode == 4 and hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    start = c.wait("LOCAL_POSITION_NED")
    target = (start.x + 30.0, start.y + 40.0, -10.0)  # 50 m away horizontally
    if frame == "local_ned":
        c.mav.set_position_target_local_ned_send(0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED,
                                                 TYPEMASK_POSITION_ONLY, *target, 0, 0, 0, 0, 0,
                                                 0, math.radians(90), 0)
    else:
        home = bridge.config.autopilot.home
        lat, lon, _ = home.ned_to_geodetic(target[0], target[1])
        c.mav.set_position_target_global_int_send(
            0, 1, 1, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, TYPEMASK_POSITION_ONLY,
            int(round(float(lat) * 1e7)), int(round(float(lon) * 1e7)), 10.0, 0, 0, 0, 0, 0, 0,
            math.radians(90), 0)
    t0_ms = c.wait("LOCAL_POSITION_NED").time_boot_ms
    max_speed = 0.0
    arrived = None
    for _ in range(400):
        m = c.wait("LOCAL_POSITION_NED", timeout_s=2.0)
        assert m is not None
        max_speed = max(max_speed, math.hypot(m.vx, m.vy))
        if math.hypot(m.x - target[0], m.y - target[1]) < 1.0:
            arrived = m
            break
    assert arrived is not None, "never arrived"
    flight_s = (arrived.time_boot_ms - t0_ms) / 1000.0
    # 50 m at 5 m/s is 10 s; accelerating and braking at 2.5 m/s^2 adds 2 s; final approach
    # under the position gain and telemetry quantisation add the rest.
    assert 50.0 / 5.0 - 0.5 < flight_s < 50.0 / 5.0 + 5.0 / 2.5 + 3.0
    assert max_speed <= 5.0 + 0.05
    assert abs(arrived.z - target[2]) < 0.5
    att = c.wait("ATTITUDE", lambda m: abs(m.yaw - math.radians(90)) < 0.05, 5.0)
    assert att is not None, "yaw target not honoured"


def test_targets_ignored_outside_guided(make_bridge, client_of):
    bridge = make_bridge()
    c = client_of(bridge)
    take_off(c, bridge)
    assert set_mode(c, 5).result == OK  # LOITER
    here = c.wait("LOCAL_POSITION_NED")
    c.mav.set_position_target_local_ned_send(0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED,
                                             TYPEMASK_POSITION_ONLY, here.x + 40, here.y, -10,
                                             0, 0, 0, 0, 0, 0, 0, 0)
    wait_sim(bridge, bridge.now_s + 4.0)
    later = c.wait("LOCAL_POSITION_NED")
    assert math.hypot(later.x - here.x, later.y - here.y) < 0.5


def test_velocity_target_and_type_mask(make_bridge, client_of):
    bridge = make_bridge()
    c = client_of(bridge)
    take_off(c, bridge)
    mask = (mavlink.POSITION_TARGET_TYPEMASK_X_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_Y_IGNORE
            | mavlink.POSITION_TARGET_TYPEMASK_Z_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_AX_IGNORE
            | mavlink.POSITION_TARGET_TYPEMASK_AY_IGNORE
            | mavlink.POSITION_TARGET_TYPEMASK_AZ_IGNORE
            | mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE
            | mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE)
    c.mav.set_position_target_local_ned_send(0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, mask,
                                             0, 0, 0, 0.0, 2.0, 0, 0, 0, 0, 0, 0)
    m = c.wait("LOCAL_POSITION_NED", lambda m: abs(m.vy - 2.0) < 0.05, 5.0)
    assert m is not None and abs(m.vx) < 0.05
    # ArduPilot stops a velocity command after 3 s without a new one.
    stopped = c.wait("LOCAL_POSITION_NED", lambda m: math.hypot(m.vx, m.vy) < 0.05, 10.0)
    assert stopped is not None and stopped.time_boot_ms > m.time_boot_ms + 2500


def test_refusals_are_acked(make_bridge, client_of):
    bridge = make_bridge(autopilot=AutopilotConfig(ahrs_ready_s=0.5, gps_fix_s=1000.0))
    c = client_of(bridge)
    wait_sim(bridge, 1.0)
    failed = mavlink.MAV_RESULT_FAILED
    # GUIDED needs a position: refused while there is no fix.
    assert set_mode(c, 4).result == failed
    # Takeoff while disarmed.
    assert c.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 10).result == failed
    # Arming is fine in STABILIZE without GPS, but takeoff is not (not GUIDED, no position).
    assert c.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == OK
    assert c.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 10).result == failed
    assert c.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0).result == OK
    # AUTO with no mission, unknown custom mode, unknown command.
    assert set_mode(c, 3).result == failed
    assert set_mode(c, 99).result == failed
    assert c.command(mavlink.MAV_CMD_DO_DIGICAM_CONTROL).result == mavlink.MAV_RESULT_UNSUPPORTED
    # LAND is not an armable mode.
    assert set_mode(c, 9).result == OK
    assert c.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == failed


def test_arming_refused_while_not_ready(make_bridge, client_of):
    bridge = make_bridge(autopilot=AutopilotConfig(ahrs_ready_s=1000.0, gps_fix_s=1000.0))
    c = client_of(bridge)
    ack = c.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert ack.result == mavlink.MAV_RESULT_FAILED
    assert any(t.startswith("PreArm") and "AHRS" in t for t in c.texts)
    # The documented force-arm magic overrides the checks, as on ArduPilot.
    assert c.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, 21196).result == OK


def test_takeoff_outside_guided_and_disarm_in_flight_refused(make_bridge, client_of):
    bridge = make_bridge()
    c = client_of(bridge)
    wait_sim(bridge, 1.5)
    assert c.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == OK  # STABILIZE
    assert c.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 10).result == (
        mavlink.MAV_RESULT_FAILED)
    assert c.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0).result == OK
    take_off(c, bridge, 5.0)
    assert c.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0).result == mavlink.MAV_RESULT_FAILED
    # LAND: descends, touches down, disarms by itself.
    assert set_mode(c, 9).result == OK
    hb = c.wait("HEARTBEAT", lambda m: m.get_srcComponent() == 1 and not
                m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED, 15.0)
    assert hb is not None
    assert c.wait("GLOBAL_POSITION_INT").relative_alt < 50


def test_set_mode_message_is_acked_like_ardupilot(make_bridge, client_of):
    bridge = make_bridge()
    c = client_of(bridge)
    wait_sim(bridge, 1.5)
    c.mav.set_mode_send(1, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 5)
    ack = c.wait("COMMAND_ACK", lambda m: m.command == mavlink.MAVLINK_MSG_ID_SET_MODE)
    assert ack is not None and ack.result == OK
    assert c.wait("HEARTBEAT", lambda m: m.custom_mode == 5) is not None


def test_message_intervals_honoured(make_bridge, client_of):
    bridge = make_bridge()
    c = client_of(bridge)
    wait_sim(bridge, 1.5)
    gpi = mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
    assert c.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, gpi, 50_000).result == OK  # 20 Hz
    assert c.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_ATTITUDE,
                     -1).result == OK
    c.wait("GLOBAL_POSITION_INT")
    msgs = c.collect(["GLOBAL_POSITION_INT", "ATTITUDE", "HEARTBEAT"], 5.0, bridge)
    t = sorted({m.time_boot_ms for m in msgs if m.get_type() == "GLOBAL_POSITION_INT"})
    gaps = [b - a for a, b in zip(t, t[1:], strict=False)]
    assert len(t) > 60 and max(abs(g - 50) for g in gaps) <= 10
    assert sum(m.get_type() == "ATTITUDE" for m in msgs) <= 1  # one may be in flight
    assert 3 <= sum(m.get_type() == "HEARTBEAT" for m in msgs) <= 7
    # GET_MESSAGE_INTERVAL, 0 restores the default, REQUEST_MESSAGE gets one on demand.
    assert c.command(mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, gpi).result == OK
    mi = c.conn.messages.get("MESSAGE_INTERVAL")  # sent just before the ACK
    assert mi.message_id == gpi and mi.interval_us == 50_000
    assert c.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, gpi, 0).result == OK
    assert c.command(mavlink.MAV_CMD_REQUEST_MESSAGE,
                     mavlink.MAVLINK_MSG_ID_HOME_POSITION).result == OK
    home = c.conn.messages.get("HOME_POSITION")
    ref = bridge.config.autopilot.home
    assert home.latitude == round(ref.lat_deg * 1e7) and home.longitude == round(ref.lon_deg * 1e7)
    assert c.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 424242).result == mavlink.MAV_RESULT_FAILED


def test_an_ardupilot_link_is_silent_until_asked(make_bridge, client_of):
    """ArduPilot's stream rates default to zero: HEARTBEAT (and STATUSTEXT) only."""
    bridge = make_bridge(listen=("tcp:127.0.0.1:0", "tcp:127.0.0.1:0"))
    c = client_of(bridge, streams=False)
    wait_sim(bridge, 1.5)
    msgs = c.collect(["HEARTBEAT", "GLOBAL_POSITION_INT", "ATTITUDE", "SYS_STATUS",
                      "EKF_STATUS_REPORT"], 10.0, bridge)  # fmt: skip
    assert {m.get_type() for m in msgs} == {"HEARTBEAT"}
    assert 8 <= len(msgs) <= 12
    # Rates belong to the link that asked: the other port stays silent.
    other = bridge.hub.addresses()[1][1]
    c2 = Client(f"tcp:{other[0]}:{other[1]}")
    try:
        assert c2.wait("HEARTBEAT") is not None
        c.ask_for_streams({"ATTITUDE": 0.1})
        assert c.wait("ATTITUDE") is not None
        assert not [m for m in c2.collect("ATTITUDE", 3.0, bridge)]
    finally:
        c2.close()
    # REQUEST_DATA_STREAM, as MAVProxy and old ground stations ask.
    c.mav.request_data_stream_send(1, 1, mavlink.MAV_DATA_STREAM_POSITION, 4, 1)
    assert c.wait("GLOBAL_POSITION_INT") is not None


@pytest.mark.parametrize("flavour,free", [("px4", False), ("ardupilot", True)],
                         ids=["px4-streams-by-default", "ardupilot-free-streams"])
def test_default_rates_and_origin(make_bridge, client_of, flavour, free):
    bridge = make_bridge(flavour=flavour, free_streams=free)
    c = client_of(bridge, streams=False)
    wait_sim(bridge, 1.5)
    kinds = ["HEARTBEAT", "GLOBAL_POSITION_INT", "ATTITUDE", "SYS_STATUS", "EXTENDED_SYS_STATE",
             "GPS_GLOBAL_ORIGIN", "LOCAL_POSITION_NED", "EKF_STATUS_REPORT", "ESTIMATOR_STATUS"]
    msgs = c.collect(kinds, 10.0, bridge)
    count = {k: sum(m.get_type() == k for m in msgs) for k in kinds}
    assert 8 <= count["HEARTBEAT"] <= 12
    assert 30 <= count["GLOBAL_POSITION_INT"] <= 50
    assert 80 <= count["ATTITUDE"] <= 120
    assert 15 <= count["SYS_STATUS"] <= 25
    assert 8 <= count["EXTENDED_SYS_STATE"] <= 12
    if flavour == "px4":
        assert 4 <= count["ESTIMATOR_STATUS"] <= 6 and count["EKF_STATUS_REPORT"] == 0
    else:
        assert 15 <= count["EKF_STATUS_REPORT"] <= 25 and count["ESTIMATOR_STATUS"] == 0
    assert count["GPS_GLOBAL_ORIGIN"] >= 1
    origin = next(m for m in msgs if m.get_type() == "GPS_GLOBAL_ORIGIN")
    g = GeoOrigin(origin.latitude * 1e-7, origin.longitude * 1e-7, origin.altitude * 1e-3)
    assert g == GeoOrigin(round(bridge.config.autopilot.home.lat_deg * 1e7) * 1e-7,
                          round(bridge.config.autopilot.home.lon_deg * 1e7) * 1e-7, 584.0)


def test_withheld_messages_are_refused(make_bridge, client_of):
    bridge = make_bridge(autopilot=AutopilotConfig(ahrs_ready_s=0.5, gps_fix_s=1.0,
                                                   withheld=("EKF_STATUS_REPORT",)))
    c = client_of(bridge, streams=False)
    ekf = mavlink.MAVLINK_MSG_ID_EKF_STATUS_REPORT
    ack = c.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, ekf, 100_000)
    assert ack.result == mavlink.MAV_RESULT_FAILED
    assert c.command(mavlink.MAV_CMD_REQUEST_MESSAGE, ekf).result == mavlink.MAV_RESULT_FAILED
    c.mav.request_data_stream_send(1, 1, mavlink.MAV_DATA_STREAM_EXTRA3, 4, 1)
    assert not c.collect("EKF_STATUS_REPORT", 3.0, bridge)


def test_several_clients_and_routing(make_bridge, client_of):
    bridge = make_bridge()
    gcs = client_of(bridge)
    companion = client_of(bridge, source_system=1, source_component=191)
    companion.mav.statustext_send(mavlink.MAV_SEVERITY_INFO, b"hello from companion")
    m = gcs.wait("STATUSTEXT", lambda m: m.text.startswith("hello from"), 5.0)
    assert m is not None and m.get_srcComponent() == 191
    # Both clients get telemetry and acks go only to the one that asked.
    assert companion.command(mavlink.MAV_CMD_REQUEST_MESSAGE,
                             mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION).result == OK
    assert gcs.wait("GLOBAL_POSITION_INT") is not None
