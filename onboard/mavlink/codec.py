"""MAVLink <-> SI codec: every unit scaling between MAVLink's integers and the service lives here.

Inside the service: metres, seconds, degrees, NED. MAVLink: 1e-7 degrees, millimetres,
centimetres per second, centidegrees, radians, milliseconds since boot.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from onboard.radio.wire import Reading, debug_vect_fields, reading_from_debug_vect

# Position and yaw only: ignore velocity, acceleration and yaw rate (0x09F8,
# docs/conventions.md §8).
POSITION_YAW_TYPEMASK = (
    mavlink.POSITION_TARGET_TYPEMASK_VX_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_VY_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_VZ_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_AX_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_AY_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_AZ_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
)

ARDUPILOT_COPTER_MODES = {
    0: "STABILIZE", 1: "ACRO", 2: "ALT_HOLD", 3: "AUTO", 4: "GUIDED", 5: "LOITER", 6: "RTL",
    7: "CIRCLE", 9: "LAND", 11: "DRIFT", 13: "SPORT", 14: "FLIP", 15: "AUTOTUNE", 16: "POSHOLD",
    17: "BRAKE", 18: "THROW", 19: "AVOID_ADSB", 20: "GUIDED_NOGPS", 21: "SMART_RTL",
}  # fmt: skip
ARDUPILOT_GUIDED = 4
PX4_MAIN_MODES = {1: "MANUAL", 2: "ALTCTL", 3: "POSCTL", 4: "AUTO", 5: "ACRO", 6: "OFFBOARD",
                  7: "STABILIZED", 8: "RATTITUDE"}  # fmt: skip
PX4_AUTO_SUB_MODES = {1: "READY", 2: "TAKEOFF", 3: "LOITER", 4: "MISSION", 5: "RTL", 6: "LAND"}
PX4_OFFBOARD_MAIN = 6

# EKF_STATUS_REPORT flags a position controller needs.
EKF_REQUIRED = mavlink.EKF_ATTITUDE | mavlink.EKF_VELOCITY_HORIZ | mavlink.EKF_POS_HORIZ_ABS
# The same for PX4's ESTIMATOR_STATUS (ESTIMATOR_STATUS_FLAGS).
ESTIMATOR_REQUIRED = (
    mavlink.ESTIMATOR_ATTITUDE | mavlink.ESTIMATOR_VELOCITY_HORIZ | mavlink.ESTIMATOR_POS_HORIZ_ABS
)


def estimator_healthy(kind: str, flags: int) -> bool:
    """EKF_STATUS_REPORT or ESTIMATOR_STATUS flags: a horizontal position to steer by."""
    if kind == "ESTIMATOR_STATUS":
        return (flags & ESTIMATOR_REQUIRED) == ESTIMATOR_REQUIRED
    return (flags & EKF_REQUIRED) == EKF_REQUIRED and not flags & mavlink.EKF_UNINITIALIZED


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """PX4 packs its mode as main_mode << 16 | sub_mode << 24 in ``custom_mode``."""
    return (main << 16) | (sub << 24)


def mode_name(autopilot: int, custom_mode: int) -> str:
    if autopilot == mavlink.MAV_AUTOPILOT_PX4:
        main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
        name = PX4_MAIN_MODES.get(main, f"MAIN{main}")
        if main == 4:
            name += "." + PX4_AUTO_SUB_MODES.get(sub, f"SUB{sub}")
        return name
    return ARDUPILOT_COPTER_MODES.get(custom_mode, f"MODE{custom_mode}")


def is_guided(autopilot: int, custom_mode: int) -> bool:
    """GUIDED on ArduPilot Copter, OFFBOARD on PX4."""
    if autopilot == mavlink.MAV_AUTOPILOT_PX4:
        return (custom_mode >> 16) & 0xFF == PX4_OFFBOARD_MAIN
    return custom_mode == ARDUPILOT_GUIDED


@dataclass(frozen=True)
class Heartbeat:
    autopilot: int
    vehicle_type: int
    custom_mode: int
    armed: bool
    system_status: int

    @property
    def mode(self) -> str:
        return mode_name(self.autopilot, self.custom_mode)

    @property
    def guided(self) -> bool:
        return is_guided(self.autopilot, self.custom_mode)


@dataclass(frozen=True)
class GlobalPosition:
    """GLOBAL_POSITION_INT in SI: degrees, metres AMSL and above home, m/s NED, heading deg."""

    time_boot_ms: int
    lat_deg: float
    lon_deg: float
    alt_m: float
    relative_alt_m: float
    vn_mps: float
    ve_mps: float
    vd_mps: float
    heading_deg: float | None


@dataclass(frozen=True)
class Attitude:
    time_boot_ms: int
    roll_deg: float
    pitch_deg: float
    yaw_deg: float


def decode_heartbeat(msg) -> Heartbeat:
    return Heartbeat(
        autopilot=msg.autopilot,
        vehicle_type=msg.type,
        custom_mode=msg.custom_mode,
        armed=bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED),
        system_status=msg.system_status,
    )


def decode_global_position(msg) -> GlobalPosition:
    return GlobalPosition(
        time_boot_ms=msg.time_boot_ms,
        lat_deg=msg.lat * 1e-7,
        lon_deg=msg.lon * 1e-7,
        alt_m=msg.alt * 1e-3,
        relative_alt_m=msg.relative_alt * 1e-3,
        vn_mps=msg.vx * 1e-2,
        ve_mps=msg.vy * 1e-2,
        vd_mps=msg.vz * 1e-2,
        heading_deg=None if msg.hdg == 65535 else msg.hdg * 1e-2,
    )


def decode_attitude(msg) -> Attitude:
    return Attitude(
        time_boot_ms=msg.time_boot_ms,
        roll_deg=math.degrees(msg.roll),
        pitch_deg=math.degrees(msg.pitch),
        yaw_deg=math.degrees(msg.yaw) % 360.0,
    )


def decode_home(msg) -> tuple[float, float, float]:
    """HOME_POSITION or GPS_GLOBAL_ORIGIN -> (lat_deg, lon_deg, alt_m AMSL)."""
    return msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3


def encode_position_target_global(
    mav, time_boot_ms: int, target_system: int, target_component: int,
    lat_deg: float, lon_deg: float, relative_alt_m: float, yaw_deg: float,
):  # fmt: skip
    """SET_POSITION_TARGET_GLOBAL_INT, relative altitude frame, position and yaw only."""
    return mav.set_position_target_global_int_encode(
        int(time_boot_ms) & 0xFFFFFFFF,
        target_system,
        target_component,
        mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
        POSITION_YAW_TYPEMASK,
        int(round(lat_deg * 1e7)),
        int(round(lon_deg * 1e7)),
        float(relative_alt_m),
        0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
        math.radians(((yaw_deg + 180.0) % 360.0) - 180.0),
        0.0,
    )  # fmt: skip


def encode_reading(mav, reading: Reading):
    """The DEBUG_VECT that carries a radio reading (see onboard.radio.wire)."""
    name, t_us, x, y, z = debug_vect_fields(reading)
    return mav.debug_vect_encode(name.encode(), t_us, x, y, z)


def decode_reading(msg) -> Reading | None:
    """The reading in a DEBUG_VECT, or None for somebody else's DEBUG_VECT (``WireError``
    for one of ours with a bad channel)."""
    name = msg.name.decode(errors="replace") if isinstance(msg.name, bytes) else msg.name
    return reading_from_debug_vect(name, msg.time_usec, msg.x, msg.y, msg.z)


def encode_named_float(mav, time_boot_ms: int, name: str, value: float):
    return mav.named_value_float_encode(int(time_boot_ms) & 0xFFFFFFFF, name.encode()[:10], value)


def encode_named_int(mav, time_boot_ms: int, name: str, value: int):
    return mav.named_value_int_encode(int(time_boot_ms) & 0xFFFFFFFF, name.encode()[:10],
                                      int(value))


def encode_statustext(mav, text: str, severity: int = mavlink.MAV_SEVERITY_INFO):
    return mav.statustext_encode(severity, text.encode()[:50])


def encode_message_interval(mav, target_system: int, target_component: int, msg_id: int, hz: float):
    interval_us = -1 if hz <= 0 else int(1e6 / hz)
    return mav.command_long_encode(
        target_system, target_component, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
        msg_id, interval_us, 0, 0, 0, 0, 0,
    )  # fmt: skip


def encode_command(mav, target_system: int, target_component: int, command: int, *params):
    p = list(params) + [0.0] * (7 - len(params))
    return mav.command_long_encode(target_system, target_component, command, 0, *p)


def is_bad_signature(msg) -> bool:
    """Whether a BAD_DATA message is a frame refused for its signature (unsigned or forged)."""
    return "signature" in str(getattr(msg, "reason", ""))
