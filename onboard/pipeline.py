"""The service's pipeline: messages and readings in, belief, plans and position targets out.

The pipeline is single-threaded and knows nothing of sockets: the live service feeds it from
its link and radio threads, the replay feeds it from a .tlog, through the same three calls
(``on_mavlink``, ``on_datagram``, ``tick``). Its decisions depend only on the messages, their
order, and the vehicle clock derived from them, so a replay reproduces the live estimate.
"""

from __future__ import annotations

import logging
import math
import struct
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from onboard.belief import Estimate, HistogramFilter
from onboard.config import Config
from onboard.engagement import Conditions, Engagement, State
from onboard.mavlink import codec
from onboard.mavlink.codec import mavlink
from onboard.mavlink.streams import StreamRequester, encode_request
from onboard.planning.base import Planner, Waypoint
from onboard.radio.wire import BearingReading, FovReading, Reading, WireError, decode_json
from onboard.sensors import FovSensor, Pose
from onboard.vehicle import PoseRejected, VehicleTracker

log = logging.getLogger("onboard.service")

# How far ahead of "now" along the plan the streamed target sits (s): a carrot for the
# autopilot's position controller, one waypoint spacing.
TARGET_LEAD_S = 1.0
# Local seconds a requested message may be absent before the operator is told, and how often
# the list is repeated while it stays incomplete.
MISSING_GRACE_S = 3.0
MISSING_REPEAT_S = 30.0


@dataclass(frozen=True)
class Measurement:
    """One reading applied to the belief: where, when, what, and the estimate after it."""

    time_boot_ms: int
    pose: Pose
    z: float
    estimate: Estimate


def timed_plan(planner: Planner, belief: np.ndarray, pose: Pose) -> tuple[list[Waypoint], float]:
    """``planner.plan`` and its duration in ms."""
    t0 = time.perf_counter()
    plan = list(planner.plan(belief, pose))
    return plan, (time.perf_counter() - t0) * 1e3


class Pipeline:
    """State of one mission: belief, vehicle, engagement, plan; outputs via ``send``."""

    def __init__(
        self,
        config: Config,
        planner: Planner | None,
        send: Callable[[object], None] | None = None,
        tlog=None,
        commanding: bool = True,
        accept_any_reading_source: bool = False,
        plan_submit: Callable[[np.ndarray, Pose], object] | None = None,
    ):
        self.config = config
        self.grid = config.grid_geometry
        self.sensor = config.sensor_for()
        self.filter = HistogramFilter(
            self.grid, self.sensor, floor=config.filter.floor, diffusion=config.filter.diffusion
        )
        self.vehicle = VehicleTracker(
            config.field.origin,
            max_age_ms=int(config.radio.max_age_s * 1000),
            future_ms=int(config.radio.future_s * 1000),
        )
        self.engagement = Engagement()
        self.planner = planner
        self._send = send
        self.tlog = tlog
        self.commanding_enabled = commanding
        self._accept_any_source = accept_any_reading_source
        self._log_encoder = mavlink.MAVLink(
            None,
            srcSystem=config.mavlink.system_id,
            srcComponent=mavlink.MAV_COMP_ID_ONBOARD_COMPUTER,
        )
        self._log_decoder = mavlink.MAVLink(None)
        self.rejects: Counter[str] = Counter()
        self.pending: deque[tuple[Reading, float]] = deque()
        self.measurements: list[Measurement] = []
        self.plan: list[Waypoint] = []
        self.plan_ms: int | None = None
        self.plan_times_ms: list[float] = []
        # Planning beside the loop: ``plan_submit(belief, pose)`` returns a Future of
        # ``(waypoints, ms)``; None plans inline with ``planner``.
        self.plan_submit = plan_submit
        self._plan_future = None
        self._plan_asked_ms = 0
        self.targets_sent = 0
        self.hold_setpoints = 0
        self.clamped = 0
        self._ever_engaged = False
        self._next_target_ms = 0
        self._next_feedback_ms = 0
        self._next_statustext_ms = 0
        self._next_autonomy_ms = 0
        self.streams: StreamRequester | None = None  # made once the autopilot is known
        self._missing: tuple[str, ...] = ()
        self._missing_said_s = -math.inf
        self._heartbeat_known = False
        self._blockers_said: tuple[str, ...] = ()
        # Bumped at every engagement transition: a queued target made under an earlier state
        # is dropped by the link instead of being sent late.
        self.epoch = 0
        self._local_s = 0.0  # the local time of the current tick

    # -- inputs ----------------------------------------------------------------------------

    def on_mavlink(self, msg, local_s: float) -> None:
        """One received MAVLink message (live or from a log)."""
        kind = msg.get_type()
        if kind == "BAD_DATA":
            signature = "signature" in str(getattr(msg, "reason", ""))  # unsigned or forged
            self.rejects["mavlink.bad_signature" if signature else "mavlink.bad_data"] += 1
            return
        if self.tlog is not None:
            self.tlog.write(msg.get_msgbuf(), local_s)
        if kind == "DEBUG_VECT":
            self._on_debug_vect(msg, local_s)
            return
        if not self.vehicle.is_autopilot(msg):
            return
        understood = self.vehicle.handle(msg, local_s)
        if self.streams is not None:
            now_ms = self.vehicle.clock.now_ms(local_s)
            self.streams.observe(kind, None if now_ms is None else now_ms / 1000.0)
            if kind == "COMMAND_ACK":
                self.streams.on_ack(msg.command, msg.result)
        if understood == "GLOBAL_POSITION_INT":
            self._retry_pending()

    def on_datagram(self, data: bytes, local_s: float) -> None:
        """One datagram from the local radio source."""
        try:
            reading = decode_json(data)
        except WireError as e:
            self.rejects[f"udp.{e.reason}"] += 1
            log.debug("radio datagram rejected: %s", e)
            return
        try:
            packet = codec.encode_reading(self._log_encoder, reading).pack(self._log_encoder)
        except (OverflowError, struct.error):  # beyond float32: the log could not carry it
            self.rejects["udp.unrepresentable"] += 1
            return
        if self.tlog is not None:
            self.tlog.write(packet, local_s)
        # Use the reading as logged (float32 fields), so that a replay applies the same value.
        self._on_reading(codec.decode_reading(self._log_decoder.decode(bytearray(packet))))

    def _on_debug_vect(self, msg, local_s: float) -> None:
        reading = codec.decode_reading(msg)
        if reading is None:
            return
        if not self._accept_any_source:
            if not self.config.radio.mavlink_payload:
                self.rejects["mavlink.payload_disabled"] += 1
                return
            sysid = self.vehicle.system_id or self.config.mavlink.system_id
            if msg.get_srcSystem() != sysid:
                self.rejects["mavlink.foreign_system"] += 1
                return
        self._on_reading(reading)

    def _measurement_value(self, reading: Reading):
        """The sensor-model measurement of a reading; raises ValueError with the reason."""
        if isinstance(reading, BearingReading):
            if self.sensor.modality != "bearing":
                raise ValueError("wrong_modality")
            return self.sensor.validate(reading.bearing_deg)
        if isinstance(reading, FovReading):
            if self.sensor.modality != "fov":
                raise ValueError("wrong_modality")
            return FovSensor.measurement_from_strengths(reading.forward_dbm, reading.aft_dbm)
        raise ValueError("unknown_reading")

    def _on_reading(self, reading: Reading) -> None:
        try:
            z = self._measurement_value(reading)
        except ValueError as e:
            reason = str(e) if str(e) in ("wrong_modality", "unknown_reading") else "out_of_range"
            self.rejects[f"reading.{reason}"] += 1
            log.debug("reading rejected (%s): %s", reason, reading)
            return
        self._match_and_apply(reading, z)

    def _match_and_apply(self, reading: Reading, z) -> bool:
        """Apply when the pose at the reading's time is known; False when still pending."""
        try:
            pose = self.vehicle.pose_at(reading.time_boot_ms)
        except PoseRejected as e:
            if e.reason == "pending":
                self.pending.append((reading, z))
                while len(self.pending) > self.config.radio.pending_max:
                    self.pending.popleft()
                    self.rejects["pose.pending_overflow"] += 1
                return False
            self.rejects[f"pose.{e.reason}"] += 1
            log.debug("reading at %d ms rejected: %s", reading.time_boot_ms, e)
            return True
        if self.sensor.modality == "fov" and not math.isfinite(pose.yaw_deg):
            self.rejects["pose.no_attitude"] += 1
            return True
        self.filter.update(z, pose)
        self.measurements.append(
            Measurement(reading.time_boot_ms, pose, float(z), self.filter.estimate())
        )
        return True

    def _retry_pending(self) -> None:
        waiting = self.pending
        self.pending = deque()
        for reading, z in waiting:
            if not self._match_and_apply(reading, z):
                # Still waiting: everything after it is newer, keep the order.
                continue

    # -- periodic work ---------------------------------------------------------------------

    def conditions(self, local_s: float) -> Conditions:
        st = self.vehicle.status
        hb = st.heartbeat
        safety = self.config.safety
        known = hb is not None and self.vehicle.heartbeat_age_ms(local_s) <= (
            safety.heartbeat_timeout_s * 1000
        )
        return Conditions(
            vehicle_known=known,
            armed=bool(hb and hb.armed),
            airborne=self.vehicle.airborne,
            guided=bool(hb and hb.guided),
            position_fresh=self.vehicle.position_age_ms(local_s)
            <= safety.stale_position_s * 1000,
            health=self.vehicle.health_problems(local_s, safety.health_timeout_s * 1000),
        )

    def tick(self, local_s: float) -> None:
        """Engagement, planning, target streaming, feedback; call often (>= 50 Hz local)."""
        self._local_s = local_s
        if self.commanding_enabled:
            # Before any vehicle clock: on a silent port only asking starts the telemetry.
            self._ask_for_telemetry(local_s)
        now = self.vehicle.clock.now_ms(local_s)
        if now is None:
            return
        conditions = self.conditions(local_s)
        self._watch_heartbeat(conditions.vehicle_known)
        transition = self.engagement.update(conditions)
        if transition is not None:
            self.epoch += 1
            text = f"{transition.old.value} -> {transition.new.value}: {transition.reason}"
            log.info("engagement %s", text)
            self._statustext(f"emitter search {transition.new.value}: {transition.reason}")
            if transition.new == State.ENGAGED:
                self._ever_engaged = True
                self.plan = []
                self.plan_ms = None
                self._next_target_ms = now
        self._explain_blockers(conditions)
        if not self.commanding_enabled:
            return
        if self.engagement.commanding:
            self._command(now)
        else:
            self._autonomy(now)
        self._feedback(now)

    def _target_rate_ms(self) -> int:
        return int(1000 / self.config.rates.target_hz)

    def _command(self, now: int) -> None:
        if now < self._next_target_ms:
            return
        self._next_target_ms = now + self._target_rate_ms()
        pose = self.vehicle.latest_pose()
        if pose is None:
            return
        self._update_plan(now, pose)
        if not self.plan:
            # Engaged before the first plan is ready: hold where we are (PX4 needs the stream).
            self._send_target(now, pose.north_m, pose.east_m, pose.yaw_deg)
            return
        elapsed_s = (now - self.plan_ms) / 1000.0
        wp = next((w for w in self.plan if w.t_s >= elapsed_s + TARGET_LEAD_S), self.plan[-1])
        self._send_target(now, wp.north_m, wp.east_m, wp.yaw_deg)

    def _update_plan(self, now: int, pose: Pose) -> None:
        """Replan every ``planner.replan_s`` from the newest belief.

        With ``plan_submit`` the planner runs beside the loop (targets keep streaming and readings
        keep flowing while it thinks); the plan's clock starts when it was asked for.
        """
        if self.planner is None and self.plan_submit is None:
            return
        if self._plan_future is not None:
            if not self._plan_future.done():
                return
            future, self._plan_future = self._plan_future, None
            try:
                self.plan, took_ms = future.result()
                self.plan_times_ms.append(took_ms)
                self.plan_ms = self._plan_asked_ms
            except Exception:
                self.rejects["planner.error"] += 1
                log.exception("planner failed; keeping the previous plan")
        due = self.plan_ms is None or now - self.plan_ms >= self.config.planner.replan_s * 1000
        if not due or self._plan_future is not None:
            return
        belief = self.filter.belief
        self._plan_asked_ms = now
        if self.plan_submit is None:
            self.plan, took_ms = timed_plan(self.planner, belief, pose)
            self.plan_times_ms.append(took_ms)
            self.plan_ms = now
        else:
            try:
                self._plan_future = self.plan_submit(belief, pose)
            except Exception as e:  # a dead planning worker: keep flying the last plan
                self.rejects["planner.unavailable"] += 1
                if self.rejects["planner.unavailable"] == 1:
                    log.error("planning unavailable (%s); holding the last plan", e)

    def _send_target(self, now: int, north_m: float, east_m: float, yaw_deg: float) -> None:
        safety = self.config.safety
        lo, hi = safety.geofence_margin_m, self.grid.size_m - safety.geofence_margin_m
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
        msg = codec.encode_position_target_global(
            self._log_encoder, now, self.vehicle.system_id or self.config.mavlink.system_id,
            mavlink.MAV_COMP_ID_AUTOPILOT1, float(lat), float(lon), alt, yaw_deg,
        )  # fmt: skip
        self._emit_target(msg)
        self.targets_sent += 1

    def _autonomy(self, now: int) -> None:
        """Demo-only actions (all off by default), and PX4's pre-engagement hold stream."""
        hb = self.vehicle.status.heartbeat
        if hb is None:
            return
        px4 = hb.autopilot == mavlink.MAV_AUTOPILOT_PX4
        state = self.engagement.state
        if (
            px4
            and state in (State.READY, State.DISENGAGED)
            and hb.armed
            and now >= self._next_target_ms
        ):
            # PX4 refuses OFFBOARD without a setpoint stream; holding the current position
            # steers nothing (PX4 ignores setpoints outside OFFBOARD).
            self._next_target_ms = now + self._target_rate_ms()
            pose = self.vehicle.latest_pose()
            if pose is not None:
                self.hold_setpoints += 1
                self._send_hold(now, pose)
        a = self.config.autonomy
        # Autonomy only brings the vehicle to the first engagement; after that every mode
        # change is the pilot's, and the latch in ``engagement`` is never overridden.
        if state != State.READY or self._ever_engaged or now < self._next_autonomy_ms:
            return
        self._next_autonomy_ms = now + 2000
        target, comp = self.vehicle.system_id, mavlink.MAV_COMP_ID_AUTOPILOT1
        airborne = self.vehicle.airborne
        if px4:
            if not hb.armed and a.arm:
                self._command_long(target, comp, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
            elif hb.armed and not airborne and a.takeoff and self.vehicle.status.home:
                # PX4 takes the takeoff altitude AMSL (ArduPilot: above home).
                amsl = self.vehicle.status.home[2] + self.config.safety.altitude_m
                nan = math.nan
                takeoff = (0, 0, 0, nan, nan, nan, amsl)
                self._command_long(target, comp, mavlink.MAV_CMD_NAV_TAKEOFF, *takeoff)
            elif airborne and not hb.guided and a.set_mode and self._altitude_reached():
                self._set_mode(target, px4=True)
            return
        if not hb.guided and a.set_mode:
            self._set_mode(target, px4=False)
        elif hb.guided and not hb.armed and a.arm:
            self._command_long(target, comp, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        elif hb.guided and hb.armed and not airborne and a.takeoff:
            self._command_long(
                target,
                comp,
                mavlink.MAV_CMD_NAV_TAKEOFF,
                0,
                0,
                0,
                0,
                0,
                0,
                self.config.safety.altitude_m,
            )

    def _altitude_reached(self) -> bool:
        alt = self.vehicle.status.relative_alt_m or 0.0
        return alt >= 0.9 * self.config.safety.altitude_m

    def _send_hold(self, now: int, pose: Pose) -> None:
        lat, lon, _ = self.config.field.origin.ned_to_geodetic(pose.north_m, pose.east_m)
        alt = self.vehicle.status.relative_alt_m or self.config.safety.altitude_m
        msg = codec.encode_position_target_global(
            self._log_encoder, now, self.vehicle.system_id or self.config.mavlink.system_id,
            mavlink.MAV_COMP_ID_AUTOPILOT1, float(lat), float(lon), alt, pose.yaw_deg,
        )  # fmt: skip
        self._emit_target(msg)

    def _set_mode(self, target: int, px4: bool) -> None:
        """Ask for the guided mode: PX4 takes main and sub mode as params 2 and 3."""
        flag = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        log.info("autonomy: requesting %s", "OFFBOARD" if px4 else "GUIDED")
        params = (flag, codec.PX4_OFFBOARD_MAIN, 0) if px4 else (flag, codec.ARDUPILOT_GUIDED)
        self._command_long(
            target, mavlink.MAV_COMP_ID_AUTOPILOT1, mavlink.MAV_CMD_DO_SET_MODE, *params
        )

    def _command_long(self, target: int, comp: int, command: int, *params) -> None:
        self._emit(codec.encode_command(self._log_encoder, target, comp, command, *params))

    def _wanted_telemetry(self, autopilot: int) -> dict[str, float]:
        """Messages the service asks for, Hz: pose, mode, landed state, health, home."""
        m = self.config.mavlink
        estimator = (
            "ESTIMATOR_STATUS" if autopilot == mavlink.MAV_AUTOPILOT_PX4 else "EKF_STATUS_REPORT"
        )
        return {
            # A pilot's mode change shows only in HEARTBEAT: ask for it at 4 Hz so the
            # service stops commanding within a quarter second of it.
            "HEARTBEAT": 4.0,
            "GLOBAL_POSITION_INT": m.position_hz,
            "ATTITUDE": m.attitude_hz,
            "EXTENDED_SYS_STATE": 1.0,
            "SYS_STATUS": 1.0,
            "GPS_RAW_INT": 2.0,
            estimator: 2.0,
            "HOME_POSITION": 0.5,
        }

    def _ask_for_telemetry(self, local_s: float) -> None:
        """Ask for every needed message from the vehicle's first heartbeat on, again while one
        does not arrive at its rate, and tell the operator which ones are missing."""
        hb = self.vehicle.status.heartbeat
        target = self.vehicle.system_id
        if hb is None or target is None:
            return
        if self.streams is None:
            self.streams = StreamRequester(
                self._wanted_telemetry(hb.autopilot),
                use_data_streams=hb.autopilot != mavlink.MAV_AUTOPILOT_PX4,
            )
        clock = self.vehicle.clock
        now_ms = clock.now_ms(local_s)
        vehicle_s = None if now_ms is None else now_ms / 1000.0
        for r in self.streams.due(local_s, vehicle_s, clock.rate):
            self._emit(encode_request(self._log_encoder, target, r))
        missing = tuple(self.streams.missing(local_s, vehicle_s, MISSING_GRACE_S))
        if missing != self._missing or (
            missing and local_s - self._missing_said_s >= MISSING_REPEAT_S
        ):
            if missing:
                log.warning("telemetry requested but not arriving: %s", ", ".join(missing))
                for text in _packed("no telemetry:", missing):
                    self._statustext(text, mavlink.MAV_SEVERITY_WARNING)
            elif self._missing:
                log.info("telemetry: every requested message arrives")
            self._missing, self._missing_said_s = missing, local_s

    def _watch_heartbeat(self, known: bool) -> None:
        """Say when the autopilot's heartbeat stops or returns, whatever the engagement state."""
        if known == self._heartbeat_known:
            return
        self._heartbeat_known = known
        timeout_s = self.config.safety.heartbeat_timeout_s
        if not known:
            log.warning("autopilot heartbeat lost (none for %.1f s)", timeout_s)
            self._statustext("emitter search: autopilot heartbeat lost",
                             mavlink.MAV_SEVERITY_WARNING)  # fmt: skip
        else:
            log.info("autopilot heartbeat received (system %s)", self.vehicle.system_id)

    def _explain_blockers(self, c: Conditions) -> None:
        """While the pilot has selected the guided mode but the service does not engage, say
        why, once per change of reasons."""
        blockers = () if self.engagement.commanding or not c.guided else tuple(c.blockers())
        if blockers == self._blockers_said:
            return
        self._blockers_said = blockers
        if blockers:
            log.warning("guided mode selected, not engaging: %s", ", ".join(blockers))
            for text in _packed("not engaging:", blockers):
                self._statustext(text, mavlink.MAV_SEVERITY_WARNING)

    def _feedback(self, now: int) -> None:
        if now >= self._next_feedback_ms:
            self._next_feedback_ms = now + int(1000 / self.config.rates.feedback_hz)
            e = self.filter.estimate()
            for name, value in (
                ("EST_N", e.mean_north_m),
                ("EST_E", e.mean_east_m),
                ("R90", e.radius90_m),
                ("ENTROPY", e.entropy_nats),
            ):
                self._emit(codec.encode_named_float(self._log_encoder, now, name, value))
        if now >= self._next_statustext_ms:
            self._next_statustext_ms = now + int(self.config.rates.statustext_period_s * 1000)
            e = self.filter.estimate()
            self._statustext(
                f"est N{e.mean_north_m:.0f} E{e.mean_east_m:.0f} r90 {e.radius90_m:.0f}m"
            )
            log.info(
                "estimate north %.1f m east %.1f m, 90%% radius %.1f m, entropy %.2f nats, "
                "%d readings, rejects %s", e.mean_north_m, e.mean_east_m, e.radius90_m,
                e.entropy_nats, len(self.measurements), dict(self.rejects) or "none",
            )  # fmt: skip

    def _statustext(self, text: str, severity: int = mavlink.MAV_SEVERITY_INFO) -> None:
        if self.commanding_enabled:
            self._emit(codec.encode_statustext(self._log_encoder, text[:50], severity))

    def _emit(self, msg) -> None:
        if self._send is not None:
            self._send(msg)

    def _emit_target(self, msg) -> None:
        """A position target: valid for ``rates.target_max_age_s`` of vehicle time and only
        while the engagement state that made it lasts; the link drops it otherwise."""
        if self._send is None:
            return
        max_age_s = self.config.rates.target_max_age_s / max(self.vehicle.clock.rate, 1e-3)
        epoch = self.epoch
        self._send(
            msg,
            expires_s=self._local_s + max_age_s,
            still_valid=lambda: self.epoch == epoch,
            tag="target",
        )

    # -- summaries -------------------------------------------------------------------------

    def estimate(self) -> Estimate:
        return self.filter.estimate()

    def trajectory_ne(self) -> np.ndarray:
        """Measurement poses (north, east) in metres, shape (M, 2)."""
        return np.array([[m.pose.north_m, m.pose.east_m] for m in self.measurements]).reshape(-1, 2)


def _packed(prefix: str, items: tuple[str, ...], width: int = 50) -> list[str]:
    """``prefix item item ...`` split into STATUSTEXT-sized lines (at most ``width`` chars)."""
    lines, line = [], prefix
    for item in items:
        if len(line) + 1 + len(item) > width and line != prefix:
            lines.append(line)
            line = prefix
        line = f"{line} {item}"
    lines.append(line[:width])
    return lines
