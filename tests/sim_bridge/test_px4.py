"""PX4 flavour: OFFBOARD needs a setpoint stream, and drops to hold when it stops."""

from __future__ import annotations

import time

from conftest import wait_sim

from sim_bridge.flavours import PX4
from sim_bridge.mav import mavlink

OK = mavlink.MAV_RESULT_ACCEPTED
MASK = (mavlink.POSITION_TARGET_TYPEMASK_VX_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_VY_IGNORE
        | mavlink.POSITION_TARGET_TYPEMASK_VZ_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_AX_IGNORE
        | mavlink.POSITION_TARGET_TYPEMASK_AY_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_AZ_IGNORE
        | mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE
        | mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE)
OFFBOARD = PX4.mode("OFFBOARD").custom_mode
LOITER = PX4.mode("AUTO.LOITER").custom_mode


def stream(c, bridge, sim_s: float, rate_hz: float = 10.0, z: float = -5.0) -> int:
    """Send position setpoints at ``rate_hz`` of simulated time; returns the last send time."""
    end = bridge.now_s + sim_s
    next_t = bridge.now_s
    deadline = time.monotonic() + 30.0
    last_ms = 0
    while bridge.now_s < end and time.monotonic() < deadline:
        if bridge.now_s >= next_t:
            c.mav.set_position_target_local_ned_send(0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, MASK,
                                                     0.0, 0.0, z, 0, 0, 0, 0, 0, 0, 0, 0)
            last_ms = int(bridge.now_s * 1000)
            next_t += 1.0 / rate_hz
        c.conn.recv_match(blocking=False)
        time.sleep(0.001)
    return last_ms


def set_offboard(c):
    return c.command(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0)


def test_px4_offboard_needs_stream_and_falls_back_to_hold(make_bridge, client_of):
    bridge = make_bridge(flavour="px4", speedup=5.0)
    c = client_of(bridge)
    hb = c.wait("HEARTBEAT")
    assert hb.autopilot == mavlink.MAV_AUTOPILOT_PX4 and hb.custom_mode == LOITER
    wait_sim(bridge, 1.5)
    assert c.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == OK
    # No stream yet: refused.
    assert set_offboard(c).result == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
    # A 1 Hz stream is not enough either.
    stream(c, bridge, 2.5, rate_hz=1.0)
    assert set_offboard(c).result == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
    stream(c, bridge, 1.0)
    assert set_offboard(c).result == OK
    stream(c, bridge, 6.0)
    pos = c.wait("LOCAL_POSITION_NED")
    assert pos is not None and abs(pos.z + 5.0) < 0.3, "OFFBOARD setpoint not followed"
    last_ms = stream(c, bridge, 0.5)
    hb = c.wait("HEARTBEAT", lambda m: m.get_srcComponent() == 1 and m.custom_mode != OFFBOARD,
                5.0)
    assert hb is not None and hb.custom_mode == LOITER
    ext = c.wait("SYSTEM_TIME")
    assert ext.time_boot_ms - last_ms <= 2500  # 1 s timeout, seen at the next 1 Hz heartbeat
    assert any("offboard" in t.lower() for t in c.texts)
    # Held: still in the air, still armed.
    hb = c.wait("HEARTBEAT", lambda m: m.get_srcComponent() == 1)
    assert hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED


def test_px4_takeoff_uses_amsl_and_goes_to_loiter(make_bridge, client_of):
    bridge = make_bridge(flavour="px4")
    c = client_of(bridge)
    wait_sim(bridge, 1.5)
    assert c.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 594.0).result == (
        mavlink.MAV_RESULT_TEMPORARILY_REJECTED)  # disarmed
    assert c.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == OK
    assert c.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 594.0).result == OK
    m = c.wait("GLOBAL_POSITION_INT", lambda m: m.relative_alt > 9700, 10.0)
    assert m is not None
    hb = c.wait("HEARTBEAT", lambda m: m.custom_mode == LOITER, 5.0)
    assert hb is not None
