"""Targets out: while engaged, the plan's waypoint as SET_POSITION_TARGET_GLOBAL_INT at
``rates.target_hz`` of vehicle time, clamped into the geofence; before engagement, PX4's hold
stream and the demo's autonomy (arm, take off, select the guided mode; all off by default).

Every target is valid for ``rates.target_max_age_s`` of vehicle time and only while the
engagement state that made it lasts (``Authority.still_valid``): the link drops it otherwise.
"""

from __future__ import annotations

import logging
import math

from onboard.config import Config
from onboard.engagement import State
from onboard.mavlink import codec
from onboard.mavlink.codec import mavlink
from onboard.pipeline.authority import Authority
from onboard.pipeline.output import Output
from onboard.pipeline.plans import Plans
from onboard.sensors import Pose
from onboard.vehicle import VehicleTracker

log = logging.getLogger("onboard.service")


class Commander:
    def __init__(self, config: Config, vehicle: VehicleTracker, authority: Authority,
                 plans: Plans, out: Output):
        self.config = config
        self.vehicle = vehicle
        self.authority = authority
        self.plans = plans
        self.out = out
        self.targets_sent = 0  # handed to the link (it may still drop them as stale)
        self.hold_setpoints = 0
        self.clamped = 0
        self._next_target_ms = 0
        self._next_autonomy_ms = 0
        self._local_s = 0.0

    def engaged(self, now: int) -> None:
        """Engagement began: plan afresh, first target at once."""
        self.plans.reset()
        self._next_target_ms = now

    def tick(self, now: int, local_s: float, belief) -> None:
        self._local_s = local_s
        if self.authority.engagement.commanding:
            self._command(now, belief)
        else:
            self._before_engagement(now)

    def _due(self, now: int) -> bool:
        """A target is due: at ``rates.target_hz`` on average (the next slot counts from the
        last one, so a late tick does not slow the stream), never two in a burst."""
        if now < self._next_target_ms:
            return False
        nxt = self._next_target_ms + int(1000 / self.config.rates.target_hz)
        self._next_target_ms = nxt if nxt > now else now + int(1000 / self.config.rates.target_hz)
        return True

    def _command(self, now: int, belief) -> None:
        if not self._due(now):
            return
        pose = self.vehicle.latest_pose()
        if pose is None:
            return
        self.plans.update(now, belief, pose)
        wp = self.plans.waypoint_at(now)
        if wp is None:
            # Engaged before the first plan is ready: hold where we are (PX4 needs the stream).
            self._target(now, pose.north_m, pose.east_m, pose.yaw_deg)
        else:
            self._target(now, wp.north_m, wp.east_m, wp.yaw_deg)

    def _emit_target(self, now_ms: int, lat: float, lon: float, alt: float, yaw_deg: float):
        msg = codec.encode_position_target_global(
            self.out.mav, now_ms, self.vehicle.system_id or self.config.mavlink.system_id,
            mavlink.MAV_COMP_ID_AUTOPILOT1, lat, lon, alt, yaw_deg,
        )  # fmt: skip
        max_age_s = self.config.rates.target_max_age_s / max(self.vehicle.clock.rate, 1e-3)
        self.out.target(msg, self._local_s + max_age_s, self.authority.still_valid())

    def _target(self, now: int, north_m: float, east_m: float, yaw_deg: float) -> None:
        safety = self.config.safety
        size = self.config.field.size_m
        lo, hi = safety.geofence_margin_m, size - safety.geofence_margin_m
        n = min(max(north_m, lo), hi)
        e = min(max(east_m, lo), hi)
        alt = min(max(safety.altitude_m, safety.min_altitude_m), safety.max_altitude_m)
        if (n, e) != (north_m, east_m):
            self.clamped += 1
            if self.clamped in (1, 10, 100) or self.clamped % 1000 == 0:
                log.warning(
                    "target (%.1f, %.1f) m clamped into the geofence as (%.1f, %.1f) m (%d so far)",
                    north_m, east_m, n, e, self.clamped,
                )  # fmt: skip
        lat, lon, _ = self.config.field.origin.ned_to_geodetic(n, e)
        self._emit_target(now, float(lat), float(lon), alt, yaw_deg)
        self.targets_sent += 1

    def _before_engagement(self, now: int) -> None:
        """PX4's pre-engagement hold stream, and the demo's autonomy."""
        hb = self.vehicle.status.heartbeat
        if hb is None:
            return
        px4 = hb.autopilot == mavlink.MAV_AUTOPILOT_PX4
        state = self.authority.engagement.state
        if px4 and state in (State.READY, State.DISENGAGED) and hb.armed and self._due(now):
            # PX4 refuses OFFBOARD without a setpoint stream; holding the current position
            # steers nothing (PX4 ignores setpoints outside OFFBOARD).
            pose = self.vehicle.latest_pose()
            if pose is not None:
                self.hold_setpoints += 1
                self._hold(now, pose)
        # Autonomy only brings the vehicle to the first engagement; after that every mode
        # change is the pilot's, and the latch in ``engagement`` is never overridden.
        if state != State.READY or self.authority.ever_engaged or now < self._next_autonomy_ms:
            return
        self._next_autonomy_ms = now + 2000
        self._autonomy(hb, px4)

    def _autonomy(self, hb, px4: bool) -> None:
        a = self.config.autonomy
        target, comp = self.vehicle.system_id, mavlink.MAV_COMP_ID_AUTOPILOT1
        airborne = self.vehicle.airborne
        arm = (mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        if px4:
            if not hb.armed and a.arm:
                self.out.command_long(target, comp, *arm)
            elif hb.armed and not airborne and a.takeoff and self.vehicle.status.home:
                # PX4 takes the takeoff altitude AMSL (ArduPilot: above home).
                amsl = self.vehicle.status.home[2] + self.config.safety.altitude_m
                nan = math.nan
                self.out.command_long(target, comp, mavlink.MAV_CMD_NAV_TAKEOFF,
                                      0, 0, 0, nan, nan, nan, amsl)  # fmt: skip
            elif airborne and not hb.guided and a.set_mode and self._altitude_reached():
                self._set_mode(target, px4=True)
            return
        if not hb.guided and a.set_mode:
            self._set_mode(target, px4=False)
        elif hb.guided and not hb.armed and a.arm:
            self.out.command_long(target, comp, *arm)
        elif hb.guided and hb.armed and not airborne and a.takeoff:
            self.out.command_long(target, comp, mavlink.MAV_CMD_NAV_TAKEOFF,
                                  0, 0, 0, 0, 0, 0, self.config.safety.altitude_m)  # fmt: skip

    def _altitude_reached(self) -> bool:
        alt = self.vehicle.status.relative_alt_m or 0.0
        return alt >= 0.9 * self.config.safety.altitude_m

    def _hold(self, now: int, pose: Pose) -> None:
        lat, lon, _ = self.config.field.origin.ned_to_geodetic(pose.north_m, pose.east_m)
        alt = self.vehicle.status.relative_alt_m or self.config.safety.altitude_m
        self._emit_target(now, float(lat), float(lon), alt, pose.yaw_deg)

    def _set_mode(self, target: int, px4: bool) -> None:
        """Ask for the guided mode: PX4 takes main and sub mode as params 2 and 3."""
        flag = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        log.info("autonomy: requesting %s", "OFFBOARD" if px4 else "GUIDED")
        params = (flag, codec.PX4_OFFBOARD_MAIN, 0) if px4 else (flag, codec.ARDUPILOT_GUIDED)
        self.out.command_long(target, mavlink.MAV_COMP_ID_AUTOPILOT1, mavlink.MAV_CMD_DO_SET_MODE,
                              *params)  # fmt: skip
