"""Readings in: decode, match each to the vehicle's pose at its own timestamp, update the belief.

Readings arrive as UDP JSON, from the front ends of ``radio.inputs`` (``onboard.radio.inputs``)
or as NAMED_VALUE_FLOAT (each re-encoded as the DEBUG_VECT the tlog carries, stamped in boot
time, and applied as logged, float32 fields included, so that a replay applies the same values),
or as DEBUG_VECT over MAVLink: from the vehicle's payload component, or from the service's own
component in a tlog (its logged readings). Epoch stamps are mapped to boot time
(``onboard.radio.clock``); bearings from the nose are made absolute with the yaw at the
reading's own time. A reading whose pose is not known yet waits, in order, for the position
after it.

Each channel heard (a frequency or a tag id) has its own belief, up to ``radio.max_channels``;
the selected one (``radio.channel``, or the first heard) is the one searched.
"""

from __future__ import annotations

import logging
import math
import struct
from collections import Counter, deque
from dataclasses import dataclass, replace

from onboard.belief import Estimate, HistogramFilter
from onboard.config import Config
from onboard.mavlink import codec
from onboard.mavlink.codec import mavlink
from onboard.radio import inputs
from onboard.radio.clock import ClockError, EpochClocks
from onboard.radio.wire import (
    BearingReading,
    EpochStamped,
    FovReading,
    Reading,
    RssiReading,
    WireError,
    decode_json,
)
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
    channel: int = 0


class Ingest:
    """The belief and the readings applied to it; rejections counted in ``rejects``."""

    def __init__(self, config: Config, vehicle: VehicleTracker, encoder, rejects: Counter):
        self.config = config
        self.sensor = config.sensor_for()
        # One belief per channel, each on a grid fixed on the field or following its belief
        # (``area.follow``); ``selected`` is searched. With no channel configured the first
        # one heard is selected (until then the belief waits under channel 0).
        self.beliefs: dict[int, WindowedFilter] = {}
        self._autopilot_sigma_m = 0.0  # GPS_RAW_INT h_acc, m; 0 until one is given
        self.selected = config.radio.channel or 0
        self._auto_select = config.radio.channel is None
        self.belief  # noqa: B018 (the selected channel's belief exists from the start)
        self.clocks = EpochClocks(vehicle.clock, config.radio.timesync_period_s)
        self.vehicle = vehicle
        self.rejects = rejects
        self._encoder = encoder
        self._decoder = mavlink.MAVLink(None)
        self._inputs = [(inp, inputs.decoder_for(inp) if inp.kind != "named_value_float"
                         else None) for inp in config.radio.inputs]  # fmt: skip
        self.pending: deque[tuple[Reading, float]] = deque()
        self.measurements: list[Measurement] = []
        self.applied = 0  # every reading applied to a belief, kept or not
        self.applied_by_channel: Counter[int] = Counter()
        self._last_ms: dict[str, int] = {}  # source -> time of its last accepted reading
        self.clock_sigma_ms: deque[float] = deque(maxlen=1000)  # of the newest epoch stamps

    def _new_belief(self) -> WindowedFilter:
        belief = WindowedFilter(HistogramFilter.from_config(
            self.config.filter, self.config.grid_geometry, self.sensor), self.config.zoom())
        belief.filter.position_sigma_m = self.position_sigma_m
        return belief

    @property
    def position_sigma_m(self) -> float:
        """The vehicle's horizontal position error every disc includes, m (1 sigma an axis):
        ``filter.position_sigma_m``, or the autopilot's own figure."""
        fixed = self.config.filter.position_sigma_m
        return fixed if fixed is not None else self._autopilot_sigma_m

    def autopilot_accuracy(self, h_acc_m: float | None) -> None:
        """The autopilot's horizontal accuracy (GPS_RAW_INT ``h_acc``; None: it gives none)."""
        self._autopilot_sigma_m = h_acc_m or 0.0
        for belief in self.beliefs.values():
            belief.filter.position_sigma_m = self.position_sigma_m

    @property
    def belief(self) -> WindowedFilter:
        """The selected channel's belief."""
        if self.selected not in self.beliefs:
            self.beliefs[self.selected] = self._new_belief()
        return self.beliefs[self.selected]

    def select(self, channel: int) -> None:
        """Search ``channel`` from now on (its belief as learnt so far, or the prior)."""
        self.selected = channel
        self._auto_select = False
        self.belief  # noqa: B018

    def reset(self, channel: int) -> None:
        """``channel``'s belief back to the prior (on the configured area)."""
        if channel in self.beliefs:
            self.beliefs[channel] = self._new_belief()
            log.info("channel %d: belief reset to the prior", channel)

    def _belief_for(self, channel: int) -> WindowedFilter | None:
        """The belief a reading on ``channel`` updates; None when no more channels fit."""
        if self._auto_select:
            self._auto_select = False
            idle = self.beliefs.get(self.selected)
            if channel != self.selected and idle is not None and idle.filter.updates == 0:
                del self.beliefs[self.selected]
            self.selected = channel
        if channel not in self.beliefs:
            if len(self.beliefs) >= self.config.radio.max_channels:
                return None
            self.beliefs[channel] = self._new_belief()
            log.info("radio channel %d heard: a belief of its own", channel)
        return self.beliefs[channel]

    @property
    def filter(self) -> HistogramFilter:
        """The selected belief's filter, on the current window's grid."""
        return self.belief.filter

    def estimates(self) -> dict[int, Estimate]:
        """Every channel's estimate."""
        return {c: b.estimate() for c, b in sorted(self.beliefs.items())}

    def datagram(self, data: bytes) -> bytes | None:
        """One datagram of the project's JSON (``radio.udp_listen``); returns the DEBUG_VECT
        packet that logs it (None if rejected)."""
        try:
            item = decode_json(data)
        except WireError as e:
            self.rejects[f"udp.{e.reason}"] += 1
            log.debug("radio datagram rejected: %s", e)
            return None
        return self._accept(item, "udp", "udp")

    def radio(self, index: int, data: bytes) -> list[bytes]:
        """One body or datagram of front end ``radio.inputs[index]``; the packets that log the
        readings it held."""
        inp, decode = self._inputs[index]
        source = f"input{index}"
        packets = []
        for item in decode(data):
            if isinstance(item, WireError):
                reason = item.reason.split(".")[-1]
                self.rejects[f"{inp.kind}.{reason}"] += 1
                log.debug("%s rejected: %s", inp.kind, item)
                continue
            if isinstance(item, EpochStamped) and inp.clock_offset_ms:
                item = replace(item, epoch_ms=item.epoch_ms - inp.clock_offset_ms)
            if inp.channel is not None:
                item = self._on_channel(item, inp.channel)
            packet = self._accept(item, inp.kind, source)
            if packet is not None:
                packets.append(packet)
        return packets

    def named_value(self, msg) -> None:
        """A NAMED_VALUE_FLOAT from the vehicle's system: a reading when an input names it."""
        name = msg.name.decode(errors="replace") if isinstance(msg.name, bytes) else msg.name
        name = name.rstrip("\x00")
        for index, (inp, _) in enumerate(self._inputs):
            if inp.kind == "named_value_float" and inp.name == name:
                if msg.get_srcSystem() != (self.vehicle.system_id or self.config.mavlink.system_id):
                    self.rejects["mavlink.foreign_system"] += 1
                    return
                reading = inputs.named_value_reading(inp, int(msg.time_boot_ms), float(msg.value))
                # The message itself is in the tlog, and a replay reads it again: no DEBUG_VECT.
                self._accept(reading, inp.kind, f"input{index}")
                return
        return

    @staticmethod
    def _on_channel(item, channel: int):
        if isinstance(item, EpochStamped):
            return replace(item, reading=replace(item.reading, channel=channel))
        return replace(item, channel=channel)

    def _accept(self, item: Reading | EpochStamped, kind: str, source: str) -> bytes | None:
        """Stamp a reading in boot time, log it as its DEBUG_VECT and apply it as logged."""
        if isinstance(item, EpochStamped):
            try:
                boot_ms, sigma_ms = self.clocks.to_boot_ms(item.epoch_ms, item.clock)
            except ClockError as e:
                self.rejects[f"clock.{e.reason}"] += 1
                return None
            if not 0 <= boot_ms < 2**32:
                self.rejects["clock.out_of_range"] += 1
                return None
            if math.isfinite(sigma_ms):
                self.clock_sigma_ms.append(sigma_ms)
            item = replace(item.reading, time_boot_ms=int(round(boot_ms)))
        try:
            packet = codec.encode_reading(self._encoder, item).pack(self._encoder)
        except (OverflowError, struct.error):  # beyond float32: the log could not carry it
            self.rejects[f"{kind}.unrepresentable"] += 1
            return None
        self.reading(codec.decode_reading(self._decoder.decode(bytearray(packet))), source)
        return packet

    def _paced(self, source: str, t_ms: int) -> bool:
        """At most one reading per ``radio.min_interval_ms`` of its own time from each source
        and channel; the rest of a flood (and exact repeats) are dropped and counted."""
        gap = self.config.radio.min_interval_ms
        last = self._last_ms.get(source)
        if last is not None and abs(t_ms - last) < max(gap, 1):
            self.rejects["reading.duplicate" if t_ms == last else "reading.rate_limited"] += 1
            return False
        self._last_ms[source] = t_ms
        return True

    def debug_vect(self, msg) -> None:
        """A DEBUG_VECT: a reading from the vehicle's payload, or the service's own (logged)."""
        try:
            reading = codec.decode_reading(msg)
        except WireError as e:
            self.rejects[f"mavlink.{e.reason}"] += 1
            return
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
        # The service's own are its readings as logged: a replay paces them as they were (each
        # input by itself; one source for all of them in a log, so at most what one paced).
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
        if isinstance(reading, RssiReading):
            if self.sensor.modality != "rssi":
                raise ValueError("wrong_modality")
            return self.sensor.validate(reading.rssi_dbm)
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
        if source is not None and not self._paced(f"{source}/{reading.channel}",
                                                  reading.time_boot_ms):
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
        relative = isinstance(reading, BearingReading) and reading.relative
        if (self.sensor.modality == "fov" or relative) and not math.isfinite(pose.yaw_deg):
            self.rejects["pose.no_attitude"] += 1
            return True
        if relative:  # from the nose: the yaw at the reading's own time makes it absolute
            z = float(math.fmod(z + pose.yaw_deg, 360.0)) % 360.0
        belief = self._belief_for(reading.channel)
        if belief is None:
            self.rejects["reading.too_many_channels"] += 1
            return True
        if belief.update(z, pose):
            w = belief.window
            log.info("the grid of channel %d follows the belief: now %.1f m wide at north %.1f "
                     "east %.1f m", reading.channel, w.size_m, w.north_m, w.east_m)
        self.measurements.append(Measurement(reading.time_boot_ms, pose, float(z),
                                             belief.estimate(), reading.channel))  # fmt: skip
        self.applied += 1
        self.applied_by_channel[reading.channel] += 1
        if len(self.measurements) > RECORD_MAX:  # a bounded flight record: the oldest tenth goes
            del self.measurements[: RECORD_MAX // 10]
        return True

    def retry_pending(self) -> None:
        """After a new position: the readings that waited for it, in order."""
        waiting = self.pending
        self.pending = deque()
        for reading, z in waiting:
            self._match_and_apply(reading, z)
