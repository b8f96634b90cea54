"""Simulated autopilot: the MAVLink command surface, flight modes, arming and failsafes.

One ``Autopilot`` owns one ``PointMassVehicle``. ``handle`` takes each received message,
``step`` advances modes and physics by one clock step, and ``build`` makes any telemetry
message from the current state. Output goes through two callables handed in: ``broadcast``
(every link) and, per received message, ``reply`` (the link it came from), as ArduPilot
sends COMMAND_ACK only on the channel that carried the command.

Positions: NED metres from home; home is the EKF origin and is set at the first GPS fix.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from onboard.geometry import GeoOrigin
from sim_bridge.clock import sim_utc_ms
from sim_bridge.flavours import FLAVOURS, Flavour, ModeInfo
from sim_bridge.mav import mavlink
from sim_bridge.vehicle import PointMassVehicle, Setpoint, VehicleConfig

FORCE_ARM_MAGIC = 21196
_ALL_POS = (
    mavlink.POSITION_TARGET_TYPEMASK_X_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_Y_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_Z_IGNORE
)
_ALL_VEL = (
    mavlink.POSITION_TARGET_TYPEMASK_VX_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_VY_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_VZ_IGNORE
)
_SENSORS = (
    mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | mavlink.MAV_SYS_STATUS_SENSOR_GPS
    | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | mavlink.MAV_SYS_STATUS_AHRS
    | mavlink.MAV_SYS_STATUS_SENSOR_BATTERY
    | mavlink.MAV_SYS_STATUS_PREARM_CHECK
)
_EKF_GOOD = (
    mavlink.EKF_ATTITUDE
    | mavlink.EKF_VELOCITY_HORIZ
    | mavlink.EKF_VELOCITY_VERT
    | mavlink.EKF_POS_HORIZ_REL
    | mavlink.EKF_POS_HORIZ_ABS
    | mavlink.EKF_POS_VERT_ABS
    | mavlink.EKF_PRED_POS_HORIZ_REL
    | mavlink.EKF_PRED_POS_HORIZ_ABS
)
_EKF_NO_GPS = mavlink.EKF_ATTITUDE | mavlink.EKF_VELOCITY_VERT | mavlink.EKF_POS_VERT_ABS | (
    mavlink.EKF_CONST_POS_MODE
)


@dataclass(frozen=True)
class AutopilotConfig:
    """Identity, home and start-up timing of the simulated autopilot.

    ``home``: latitude/longitude (deg) and altitude AMSL (m) of the take-off point.
    ``ahrs_ready_s``: boot time before anything can arm, s. ``gps_fix_s``: time of the first
    3-D fix (EKF origin and home are set then), s.
    """

    flavour: str = "ardupilot"
    system_id: int = 1
    component_id: int = 1
    home: GeoOrigin = field(default_factory=lambda: GeoOrigin(-35.363261, 149.165230, 584.0))
    home_yaw_deg: float = 0.0
    ahrs_ready_s: float = 2.0
    gps_fix_s: float = 5.0
    satellites: int = 10
    # Messages this autopilot never sends (firmware without them, or a test withholding
    # health data): SET_MESSAGE_INTERVAL and REQUEST_MESSAGE for them fail.
    withheld: tuple[str, ...] = ()

    def __post_init__(self):
        if self.flavour not in FLAVOURS:
            raise ValueError(f"flavour must be one of {sorted(FLAVOURS)}, got {self.flavour!r}")
        for name in ("system_id", "component_id"):
            v = getattr(self, name)
            if not (isinstance(v, int) and 1 <= v <= 255):
                raise ValueError(f"{name} must be an integer in [1, 255], got {v!r}")
        if not (0 <= self.ahrs_ready_s <= self.gps_fix_s):
            raise ValueError(
                f"need 0 <= ahrs_ready_s <= gps_fix_s, got {self.ahrs_ready_s!r}, "
                f"{self.gps_fix_s!r}"
            )


# Telemetry when streaming, seconds between messages (4 Hz streams, ATTITUDE at 10 Hz, 1 Hz
# housekeeping): what PX4 sends on every link from boot, and what an ArduPilot link sends when
# the bridge is told to stream freely. ArduPilot's own default is HEARTBEAT alone.
STREAM_INTERVALS_S = {
    "HEARTBEAT": 1.0,
    "SYS_STATUS": 0.5,
    "SYSTEM_TIME": 1.0,
    "GPS_RAW_INT": 0.5,
    "GLOBAL_POSITION_INT": 0.25,
    "LOCAL_POSITION_NED": 0.25,
    "ATTITUDE": 0.1,
    "VFR_HUD": 0.25,
    "EXTENDED_SYS_STATE": 1.0,
    "HOME_POSITION": 5.0,
    "GPS_GLOBAL_ORIGIN": 5.0,
    "EKF_STATUS_REPORT": 0.5,
    "ESTIMATOR_STATUS": 2.0,
    "BATTERY_STATUS": 1.0,
}
SILENT_INTERVALS_S = {"HEARTBEAT": 1.0}
# ArduPilot REQUEST_DATA_STREAM groups (libraries/GCS_MAVLink, STREAM_*_msgs);
# EXTENDED_SYS_STATE and HOME_POSITION are in none.
DATA_STREAMS = {
    mavlink.MAV_DATA_STREAM_EXTENDED_STATUS: ("SYS_STATUS", "GPS_RAW_INT"),
    mavlink.MAV_DATA_STREAM_POSITION: ("GLOBAL_POSITION_INT", "LOCAL_POSITION_NED"),
    mavlink.MAV_DATA_STREAM_EXTRA1: ("ATTITUDE",),
    mavlink.MAV_DATA_STREAM_EXTRA2: ("VFR_HUD",),
    mavlink.MAV_DATA_STREAM_EXTRA3: ("SYSTEM_TIME", "EKF_STATUS_REPORT", "BATTERY_STATUS"),
}
ON_REQUEST_ONLY = ("AUTOPILOT_VERSION",)


class Autopilot:
    """ArduPilot- or PX4-flavoured flight stack around a point-mass vehicle."""

    def __init__(
        self,
        config: AutopilotConfig,
        vehicle_config: VehicleConfig,
        mav: mavlink.MAVLink,
        broadcast: Callable[[object], None],
    ):
        self.config = config
        self.flavour: Flavour = FLAVOURS[config.flavour]
        self.vehicle = PointMassVehicle(vehicle_config, config.home_yaw_deg)
        self.home = config.home
        self._mav = mav
        self._broadcast = broadcast
        self.t_s = 0.0
        self.boot_s = 0.0  # simulated time of the last (clock) restart: time_boot_ms counts from it
        self.mode: ModeInfo = self.flavour.mode(self.flavour.boot_mode)
        self.armed = False
        self.gps_lost = False
        self._gps_lost_since: float | None = None
        # The receiver's horizontal error (north, east, 0), m, and the accuracy it claims.
        self._gps_error_ned = np.zeros(3)
        self._h_acc_m = 0.0
        self._fix_announced = False
        self._idle_since = 0.0
        self._landed_since: float | None = 0.0
        self._hold_ned: np.ndarray = np.zeros(3)
        self._takeoff_alt_m: float | None = None
        self._rtl_phase = "climb"
        self._target_pos: np.ndarray | None = None
        self._target_vel: np.ndarray | None = None
        self._target_yaw_deg: float | None = None
        self._target_yaw_rate_dps: float | None = None
        self._target_vel_t: float = 0.0
        self._setpoint_times: deque[float] = deque(maxlen=64)
        self._battery_pct = 100.0

    # -- state queries --------------------------------------------------------------------------

    @property
    def time_boot_ms(self) -> int:
        return int(round((self.t_s - self.boot_s) * 1000)) % 2**32

    @property
    def ahrs_ready(self) -> bool:
        return self.t_s >= self.config.ahrs_ready_s

    @property
    def has_fix(self) -> bool:
        return self.t_s >= self.config.gps_fix_s and not self.gps_lost

    @property
    def home_set(self) -> bool:
        return self._fix_announced

    @property
    def position_ok(self) -> bool:
        """The EKF has an absolute horizontal position (fix and origin)."""
        return self.has_fix and self.home_set

    @property
    def in_guided(self) -> bool:
        return self.mode.kind == "guided"

    def custom_mode(self) -> int:
        return self.mode.custom_mode

    def status_text(self, text: str, severity: int = mavlink.MAV_SEVERITY_INFO) -> None:
        self._broadcast(self._mav.statustext_encode(severity, text[:50].encode()))

    # -- mode changes ---------------------------------------------------------------------------

    def _refuse_mode_reason(self, mode: ModeInfo) -> str | None:
        f = self.flavour
        if mode.kind == "mission":
            return "no mission loaded"
        if mode.needs_position and not self.position_ok:
            return "requires position"
        if mode.name == f.guided_mode and f.setpoint_stream_min_hz > 0 and not self._stream_ok():
            return "no offboard setpoint stream"
        if mode.kind == "takeoff" and not self.armed:
            return "not armed"
        return None

    def _stream_ok(self) -> bool:
        """PX4 OFFBOARD entry: setpoints above ``setpoint_stream_min_hz`` over the last second."""
        f = self.flavour
        recent = [t for t in self._setpoint_times if self.t_s - t <= 1.0]
        return (
            len(recent) > f.setpoint_stream_min_hz
            and self.t_s - recent[-1] <= 1.0 / f.setpoint_stream_min_hz
        )

    def request_mode(self, mode: ModeInfo, source: str) -> str | None:
        """Switch mode; returns None on success or the refusal reason."""
        reason = self._refuse_mode_reason(mode)
        if reason is not None:
            if self.flavour.name == "px4":
                self.status_text(f"Switching to {mode.name} is not available: {reason}",
                                 mavlink.MAV_SEVERITY_CRITICAL)
            else:
                self.status_text(f"Flight mode change failed: {reason}",
                                 mavlink.MAV_SEVERITY_WARNING)
            return reason
        self._enter_mode(mode, source)
        return None

    def _enter_mode(self, mode: ModeInfo, source: str) -> None:
        previous = self.mode
        self.mode = mode
        self._hold_ned = self.vehicle.position_ned_m.copy()
        self._rtl_phase = "climb"
        if mode.kind != "guided" or previous.kind != "guided":
            self._takeoff_alt_m = None if mode.kind != "takeoff" else self._takeoff_alt_m
        if mode.kind == "guided" and self.flavour.setpoint_stream_min_hz == 0:
            # ArduPilot GUIDED starts by holding where it is; old targets are gone.
            self._target_pos = None
            self._target_vel = None
            self._target_yaw_deg = None
            self._target_yaw_rate_dps = None
        if previous is not mode:
            self.status_text(f"Mode {mode.name} ({source})")

    def pilot_mode_change(self, name: str) -> None:
        """An RC mode switch: the pilot wins, whatever the mode requires (except position)."""
        mode = self.flavour.mode(name)
        if mode.needs_position and not self.position_ok:
            self.status_text(f"Pilot mode {mode.name} refused: requires position")
            return
        self._enter_mode(mode, "RC")

    # -- arming ---------------------------------------------------------------------------------

    def _arm_refusal(self, force: bool) -> str | None:
        if force:
            return None
        if not self.ahrs_ready:
            return "AHRS not healthy"
        if self.mode.needs_position and not self.position_ok:
            return "Need Position Estimate"
        if not self.mode.allows_arming:
            return "Mode not armable"
        return None

    def arm(self, force: bool = False) -> str | None:
        if self.armed:
            return None
        reason = self._arm_refusal(force)
        if reason is not None:
            prefix = "PreArm" if self.flavour.name == "ardupilot" else "Preflight Fail"
            self.status_text(f"{prefix}: {reason}", mavlink.MAV_SEVERITY_CRITICAL)
            return reason
        self.armed = True
        self._idle_since = self.t_s
        self.status_text("Arming motors" if self.flavour.name == "ardupilot" else
                         "Armed by external command")
        return None

    def disarm(self, force: bool = False, why: str = "") -> str | None:
        if not self.armed:
            return None
        if not self.vehicle.landed and not force:
            self.status_text("Disarm refused: in flight", mavlink.MAV_SEVERITY_WARNING)
            return "in flight"
        self.armed = False
        self._takeoff_alt_m = None
        self.status_text("Disarming motors" + (f" ({why})" if why else ""))
        return None

    # -- takeoff --------------------------------------------------------------------------------

    def takeoff(self, param7_alt_m: float) -> str | None:
        f = self.flavour
        if not self.armed:
            return "not armed"
        if not self.position_ok:
            return "requires position"
        if not self.vehicle.landed:
            return "already flying"
        if f.takeoff_param7_is_amsl:
            alt = (f.default_takeoff_alt_m if not math.isfinite(param7_alt_m)
                   else param7_alt_m - self.home.alt_m)
        else:
            if not self.in_guided:
                return "not in GUIDED"
            alt = param7_alt_m
        if not (math.isfinite(alt) and alt > 0.5):
            return f"bad takeoff altitude {alt!r}"
        self._takeoff_alt_m = float(alt)
        self._hold_ned = self.vehicle.position_ned_m.copy()
        if f.takeoff_mode is not None:
            self._enter_mode(f.mode(f.takeoff_mode), "takeoff")
        self.status_text(f"Takeoff to {alt:.1f} m")
        return None

    # -- position targets -----------------------------------------------------------------------

    def position_target(self, frame: int, mask: int, pos, vel, yaw_rad: float, yaw_rate_rad: float,
                        geodetic: bool) -> bool:
        """Apply a SET_POSITION_TARGET_*; returns False when it was ignored."""
        self._setpoint_times.append(self.t_s)
        if not self.in_guided and self.flavour.setpoint_stream_min_hz == 0:
            return False
        if not self.position_ok:
            return False
        pos_used = (mask & _ALL_POS) == 0
        vel_used = (mask & _ALL_VEL) == 0
        if (mask & _ALL_POS) not in (0, _ALL_POS) or (mask & _ALL_VEL) not in (0, _ALL_VEL):
            return False
        yaw_used = not mask & mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE
        rate_used = not mask & mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
        here = self.vehicle.position_ned_m
        p = v = None
        if geodetic:
            if pos_used:
                lat, lon, alt = pos
                n, e, _ = self.home.geodetic_to_ned(lat, lon)
                if frame in (mavlink.MAV_FRAME_GLOBAL_INT, mavlink.MAV_FRAME_GLOBAL):
                    d = self.home.alt_m - alt
                elif frame in (
                    mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                    mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                    mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT,
                    mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT,
                ):
                    d = -alt  # flat terrain at home altitude
                else:
                    return False
                p = np.array([float(n), float(e), float(d)]) - self._gps_error_ned  # true
            if vel_used:
                v = np.array(vel, dtype=float)
        else:
            yaw = math.radians(self.vehicle.yaw_deg)
            rot = np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0],
                            [0, 0, 1]])
            if frame == mavlink.MAV_FRAME_LOCAL_NED:  # the EKF's frame, off by the GPS error
                p = np.array(pos, float) - self._gps_error_ned if pos_used else None
                v = np.array(vel, float) if vel_used else None
            elif frame == mavlink.MAV_FRAME_LOCAL_OFFSET_NED:
                p = here + np.array(pos, float) if pos_used else None
                v = np.array(vel, float) if vel_used else None
            elif frame in (mavlink.MAV_FRAME_BODY_NED, mavlink.MAV_FRAME_BODY_OFFSET_NED):
                p = here + rot @ np.array(pos, float) if pos_used else None
                v = rot @ np.array(vel, float) if vel_used else None
            else:
                return False
        for arr in (p, v):
            if arr is not None and not np.all(np.isfinite(arr)):
                return False
        if p is not None or v is not None:
            self._target_pos = p
            self._target_vel = v
            self._target_vel_t = self.t_s
            if self.flavour.setpoint_stream_min_hz == 0:
                self._takeoff_alt_m = None if not self.vehicle.landed else self._takeoff_alt_m
        self._target_yaw_deg = (
            math.degrees(yaw_rad) if yaw_used and math.isfinite(yaw_rad) else None
        )
        self._target_yaw_rate_dps = (
            math.degrees(yaw_rate_rad)
            if not yaw_used and rate_used and math.isfinite(yaw_rate_rad)
            else None
        )
        return True

    # -- GPS ------------------------------------------------------------------------------------

    def set_gps_error(self, error_ne_m, h_acc_m: float) -> None:
        """The receiver's position error now (north, east), m, and its claimed accuracy."""
        self._gps_error_ned = np.array([float(error_ne_m[0]), float(error_ne_m[1]), 0.0])
        self._h_acc_m = float(h_acc_m)

    def set_gps_lost(self, lost: bool) -> None:
        if lost == self.gps_lost:
            return
        self.gps_lost = lost
        if lost:
            self._gps_lost_since = self.t_s
            self.status_text("GPS 1: lost fix", mavlink.MAV_SEVERITY_CRITICAL)
        else:
            self._gps_lost_since = None
            self.status_text("GPS 1: fix regained")

    # -- stepping -------------------------------------------------------------------------------

    def _mode_setpoint(self) -> Setpoint:
        f, veh = self.flavour, self.vehicle
        kind = self.mode.kind
        here = veh.position_ned_m
        if self._takeoff_alt_m is not None and kind in ("guided", "takeoff"):
            target = np.array([self._hold_ned[0], self._hold_ned[1], -self._takeoff_alt_m])
            if abs(veh.altitude_m - self._takeoff_alt_m) < 0.2:
                self._takeoff_alt_m = None
                self._hold_ned = target
                self.status_text("Takeoff complete")
                if kind == "takeoff":
                    self._enter_mode(f.mode(f.after_takeoff_mode), "takeoff complete")
                    self._hold_ned = target
            return Setpoint(position_ned_m=target)
        if kind == "guided":
            if f.setpoint_stream_min_hz > 0 and self._setpoint_times and (
                self.t_s - self._setpoint_times[-1] > f.setpoint_timeout_s
            ):
                self.status_text("Failsafe: offboard signal lost, holding",
                                 mavlink.MAV_SEVERITY_CRITICAL)
                self._enter_mode(f.mode(f.hold_mode), "failsafe")
                return Setpoint(position_ned_m=self._hold_ned)
            if veh.landed and not f.guided_takes_off_from_setpoint:
                return Setpoint()
            if self._target_pos is None and self._target_vel is not None and (
                self.t_s - self._target_vel_t > f.velocity_command_timeout_s
            ):
                self._target_vel = None
                self._hold_ned = here.copy()
            if self._target_pos is None and self._target_vel is None:
                return Setpoint(position_ned_m=self._hold_ned, yaw_deg=self._target_yaw_deg,
                                yaw_rate_dps=self._target_yaw_rate_dps)
            if self._target_pos is None:
                self._hold_ned = here.copy()
            return Setpoint(self._target_pos, self._target_vel, self._target_yaw_deg,
                            self._target_yaw_rate_dps)
        if kind == "hold":
            return Setpoint(position_ned_m=self._hold_ned)
        if kind == "manual":
            return Setpoint(position_ned_m=np.array([np.nan, np.nan, self._hold_ned[2]]))
        if kind == "land":
            speed = f.land_speed_mps if veh.altitude_m < 10.0 else veh.config.descent_speed_mps
            if self.position_ok:
                return Setpoint(np.array([self._hold_ned[0], self._hold_ned[1], np.nan]),
                                np.array([0.0, 0.0, speed]))
            return Setpoint(velocity_ned_mps=np.array([0.0, 0.0, speed]))
        if kind == "rtl":
            alt = max(f.rtl_alt_m, veh.altitude_m)
            if self._rtl_phase == "climb":
                if veh.altitude_m >= f.rtl_alt_m - 0.5 or veh.landed:
                    self._rtl_phase = "return"
                    self._hold_ned = np.array([0.0, 0.0, -alt])
                return Setpoint(position_ned_m=np.array([here[0], here[1], -alt]))
            if self._rtl_phase == "return":
                if np.hypot(*here[:2]) < 1.0:
                    self._rtl_phase = "land"
                    self._hold_ned = np.array([0.0, 0.0, here[2]])
                return Setpoint(position_ned_m=self._hold_ned)
            speed = f.land_speed_mps if veh.altitude_m < 10.0 else veh.config.descent_speed_mps
            return Setpoint(np.array([0.0, 0.0, np.nan]), np.array([0.0, 0.0, speed]))
        return Setpoint(position_ned_m=self._hold_ned)

    def step(self, t_s: float, dt_s: float) -> None:
        """Advance modes and physics to ``t_s`` (one clock step of ``dt_s``)."""
        self.t_s = t_s
        f = self.flavour
        if not self._fix_announced and self.has_fix:
            self._fix_announced = True
            self.status_text("EKF3 IMU0 is using GPS")
            self.status_text("EKF3 IMU0 origin set")
            self._broadcast(self.build("HOME_POSITION"))
        if (
            self.gps_lost
            and self.armed
            and self.mode.needs_position
            and self._gps_lost_since is not None
            and t_s - self._gps_lost_since >= f.gps_failsafe_delay_s
        ):
            self.status_text(f"EKF Failsafe: changed to {f.gps_failsafe_mode} mode",
                             mavlink.MAV_SEVERITY_CRITICAL)
            self._enter_mode(f.mode(f.gps_failsafe_mode), "EKF failsafe")
        was_landed = self.vehicle.landed
        sp = self._mode_setpoint()
        self.vehicle.step(dt_s, sp, self.armed)
        if self.armed:
            self._battery_pct = max(0.0, self._battery_pct - 0.02 * dt_s)
        if self.vehicle.landed and not was_landed:
            self._landed_since = t_s
            self.status_text("Land complete" if self.mode.kind in ("land", "rtl") else "Landed")
        elif not self.vehicle.landed:
            self._landed_since = None
        self._auto_disarm()

    def _auto_disarm(self) -> None:
        f, veh = self.flavour, self.vehicle
        if not self.armed or not veh.landed or self._takeoff_alt_m is not None:
            return
        since = max(self._landed_since or 0.0, self._idle_since)
        if self.mode.kind in ("land", "rtl") and self.t_s - since >= f.landed_disarm_s:
            self.disarm(why="landed")
        elif self.t_s - since >= f.idle_disarm_s:
            self.disarm(why="auto disarm")

    # -- telemetry ------------------------------------------------------------------------------

    def _base_mode(self) -> int:
        m = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
        if self.mode.kind in ("guided", "mission", "rtl", "takeoff", "hold", "land"):
            m |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
        if self.flavour.name == "px4":
            m |= mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        if self.armed:
            m |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        return m

    def _system_status(self) -> int:
        if self.gps_lost and self.armed:
            return mavlink.MAV_STATE_CRITICAL
        if self.armed:
            return mavlink.MAV_STATE_ACTIVE
        if not self.ahrs_ready:
            return mavlink.MAV_STATE_BOOT
        return mavlink.MAV_STATE_STANDBY

    def supported(self, name: str) -> bool:
        if name in self.config.withheld:
            return False
        if name in ("EKF_STATUS_REPORT", "ESTIMATOR_STATUS"):
            return name == self.flavour.estimator_message
        return name in STREAM_INTERVALS_S or name in ON_REQUEST_ONLY

    def link_intervals(self, free_streams: bool = False) -> dict[str, float]:
        """What a new link is sent before its peer asks (s between messages)."""
        table = STREAM_INTERVALS_S if free_streams or self.flavour.streams_by_default else (
            SILENT_INTERVALS_S)
        return {k: v for k, v in table.items() if self.supported(k)}

    def build(self, name: str):
        """The telemetry message ``name`` now, or None when there is nothing to report.

        Position messages stop while the EKF has no absolute position (before the first fix,
        during GPS loss); HOME_POSITION and GPS_GLOBAL_ORIGIN wait for the first fix.
        """
        mav, veh, home = self._mav, self.vehicle, self.home
        t_ms = self.time_boot_ms
        t_us = int(round((self.t_s - self.boot_s) * 1e6))
        estimated_ned = veh.position_ned_m + self._gps_error_ned  # where the EKF thinks it is
        lat, lon, alt = home.ned_to_geodetic(*estimated_ned)
        vn, ve, vd = veh.velocity_ned_mps
        if name == "HEARTBEAT":
            return mav.heartbeat_encode(self.flavour.mav_type, self.flavour.autopilot,
                                        self._base_mode(), self.custom_mode(),
                                        self._system_status())
        if name == "SYS_STATUS":
            health = _SENSORS
            if not self.has_fix:
                health &= ~mavlink.MAV_SYS_STATUS_SENSOR_GPS
            if not self.position_ok:
                health &= ~(mavlink.MAV_SYS_STATUS_AHRS | mavlink.MAV_SYS_STATUS_PREARM_CHECK)
            return mav.sys_status_encode(_SENSORS, _SENSORS, health, 150,
                                         int(11100 + 1500 * self._battery_pct / 100), 1200 if
                                         self.armed else 50, int(self._battery_pct), 0, 0, 0, 0,
                                         0, 0)
        if name == "SYSTEM_TIME":
            # GPS time once the receiver has had a fix (0 before), as ArduPilot's RTC.
            utc_us = int(round(sim_utc_ms(self.t_s) * 1000)) if self._fix_announced else 0
            return mav.system_time_encode(utc_us, t_ms)
        if name == "GPS_RAW_INT":
            if self.gps_lost:
                fix, sats = mavlink.GPS_FIX_TYPE_NO_GPS, 0
            elif not self.has_fix:
                fix, sats = mavlink.GPS_FIX_TYPE_NO_FIX, 3
            else:
                fix, sats = mavlink.GPS_FIX_TYPE_3D_FIX, self.config.satellites
            good = fix == mavlink.GPS_FIX_TYPE_3D_FIX
            cog = int(round(np.mod(math.degrees(math.atan2(ve, vn)), 360.0) * 100)) % 36000
            return mav.gps_raw_int_encode(
                t_us, fix, int(round(float(lat) * 1e7)) if good else 0,
                int(round(float(lon) * 1e7)) if good else 0, int(round(float(alt) * 1000)) if good
                else 0, 121 if good else 9999, 200 if good else 9999,
                int(round(veh.ground_speed_mps * 100)), cog if veh.ground_speed_mps > 0.2 else 0,
                sats, 0, int(round(self._h_acc_m * 1000)) if good else 0)
        if name == "GLOBAL_POSITION_INT":
            if not self.position_ok:
                return None
            hdg = int(round(veh.yaw_deg * 100)) % 36000
            return mav.global_position_int_encode(
                t_ms, int(round(float(lat) * 1e7)), int(round(float(lon) * 1e7)),
                int(round(float(alt) * 1000)), int(round(veh.altitude_m * 1000)),
                int(round(vn * 100)), int(round(ve * 100)), int(round(vd * 100)), hdg)
        if name == "LOCAL_POSITION_NED":
            if not self.position_ok:
                return None
            x, y, z = (float(a) for a in estimated_ned)
            return mav.local_position_ned_encode(t_ms, x, y, z, float(vn), float(ve), float(vd))
        if name == "ATTITUDE":
            roll, pitch, yaw = veh.attitude_rad()
            return mav.attitude_encode(t_ms, roll, pitch, yaw, 0.0, 0.0,
                                       math.radians(veh.yaw_rate_dps))
        if name == "VFR_HUD":
            thr = 0 if not self.armed else (15 if veh.landed else 50)
            return mav.vfr_hud_encode(veh.ground_speed_mps, veh.ground_speed_mps,
                                      int(round(veh.yaw_deg)) % 360, thr, float(alt), -float(vd))
        if name == "EXTENDED_SYS_STATE":
            if veh.landed:
                state = mavlink.MAV_LANDED_STATE_ON_GROUND
            elif self._takeoff_alt_m is not None:
                state = mavlink.MAV_LANDED_STATE_TAKEOFF
            elif self.mode.kind == "land" or (self.mode.kind == "rtl" and
                                               self._rtl_phase == "land"):
                state = mavlink.MAV_LANDED_STATE_LANDING
            else:
                state = mavlink.MAV_LANDED_STATE_IN_AIR
            return mav.extended_sys_state_encode(mavlink.MAV_VTOL_STATE_UNDEFINED, state)
        if name == "HOME_POSITION":
            if not self.home_set:
                return None
            return mav.home_position_encode(
                int(round(home.lat_deg * 1e7)), int(round(home.lon_deg * 1e7)),
                int(round(home.alt_m * 1000)), 0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0,
                0.0, t_us)
        if name == "GPS_GLOBAL_ORIGIN":
            if not self.home_set:
                return None
            return mav.gps_global_origin_encode(int(round(home.lat_deg * 1e7)),
                                                int(round(home.lon_deg * 1e7)),
                                                int(round(home.alt_m * 1000)), t_us)
        if name in ("EKF_STATUS_REPORT", "ESTIMATOR_STATUS"):
            if not self.supported(name):
                return None
            if self.position_ok:
                flags, var = _EKF_GOOD, 0.05
            elif self.ahrs_ready:
                flags, var = _EKF_NO_GPS, 1.5
            else:
                flags, var = mavlink.EKF_UNINITIALIZED, 2.0
            if name == "EKF_STATUS_REPORT":
                return mav.ekf_status_report_encode(flags, var, var, var, 0.02, 0.0)
            # ESTIMATOR_STATUS_FLAGS share EKF_STATUS_FLAGS' low bits; PX4 has no
            # "uninitialised" bit, it reports no flags.
            flags &= ~mavlink.EKF_UNINITIALIZED
            return mav.estimator_status_encode(t_us, flags, var, var, var, var, 0.0, 0.0, 0.5,
                                               0.8)
        if name == "BATTERY_STATUS":
            mv = int(11100 + 1500 * self._battery_pct / 100)
            return mav.battery_status_encode(0, mavlink.MAV_BATTERY_FUNCTION_ALL,
                                             mavlink.MAV_BATTERY_TYPE_LIPO, 2500,
                                             [mv // 3] * 3 + [65535] * 7,
                                             1200 if self.armed else 50, -1, -1,
                                             int(self._battery_pct))
        if name == "AUTOPILOT_VERSION":
            caps = (
                mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
                | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
                | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
                | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
            )
            return mav.autopilot_version_encode(caps, 0x04050000, 0, 0, 0, [0] * 8, [0] * 8,
                                                [0] * 8, 0, 0, self.config.system_id)
        return None

    # -- truth (for the radio payload) ---------------------------------------------------------

    def true_pose(self) -> tuple[float, float, float]:
        """True (north_m, east_m, yaw_deg) of the vehicle from home, whatever the EKF says."""
        n, e, _ = self.vehicle.position_ned_m
        return float(n), float(e), float(np.mod(self.vehicle.yaw_deg, 360.0))
