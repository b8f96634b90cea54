"""Readings in: decode, match each to the vehicle's pose at its own timestamp, update the belief.

Readings arrive as UDP JSON (re-encoded as the DEBUG_VECT the tlog carries, and applied as
logged, float32 fields included, so that a replay applies the same values) or as DEBUG_VECT over
MAVLink: from the vehicle's payload component, or from the service's own component in a tlog
(its logged UDP readings). A reading whose pose is not known yet waits, in order, for the
position after it.
"""

from __future__ import annotations

import logging
import math
import struct
from collections import Counter, deque
from dataclasses import dataclass

from onboard.belief import Estimate, HistogramFilter
from onboard.config import Config
from onboard.mavlink import codec
from onboard.mavlink.codec import mavlink
from onboard.radio.wire import BearingReading, FovReading, Reading, WireError, decode_json
from onboard.sensors import FovSensor, Pose
from onboard.vehicle import PoseRejected, VehicleTracker
from onboard.window import WindowedFilter

log = logging.getLogger("onboard.service")

# Applied readings kept in memory (about 1.4 kB each): the newest, for the summary's trajectory
# and the checkpoint; ``Ingest.applied`` counts them all.
RECORD_MAX = 20_000


@dataclass(frozen=True)
class Measurement:
    """One reading applied to the belief: where, when, what, and the estimate after it."""

    time_boot_ms: int
    pose: Pose
    z: float
    estimate: Estimate


class Ingest:
    """The belief and the readings applied to it; rejections counted in ``rejects``."""

    def __init__(self, config: Config, vehicle: VehicleTracker, encoder, rejects: Counter):
        self.config = config
        self.sensor = config.sensor_for()
        # The belief, on a grid fixed on the field or following the belief (``area.follow``).
        self.belief = WindowedFilter(HistogramFilter.from_config(
            config.filter, config.grid_geometry, self.sensor), config.zoom())  # fmt: skip
        self.vehicle = vehicle
        self.rejects = rejects
        self._encoder = encoder
        self._decoder = mavlink.MAVLink(None)
        self.pending: deque[tuple[Reading, float]] = deque()
        self.measurements: list[Measurement] = []
        self.applied = 0  # every reading applied to the belief, kept or not
        self._last_ms: dict[str, int] = {}  # source -> time of its last accepted reading

    @property
    def filter(self) -> HistogramFilter:
        """The belief's filter, on the current window's grid."""
        return self.belief.filter

    def datagram(self, data: bytes) -> bytes | None:
        """One radio datagram; returns the DEBUG_VECT packet that logs it (None if rejected)."""
        try:
            reading = decode_json(data)
        except WireError as e:
            self.rejects[f"udp.{e.reason}"] += 1
            log.debug("radio datagram rejected: %s", e)
            return None
        try:
            packet = codec.encode_reading(self._encoder, reading).pack(self._encoder)
        except (OverflowError, struct.error):  # beyond float32: the log could not carry it
            self.rejects["udp.unrepresentable"] += 1
            return None
        self.reading(codec.decode_reading(self._decoder.decode(bytearray(packet))), "udp")
        return packet

    def _paced(self, source: str, t_ms: int) -> bool:
        """At most one reading per ``radio.min_interval_ms`` of its own time from each source;
        the rest of a flood (and exact repeats) are dropped and counted."""
        gap = self.config.radio.min_interval_ms
        last = self._last_ms.get(source)
        if last is not None and abs(t_ms - last) < max(gap, 1):
            self.rejects["reading.duplicate" if t_ms == last else "reading.rate_limited"] += 1
            return False
        self._last_ms[source] = t_ms
        return True

    def debug_vect(self, msg) -> None:
        """A DEBUG_VECT: a reading from the vehicle's payload, or the service's own (logged)."""
        reading = codec.decode_reading(msg)
        if reading is None:
            return
        own = (msg.get_srcSystem(), msg.get_srcComponent()) == (
            self._encoder.srcSystem, self._encoder.srcComponent)
        if not own:
            if not self.config.radio.mavlink_payload:
                self.rejects["mavlink.payload_disabled"] += 1
                return
            sysid = self.vehicle.system_id or self.config.mavlink.system_id
            if msg.get_srcSystem() != sysid:
                self.rejects["mavlink.foreign_system"] += 1
                return
        # The service's own are its UDP readings as logged: a replay paces them as they were.
        self.reading(reading, "udp" if own else f"mavlink.{msg.get_srcComponent()}")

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

    def reading(self, reading: Reading, source: str | None = None) -> None:
        """One reading from ``source`` (None: not paced)."""
        try:
            z = self._measurement_value(reading)
        except ValueError as e:
            reason = str(e) if str(e) in ("wrong_modality", "unknown_reading") else "out_of_range"
            self.rejects[f"reading.{reason}"] += 1
            log.debug("reading rejected (%s): %s", reason, reading)
            return
        if source is not None and not self._paced(source, reading.time_boot_ms):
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
        if self.belief.update(z, pose):
            w = self.belief.window
            log.info("the grid follows the belief: now %.1f m wide at north %.1f east %.1f m",
                     w.size_m, w.north_m, w.east_m)
        self.measurements.append(
            Measurement(reading.time_boot_ms, pose, float(z), self.belief.estimate())
        )
        self.applied += 1
        if len(self.measurements) > RECORD_MAX:  # a bounded flight record: the oldest tenth goes
            del self.measurements[: RECORD_MAX // 10]
        return True

    def retry_pending(self) -> None:
        """After a new position: the readings that waited for it, in order."""
        waiting = self.pending
        self.pending = deque()
        for reading, z in waiting:
            self._match_and_apply(reading, z)
