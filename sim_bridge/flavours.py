"""Autopilot flavours: what ArduPilot Copter and PX4 call their modes and how they differ.

A flavour is data: its HEARTBEAT identity, its mode table (``custom_mode`` encoding and what
each mode does), and the timings and rules that differ between the two firmwares. The
behaviour itself lives in ``sim_bridge.autopilot``.

Mode behaviours (``ModeInfo.kind``):

- ``manual``: pilot sticks centred: hold altitude, horizontal velocity decays to zero.
- ``hold``: hold the current position (LOITER, BRAKE, POSHOLD, AUTO.LOITER).
- ``guided``: follow SET_POSITION_TARGET_* (ArduPilot GUIDED, PX4 OFFBOARD).
- ``takeoff``: climb to the takeoff altitude, then the flavour's ``after_takeoff_mode``.
- ``land``: descend at the landing speed, disarm on the ground.
- ``rtl``: climb to the return altitude, fly home, land.
- ``mission``: no mission is ever loaded, so entering it is refused.
"""

from __future__ import annotations

from dataclasses import dataclass

from sim_bridge.mav import mavlink


@dataclass(frozen=True)
class ModeInfo:
    """One flight mode: its name, ``custom_mode`` value and behaviour."""

    name: str
    custom_mode: int
    kind: str
    needs_position: bool
    allows_arming: bool = True


@dataclass(frozen=True)
class Flavour:
    """Firmware-specific identity, modes and rules (times in seconds, altitudes in metres)."""

    name: str
    autopilot: int
    mav_type: int
    modes: tuple[ModeInfo, ...]
    boot_mode: str
    guided_mode: str
    hold_mode: str
    land_mode: str
    rtl_mode: str
    takeoff_mode: str | None
    after_takeoff_mode: str
    default_takeoff_alt_m: float
    takeoff_param7_is_amsl: bool
    rtl_alt_m: float
    land_speed_mps: float
    landed_disarm_s: float
    idle_disarm_s: float
    guided_takes_off_from_setpoint: bool
    setpoint_stream_min_hz: float
    setpoint_timeout_s: float
    velocity_command_timeout_s: float
    gps_failsafe_mode: str
    gps_failsafe_delay_s: float
    estimator_message: str  # EKF_STATUS_REPORT (ArduPilot) or ESTIMATOR_STATUS (PX4)
    # PX4 streams its telemetry on every link from boot; ArduPilot's stream rates (MAVn_*)
    # default to zero: a link hears HEARTBEAT and STATUSTEXT until its peer asks for more.
    streams_by_default: bool

    def by_name(self, name: str) -> ModeInfo | None:
        key = name.strip().upper()
        for m in self.modes:
            if m.name == key:
                return m
        return None

    def by_custom_mode(self, custom_mode: int) -> ModeInfo | None:
        for m in self.modes:
            if m.custom_mode == int(custom_mode):
                return m
        return None

    def mode(self, name: str) -> ModeInfo:
        m = self.by_name(name)
        if m is None:
            raise ValueError(f"{self.name} has no mode {name!r}; known: {self.mode_names()}")
        return m

    def mode_names(self) -> list[str]:
        return [m.name for m in self.modes]

    def custom_mode_from_command(self, param2: float, param3: float) -> int:
        """``custom_mode`` addressed by MAV_CMD_DO_SET_MODE's param2 (and PX4's param3)."""
        if self.autopilot == mavlink.MAV_AUTOPILOT_PX4:
            return px4_custom_mode(int(param2), int(param3))
        return int(param2)


def px4_custom_mode(main_mode: int, sub_mode: int = 0) -> int:
    """PX4's ``custom_mode``: ``main_mode << 16 | sub_mode << 24`` (px4_custom_mode.h)."""
    return (int(main_mode) << 16) | (int(sub_mode) << 24)


ARDUCOPTER = Flavour(
    name="ardupilot",
    autopilot=mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
    mav_type=mavlink.MAV_TYPE_QUADROTOR,
    modes=(
        ModeInfo("STABILIZE", 0, "manual", False),
        ModeInfo("ACRO", 1, "manual", False),
        ModeInfo("ALT_HOLD", 2, "manual", False),
        ModeInfo("AUTO", 3, "mission", True, allows_arming=False),
        ModeInfo("GUIDED", 4, "guided", True),
        ModeInfo("LOITER", 5, "hold", True),
        ModeInfo("RTL", 6, "rtl", True, allows_arming=False),
        ModeInfo("CIRCLE", 7, "hold", True, allows_arming=False),
        ModeInfo("LAND", 9, "land", False, allows_arming=False),
        ModeInfo("POSHOLD", 16, "hold", True),
        ModeInfo("BRAKE", 17, "hold", True),
        ModeInfo("SMART_RTL", 21, "rtl", True, allows_arming=False),
    ),
    boot_mode="STABILIZE",
    guided_mode="GUIDED",
    hold_mode="LOITER",
    land_mode="LAND",
    rtl_mode="RTL",
    takeoff_mode=None,
    after_takeoff_mode="GUIDED",
    default_takeoff_alt_m=10.0,
    takeoff_param7_is_amsl=False,
    rtl_alt_m=15.0,
    land_speed_mps=0.5,
    landed_disarm_s=1.0,
    idle_disarm_s=10.0,
    guided_takes_off_from_setpoint=False,
    setpoint_stream_min_hz=0.0,
    setpoint_timeout_s=float("inf"),
    velocity_command_timeout_s=3.0,
    gps_failsafe_mode="LAND",
    gps_failsafe_delay_s=1.0,
    estimator_message="EKF_STATUS_REPORT",
    streams_by_default=False,
)

_PX4_MANUAL, _PX4_ALTCTL, _PX4_POSCTL, _PX4_AUTO, _PX4_ACRO, _PX4_OFFBOARD, _PX4_STAB = range(1, 8)

PX4 = Flavour(
    name="px4",
    autopilot=mavlink.MAV_AUTOPILOT_PX4,
    mav_type=mavlink.MAV_TYPE_QUADROTOR,
    modes=(
        ModeInfo("MANUAL", px4_custom_mode(_PX4_MANUAL), "manual", False),
        ModeInfo("ALTCTL", px4_custom_mode(_PX4_ALTCTL), "manual", False),
        ModeInfo("POSCTL", px4_custom_mode(_PX4_POSCTL), "hold", True),
        ModeInfo("AUTO.READY", px4_custom_mode(_PX4_AUTO, 1), "hold", True),
        ModeInfo("AUTO.TAKEOFF", px4_custom_mode(_PX4_AUTO, 2), "takeoff", True),
        ModeInfo("AUTO.LOITER", px4_custom_mode(_PX4_AUTO, 3), "hold", True),
        ModeInfo("AUTO.MISSION", px4_custom_mode(_PX4_AUTO, 4), "mission", True, False),
        ModeInfo("AUTO.RTL", px4_custom_mode(_PX4_AUTO, 5), "rtl", True, allows_arming=False),
        ModeInfo("AUTO.LAND", px4_custom_mode(_PX4_AUTO, 6), "land", False, allows_arming=False),
        ModeInfo("ACRO", px4_custom_mode(_PX4_ACRO), "manual", False),
        ModeInfo("OFFBOARD", px4_custom_mode(_PX4_OFFBOARD), "guided", True),
        ModeInfo("STABILIZED", px4_custom_mode(_PX4_STAB), "manual", False),
    ),
    boot_mode="AUTO.LOITER",
    guided_mode="OFFBOARD",
    hold_mode="AUTO.LOITER",
    land_mode="AUTO.LAND",
    rtl_mode="AUTO.RTL",
    takeoff_mode="AUTO.TAKEOFF",
    after_takeoff_mode="AUTO.LOITER",
    default_takeoff_alt_m=2.5,
    takeoff_param7_is_amsl=True,
    rtl_alt_m=30.0,
    land_speed_mps=0.7,
    landed_disarm_s=2.0,
    idle_disarm_s=10.0,
    guided_takes_off_from_setpoint=True,
    setpoint_stream_min_hz=2.0,
    setpoint_timeout_s=1.0,
    velocity_command_timeout_s=float("inf"),
    gps_failsafe_mode="AUTO.LAND",
    gps_failsafe_delay_s=1.0,
    estimator_message="ESTIMATOR_STATUS",
    streams_by_default=True,
)

FLAVOURS = {"ardupilot": ARDUCOPTER, "px4": PX4}
