"""Asking the autopilot for the telemetry the pipeline needs (``onboard.mavlink.streams``), from
its first heartbeat on, and telling the operator which messages do not come."""

from __future__ import annotations

import logging
import math

from onboard.config import Config
from onboard.mavlink.codec import mavlink
from onboard.mavlink.streams import StreamRequester, encode_request
from onboard.pipeline.output import Output, packed
from onboard.vehicle import VehicleTracker

log = logging.getLogger("onboard.service")

# Local seconds a requested message may be absent before the operator is told, and how often
# the list is repeated while it stays incomplete.
MISSING_GRACE_S = 3.0
MISSING_REPEAT_S = 30.0


def wanted_telemetry(config: Config, autopilot: int) -> dict[str, float]:
    """Messages the service asks for, Hz: pose, mode, landed state, health, home, and UTC for
    front ends that stamp in it."""
    m = config.mavlink
    px4 = autopilot == mavlink.MAV_AUTOPILOT_PX4
    wanted = {
        # A pilot's mode change shows only in HEARTBEAT: ask for it at 4 Hz so the service
        # stops commanding within a quarter second of it.
        "HEARTBEAT": 4.0,
        "GLOBAL_POSITION_INT": m.position_hz,
        "ATTITUDE": m.attitude_hz,
        "EXTENDED_SYS_STATE": 1.0,
        "SYS_STATUS": 1.0,
        "GPS_RAW_INT": 2.0,
        "ESTIMATOR_STATUS" if px4 else "EKF_STATUS_REPORT": 2.0,
        "HOME_POSITION": 0.5,
    }
    if any(inp.clock == "utc" for inp in config.radio.inputs):
        wanted["SYSTEM_TIME"] = 1.0  # the UTC reference of front ends stamped in GPS time
    return wanted


class TelemetryRequests:
    """Made on the vehicle's first heartbeat; needs no vehicle clock to start (a silent port
    has none), and judges the rates on the vehicle's clock once there is one."""

    def __init__(self, config: Config, vehicle: VehicleTracker, out: Output):
        self.config = config
        self.vehicle = vehicle
        self.out = out
        self.streams: StreamRequester | None = None
        self._missing: tuple[str, ...] = ()
        self._missing_said_s = -math.inf

    def _vehicle_s(self, local_s: float) -> float | None:
        now_ms = self.vehicle.clock.now_ms(local_s)
        return None if now_ms is None else now_ms / 1000.0

    def observe(self, msg, local_s: float) -> None:
        """One message from the autopilot (after the vehicle tracker has seen it)."""
        if self.streams is None:
            return
        kind = msg.get_type()
        self.streams.observe(kind, self._vehicle_s(local_s))
        if kind == "COMMAND_ACK":
            self.streams.on_ack(msg.command, msg.result)

    def tick(self, local_s: float) -> None:
        hb = self.vehicle.status.heartbeat
        target = self.vehicle.system_id
        if hb is None or target is None:
            return
        if self.streams is None:
            self.streams = StreamRequester(wanted_telemetry(self.config, hb.autopilot),
                                           use_data_streams=hb.autopilot != (
                                               mavlink.MAV_AUTOPILOT_PX4))  # fmt: skip
        vehicle_s = self._vehicle_s(local_s)
        for r in self.streams.due(local_s, vehicle_s, self.vehicle.clock.rate):
            self.out.emit(encode_request(self.out.mav, target, r))
        missing = tuple(self.streams.missing(local_s, vehicle_s, MISSING_GRACE_S))
        if missing == self._missing and not (
            missing and local_s - self._missing_said_s >= MISSING_REPEAT_S
        ):
            return
        if missing:
            log.warning("telemetry requested but not arriving: %s", ", ".join(missing))
            for text in packed("no telemetry:", missing):
                self.out.statustext(text, mavlink.MAV_SEVERITY_WARNING)
        elif self._missing:
            log.info("telemetry: every requested message arrives")
        self._missing, self._missing_said_s = missing, local_s
