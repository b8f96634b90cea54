"""Point-mass multicopter: position and velocity control with speed, acceleration and yaw-rate
limits, on flat ground at the home altitude.

Frame: NED metres from home (the EKF origin), ``down = 0`` on the ground. The controller is a
kinematic cascade, much like a multicopter's position controller with perfect attitude
tracking: a position error becomes a desired velocity (braking-limited
``v = min(v_max, sqrt(2 a d), k_p d)``), and the velocity moves toward it at no more than the
acceleration limit. Tilt is derived from the acceleration (``tan(tilt) = a / g``) so that
ATTITUDE telemetry looks like a real copter's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from onboard.geometry import wrap_deg

GRAVITY_MPS2 = 9.80665


@dataclass(frozen=True)
class VehicleConfig:
    """Limits of the simulated copter (SI units; defaults after ArduCopter WPNAV_* / LAND_*)."""

    max_speed_mps: float = 5.0
    max_accel_mps2: float = 2.5
    max_yaw_rate_dps: float = 45.0
    climb_speed_mps: float = 2.5
    descent_speed_mps: float = 1.5
    land_speed_mps: float = 0.5
    position_gain_per_s: float = 1.0
    yaw_gain_per_s: float = 2.0

    def __post_init__(self):
        for name in (
            "max_speed_mps",
            "max_accel_mps2",
            "max_yaw_rate_dps",
            "climb_speed_mps",
            "descent_speed_mps",
            "land_speed_mps",
            "position_gain_per_s",
            "yaw_gain_per_s",
        ):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"vehicle {name} must be positive and finite, got {v!r}")


@dataclass(frozen=True)
class Setpoint:
    """What the flight mode asks for this step; ``None`` fields are not controlled.

    ``position_ned_m`` / ``velocity_ned_mps``: shape (3,) each; a position setpoint with a
    velocity adds the velocity as feed-forward. ``yaw_deg`` (absolute) or ``yaw_rate_dps``.
    A component of ``position_ned_m`` that is NaN is not controlled on that axis.
    """

    position_ned_m: np.ndarray | None = None
    velocity_ned_mps: np.ndarray | None = None
    yaw_deg: float | None = None
    yaw_rate_dps: float | None = None


class PointMassVehicle:
    """Kinematic copter state and its one verb, ``step(dt, setpoint, armed)``."""

    def __init__(self, config: VehicleConfig, yaw_deg: float = 0.0):
        self.config = config
        self.position_ned_m = np.zeros(3)
        self.velocity_ned_mps = np.zeros(3)
        self.accel_ned_mps2 = np.zeros(3)
        self.yaw_deg = float(np.mod(yaw_deg, 360.0))
        self.yaw_rate_dps = 0.0
        self.landed = True

    # -- derived quantities ---------------------------------------------------------------------

    @property
    def altitude_m(self) -> float:
        """Height above home, m (positive up)."""
        return -float(self.position_ned_m[2])

    @property
    def ground_speed_mps(self) -> float:
        return float(np.hypot(*self.velocity_ned_mps[:2]))

    def attitude_rad(self) -> tuple[float, float, float]:
        """(roll, pitch, yaw) in radians, yaw in (-pi, pi]; tilt from acceleration."""
        yaw = math.radians(self.yaw_deg)
        a_n, a_e = self.accel_ned_mps2[0], self.accel_ned_mps2[1]
        forward = a_n * math.cos(yaw) + a_e * math.sin(yaw)
        right = -a_n * math.sin(yaw) + a_e * math.cos(yaw)
        pitch = -math.atan2(forward, GRAVITY_MPS2)
        roll = math.atan2(right, GRAVITY_MPS2)
        return roll, pitch, math.radians(wrap_deg(self.yaw_deg))

    # -- dynamics -------------------------------------------------------------------------------

    def _desired_velocity(self, sp: Setpoint) -> np.ndarray:
        c = self.config
        v = np.zeros(3) if sp.velocity_ned_mps is None else np.array(sp.velocity_ned_mps, float)
        if sp.position_ned_m is not None:
            target = np.asarray(sp.position_ned_m, dtype=float)
            err = np.where(np.isfinite(target), target - self.position_ned_m, 0.0)
            d_h = float(np.hypot(err[0], err[1]))
            if d_h > 1e-9:
                # Braking-limited approach: stop exactly at the target under max_accel.
                s = min(
                    c.max_speed_mps,
                    math.sqrt(2.0 * c.max_accel_mps2 * d_h),
                    c.position_gain_per_s * d_h,
                )
                v[:2] += err[:2] / d_h * s
            d_v = abs(float(err[2]))
            if d_v > 1e-9:
                s = min(math.sqrt(2.0 * c.max_accel_mps2 * d_v), c.position_gain_per_s * d_v)
                v[2] += math.copysign(s, err[2])
        h = float(np.hypot(v[0], v[1]))
        if h > c.max_speed_mps:
            v[:2] *= c.max_speed_mps / h
        v[2] = min(max(v[2], -c.climb_speed_mps), c.descent_speed_mps)
        return v

    def _step_yaw(self, dt: float, sp: Setpoint) -> None:
        c = self.config
        if sp.yaw_deg is not None and math.isfinite(sp.yaw_deg):
            rate = c.yaw_gain_per_s * wrap_deg(sp.yaw_deg - self.yaw_deg)
        elif sp.yaw_rate_dps is not None and math.isfinite(sp.yaw_rate_dps):
            rate = sp.yaw_rate_dps
        else:
            rate = 0.0
        rate = min(max(rate, -c.max_yaw_rate_dps), c.max_yaw_rate_dps)
        self.yaw_rate_dps = float(rate)
        self.yaw_deg = float(np.mod(self.yaw_deg + rate * dt, 360.0))

    def step(self, dt: float, sp: Setpoint, armed: bool) -> None:
        """Advance ``dt`` seconds toward the setpoint; disarmed motors keep it on the ground."""
        if self.landed and not armed:
            self.velocity_ned_mps[:] = 0.0
            self.accel_ned_mps2[:] = 0.0
            self.yaw_rate_dps = 0.0
            return
        v_des = self._desired_velocity(sp)
        if self.landed and v_des[2] >= -1e-3:
            # On the ground and not asked to climb: spin on the ground, nothing else.
            self.velocity_ned_mps[:] = 0.0
            self.accel_ned_mps2[:] = 0.0
            self.yaw_rate_dps = 0.0
            return
        if not armed:
            # Motors stopped in the air: free fall until the ground.
            v_des = self.velocity_ned_mps + np.array([0.0, 0.0, GRAVITY_MPS2 * dt])
            dv = v_des - self.velocity_ned_mps
        else:
            dv = v_des - self.velocity_ned_mps
            max_dv = self.config.max_accel_mps2 * dt
            n = float(np.hypot(dv[0], dv[1]))
            if n > max_dv:
                dv[:2] *= max_dv / n
            dv[2] = min(max(dv[2], -max_dv), max_dv)
            self._step_yaw(dt, sp)
        self.accel_ned_mps2 = dv / dt
        self.velocity_ned_mps = self.velocity_ned_mps + dv
        self.position_ned_m = self.position_ned_m + self.velocity_ned_mps * dt
        self.landed = False
        if self.position_ned_m[2] >= 0.0 and self.velocity_ned_mps[2] >= 0.0:
            self.position_ned_m[2] = 0.0
            self.velocity_ned_mps[:] = 0.0
            self.accel_ned_mps2[:] = 0.0
            self.landed = True
