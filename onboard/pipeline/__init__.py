"""The service's pipeline: messages and readings in, belief, plans and position targets out.

One part per role, wired here once:

- ``ingest``: radio readings, matched to the vehicle's pose at their own timestamps, into the
  belief;
- ``authority``: when the service may command (the engagement state machine) and what the
  operator is told about it;
- ``plans``: the newest plan, inline or from a worker process;
- ``commanding``: position targets while engaged, PX4's hold stream and the demo's autonomy
  before;
- ``telemetry``: what is asked of the autopilot, and which messages are missing;
- ``feedback``: progress to the ground station.

The pipeline knows nothing of sockets or of whether it is flying or replaying: a live link and
a tlog feed it through the same calls (``on_mavlink``, ``on_datagram``, ``on_radio``, ``tick``,
see ``onboard.loop``), and what it sends goes to ``send`` (nowhere in a replay). Its decisions
depend only on the messages, their order and their local times, so a replay reproduces the live
estimate.
"""

from __future__ import annotations

import logging
from collections import Counter
from collections.abc import Callable

import numpy as np

from onboard.belief import Estimate
from onboard.config import Config
from onboard.engagement import State
from onboard.mavlink.codec import is_bad_signature, mavlink
from onboard.pipeline import commands
from onboard.pipeline.authority import Authority
from onboard.pipeline.commanding import Commander
from onboard.pipeline.feedback import Feedback
from onboard.pipeline.ingest import Ingest, Measurement
from onboard.pipeline.output import Output
from onboard.pipeline.params import Param, ParamServer
from onboard.pipeline.plans import TARGET_LEAD_S, Plans, timed_plan
from onboard.pipeline.telemetry import MISSING_GRACE_S, TelemetryRequests
from onboard.planning.base import Planner
from onboard.sensors import Pose
from onboard.vehicle import VehicleTracker

__all__ = ["MISSING_GRACE_S", "TARGET_LEAD_S", "Measurement", "Pipeline", "timed_plan"]

log = logging.getLogger("onboard.service")


class Pipeline:
    """State of one mission. ``send(msg, **kw)`` takes what the pipeline emits (None: nothing
    is sent); ``tlog`` (a ``TlogWriter``) records every message handled, in order; plans come
    from ``planner`` inline or from ``plan_submit(belief, pose, size_m)`` (a Future; the belief
    and pose in the grid's frame, ``size_m`` its side)."""

    def __init__(self, config: Config, planner: Planner | None = None,
                 send: Callable[..., None] | None = None, tlog=None,
                 plan_submit: Callable[[np.ndarray, Pose, float], object] | None = None):
        self.config = config
        self.grid = config.grid_geometry
        self.tlog = tlog
        self.rejects: Counter[str] = Counter()
        m = config.mavlink
        if m.any_system:
            log.warning("mavlink.any_system: the first autopilot heard is taken for the vehicle, "
                        "whatever its system id")  # fmt: skip
        self.vehicle = VehicleTracker(config.field.origin,
                                      max_age_ms=int(config.radio.max_age_s * 1000),
                                      future_ms=int(config.radio.future_s * 1000),
                                      system_id=None if m.any_system else m.system_id,
                                      max_speed_mps=config.safety.max_speed_mps)  # fmt: skip
        self.out = Output(config.mavlink.system_id, send, config.mavlink.component_id)
        self.ingest = Ingest(config, self.vehicle, self.out.mav, self.rejects)
        self.plans = Plans(config, planner, plan_submit, self.rejects)
        self.authority = Authority(config, self.vehicle, self.out.statustext,
                                   planner_ok=lambda: not self.plans.failing)
        self.commander = Commander(config, self.vehicle, self.authority, self.plans, self.out)
        self.telemetry = TelemetryRequests(config, self.vehicle, self.out)
        self.feedback = Feedback(config, self.out)
        self.params = ParamServer(lambda: self.config, apply=self._reconfigure,
                                  engaged=lambda: self.engagement.commanding,
                                  emit=self.out.emit, mav=self.out.mav,
                                  say=self.out.statustext)  # fmt: skip

    def _reconfigure(self, config: Config, param: Param) -> None:
        """A parameter that applies now: every part reads the new configuration from here on."""
        self.config = config
        for part in (self.ingest, self.plans, self.authority, self.commander, self.telemetry,
                     self.feedback):
            part.config = config
        if param.key == "radio.channel":
            channel = config.radio.channel
            if channel is None:  # the first heard from now on, this one until then
                self.ingest._auto_select = not self.ingest.applied
            else:
                self.ingest.select(channel)

    # -- inputs ----------------------------------------------------------------------------

    def on_mavlink(self, msg, local_s: float) -> None:
        """One received MAVLink message (live or from a log)."""
        kind = msg.get_type()
        if kind == "BAD_DATA":
            signature = is_bad_signature(msg)  # unsigned or forged
            self.rejects["mavlink.bad_signature" if signature else "mavlink.bad_data"] += 1
            return
        if self.tlog is not None:
            self.tlog.write(msg.get_msgbuf(), local_s)
        if kind == "DEBUG_VECT":
            self.ingest.debug_vect(msg)
            return
        if kind == "NAMED_VALUE_FLOAT":  # a reading where an input names it; nothing else
            if msg.get_srcComponent() != self.out.mav.srcComponent:
                self.ingest.named_value(msg)
            return
        if kind in ("COMMAND_LONG", "COMMAND_INT") and self._for_us(msg):
            self._command(msg)
            return
        if kind.startswith("PARAM_") and self._for_us(msg, any_component=(
                kind == "PARAM_REQUEST_LIST")):
            self.params.handle(msg)
            return
        foreign = self.vehicle.foreign
        if not self.vehicle.is_autopilot(msg):
            if self.vehicle.foreign != foreign:
                self.rejects["mavlink.foreign_system"] += 1
            return
        resets = self.vehicle.clock.resets
        understood = self.vehicle.handle(msg, local_s)
        if understood in ("clock_outlier", "bad_position", "bad_attitude",
                          "implausible_position"):
            self.rejects[f"vehicle.{understood}"] += 1
            if self.rejects[f"vehicle.{understood}"] in (1, 10, 100, 1000):
                log.warning("autopilot message ignored (%s: %d so far)", understood,
                            self.rejects[f"vehicle.{understood}"])  # fmt: skip
            return
        if self.vehicle.clock.resets != resets:
            self._clock_reset()
        if kind == "SYSTEM_TIME":
            self.ingest.clocks.system_time(msg)
        elif kind == "TIMESYNC":
            self.ingest.clocks.timesync_reply(msg, local_s)
        self.telemetry.observe(msg, local_s)
        if understood == "GLOBAL_POSITION_INT":
            self.ingest.retry_pending()
        elif understood == "GPS_RAW_INT":
            self.ingest.autopilot_accuracy(self.vehicle.status.h_acc_m)

    def _for_us(self, msg, any_component: bool = False) -> bool:
        """Addressed to this component (or to every component, where ``any_component``)."""
        target = getattr(msg, "target_system", None), getattr(msg, "target_component", None)
        ours = self.out.mav.srcSystem, self.out.mav.srcComponent
        return target == ours or (any_component and target in (
            (ours[0], mavlink.MAV_COMP_ID_ALL), (0, mavlink.MAV_COMP_ID_ALL)))

    def _command(self, msg) -> None:
        """A command to the service (``onboard.pipeline.commands``), always answered, so that a
        ground station does not wait or retry."""
        result = commands.handle(self, msg)
        if result == mavlink.MAV_RESULT_UNSUPPORTED:
            self.rejects["mavlink.command_unsupported"] += 1
        self.out.emit(self.out.mav.command_ack_encode(
            msg.command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()))

    def _clock_reset(self) -> None:
        """The autopilot's clock moved for good (it rebooted, or jumped): the pose history is
        gone with it, and readings stamped in the old clock can never be matched."""
        self.rejects["pose.clock_reset"] += len(self.ingest.pending)
        self.ingest.pending.clear()
        log.warning("the autopilot's clock jumped (a reboot?): pose history reset")
        self.out.statustext("emitter search: autopilot clock reset", mavlink.MAV_SEVERITY_WARNING)
        self.feedback.clock_reset()

    def on_datagram(self, data: bytes, local_s: float) -> None:
        """One datagram from the local radio source."""
        packet = self.ingest.datagram(data)
        if packet is not None and self.tlog is not None:
            self.tlog.write(packet, local_s)

    def on_radio(self, index: int, data: bytes, local_s: float) -> None:
        """One body or datagram from front end ``radio.inputs[index]``."""
        for packet in self.ingest.radio(index, data):
            if self.tlog is not None:
                self.tlog.write(packet, local_s)

    # -- periodic work ---------------------------------------------------------------------

    def tick(self, local_s: float) -> None:
        """Telemetry requests, engagement, planning, targets, feedback; call often (>= 50 Hz
        local)."""
        self.vehicle.clock.note_tick(local_s)
        # Before any vehicle clock: on a silent port only asking starts the telemetry.
        self.telemetry.tick(local_s)
        now = self.vehicle.clock.now_ms(local_s)
        if now is None:
            return
        ts1 = self.ingest.clocks.request_due(local_s)
        if ts1 is not None:  # the companion clock's round trips (onboard.radio.clock)
            self.out.emit(self.out.mav.timesync_encode(0, ts1))
        transition = self.authority.update(local_s)
        if transition is not None and transition.new == State.ENGAGED:
            self.commander.engaged(now)
        self.commander.tick(now, local_s, self.ingest.belief)
        ingest = self.ingest
        self.feedback.tick(now, self.estimate, self.applied, self.rejects, self.channels,
                           (ingest.selected, ingest.applied_by_channel))

    def channels(self) -> tuple[int, dict[int, Callable[[], Estimate]]]:
        """The channel searched and, for every other channel with readings, its estimate (a
        function: computed only where it is used)."""
        ingest = self.ingest
        return ingest.selected, {c: b.estimate for c, b in sorted(ingest.beliefs.items())
                                 if b.filter.updates and c != ingest.selected}  # fmt: skip

    def channel_summaries(self) -> dict[str, dict]:
        """Every channel's estimate, by channel (strings: JSON keys), for the summaries."""
        out = {}
        for channel, e in self.ingest.estimates().items():
            out[str(channel)] = {
                "estimate_ned": [e.mean_north_m, e.mean_east_m],
                "estimate_lat_lon_deg": list(e.lat_lon(self.config.field.origin)),
                "radius90_m": e.radius90_m, "status": e.status, "p_outside": e.p_outside,
                "p_absent": e.p_absent, "readings": self.ingest.applied_by_channel[channel],
                "selected": channel == self.ingest.selected,
            }
        return out

    # -- state, for the service, checkpoints and summaries ---------------------------------

    @property
    def filter(self):
        return self.ingest.filter

    @property
    def measurements(self) -> list[Measurement]:
        return self.ingest.measurements

    @measurements.setter
    def measurements(self, value: list[Measurement]) -> None:
        self.ingest.measurements = value

    @property
    def applied(self) -> int:
        """Readings applied to the belief since the mission began (``measurements`` keeps the
        newest ``RECORD_MAX``)."""
        return self.ingest.applied

    @applied.setter
    def applied(self, value: int) -> None:
        self.ingest.applied = value

    @property
    def pending(self):
        return self.ingest.pending

    @property
    def engagement(self):
        return self.authority.engagement

    @engagement.setter
    def engagement(self, value) -> None:
        self.authority.engagement = value

    @property
    def ever_engaged(self) -> bool:
        return self.authority.ever_engaged

    @ever_engaged.setter
    def ever_engaged(self, value: bool) -> None:
        self.authority.ever_engaged = value

    @property
    def targets_sent(self) -> int:
        return self.commander.targets_sent

    @targets_sent.setter
    def targets_sent(self, value: int) -> None:
        self.commander.targets_sent = value

    @property
    def hold_setpoints(self) -> int:
        return self.commander.hold_setpoints

    @hold_setpoints.setter
    def hold_setpoints(self, value: int) -> None:
        self.commander.hold_setpoints = value

    @property
    def plan_times_ms(self) -> list[float]:
        return self.plans.times_ms

    def estimate(self) -> Estimate:
        return self.ingest.belief.estimate()

    def trajectory_ne(self) -> np.ndarray:
        """Measurement poses (north, east) in metres, shape (M, 2)."""
        return np.array([[m.pose.north_m, m.pose.east_m]
                         for m in self.measurements]).reshape(-1, 2)  # fmt: skip
