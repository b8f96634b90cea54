"""The whole simulated vehicle: clock, autopilot, links, radio payload and faults, in one loop.

One thread owns every socket (pymavlink objects are not thread-safe, docs/conventions.md §8). Each
iteration runs the physics steps that are due, then waits for input until the next step is
due. Everything that happens in simulated time (telemetry, radio readings, fault schedule)
is decided inside ``_step``, so the physics and the fault/radio random draws are a function
of the seed and of *when* (in simulated time) commands arrive.
"""

from __future__ import annotations

import math
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from onboard.geometry import GeoOrigin
from onboard.mavlink import signing
from onboard.sensors import BearingSensor, FovSensor, RssiSensor
from onboard.simulate import GaussMarkov
from sim_bridge.autopilot import Autopilot, AutopilotConfig
from sim_bridge.clock import ClockConfig, SimClock, sim_utc_ms
from sim_bridge.commands import CommandHandler
from sim_bridge.faults import FaultConfig, LinkImpairment, RadioImpairment
from sim_bridge.kraken import KrakenEmulatorConfig, KrakenRadioOutput
from sim_bridge.links import LinkHub, LinkSpec
from sim_bridge.mav import Encoder, mavlink
from sim_bridge.radio import (
    Emitter,
    FovStrengthModel,
    MavlinkRadioOutput,
    RadioPayload,
    UdpRadioOutput,
    check_emitter_channels,
)
from sim_bridge.telemetry import TelemetryScheduler
from sim_bridge.vehicle import VehicleConfig

DEFAULT_LISTEN = ("tcp:127.0.0.1:5760",)
DEFAULT_CONNECT = ("udpout:127.0.0.1:14550",)
DEFAULT_RADIO_UDP = ("127.0.0.1", 14580)
# The longest MAVLink 2 frame: header, 255 payload bytes, CRC and signature.
MAX_FRAME_BYTES = 280
REPLAY_AGE_S = 1.0  # how old a genuine frame a forger replays is, at least (s)


@dataclass(frozen=True)
class FieldConfig:
    """The search field: south-west corner (latitude/longitude deg) and side, m."""

    origin_lat_deg: float | None = None
    origin_lon_deg: float | None = None
    size_m: float = 200.0


@dataclass(frozen=True)
class EmitterConfig:
    """Exactly one of ``field_ne_m`` (north, east from the field corner, m) or ``latlon``
    (deg); neither gives a uniform random position in the field (from the seed). ``channel``:
    the one its readings carry (a frequency in kHz)."""

    field_ne_m: tuple[float, float] | None = None
    latlon: tuple[float, float] | None = None
    channel: int = 0

    def __post_init__(self):
        if self.field_ne_m is not None and self.latlon is not None:
            raise ValueError("emitter: give field_ne_m or latlon, not both")


@dataclass(frozen=True)
class RadioConfig:
    """Payload: ``sensor`` (None = no payload), reading rate (Hz), output ``udp``/``mavlink``/
    ``kraken`` (an emulated KrakenSDR serving HTTP, ``kraken``; bearing sensor only)."""

    sensor: BearingSensor | FovSensor | RssiSensor | None = field(default_factory=FovSensor)
    rate_hz: float = 1.0
    output: str = "udp"
    udp_target: tuple[str, int] = DEFAULT_RADIO_UDP
    strength: FovStrengthModel = field(default_factory=FovStrengthModel)
    kraken: KrakenEmulatorConfig = field(default_factory=KrakenEmulatorConfig)

    def __post_init__(self):
        if self.output not in ("udp", "mavlink", "kraken"):
            raise ValueError(f"radio output must be 'udp', 'mavlink' or 'kraken', got "
                             f"{self.output!r}")  # fmt: skip
        if self.output == "kraken" and not isinstance(self.sensor, BearingSensor):
            raise ValueError("a KrakenSDR output needs the bearing sensor")
        if not (0 < self.rate_hz <= 100):
            raise ValueError(f"radio rate_hz must be in (0, 100], got {self.rate_hz!r}")


@dataclass(frozen=True)
class BridgeConfig:
    autopilot: AutopilotConfig = field(default_factory=AutopilotConfig)
    vehicle: VehicleConfig = field(default_factory=VehicleConfig)
    clock: ClockConfig = field(default_factory=ClockConfig)
    listen: tuple[str, ...] = DEFAULT_LISTEN
    connect: tuple[str, ...] = DEFAULT_CONNECT
    search_field: FieldConfig = field(default_factory=FieldConfig)
    emitter: EmitterConfig = field(default_factory=EmitterConfig)
    # Further emitters, each measured on its own channel every reading period.
    more_emitters: tuple[EmitterConfig, ...] = ()
    radio: RadioConfig = field(default_factory=RadioConfig)
    faults: FaultConfig = field(default_factory=FaultConfig)
    seed: int = 0
    echo_statustext: bool = False
    signing_key: bytes | None = None  # MAVLink 2 signing (32 bytes): sign all, verify all
    # Stream all telemetry on every link from boot, ArduPilot flavour included (whose links
    # are otherwise silent but for HEARTBEAT until asked, as ArduPilot's are by default).
    free_streams: bool = False

    def __post_init__(self):
        check_emitter_channels((self.emitter, *self.more_emitters))


class Bridge:
    """Builds every part from a BridgeConfig and runs the loop (``run`` or ``start``)."""

    def __init__(self, config: BridgeConfig):
        self.config = config
        # Streams added later (the KrakenSDR emulator's, the GPS error's) leave the first ones
        # as they were.
        seeds = np.random.SeedSequence(config.seed).spawn(6)
        rng_emitter, rng_radio, rng_link, rng_radio_faults, rng_kraken, rng_gps = (
            np.random.default_rng(s) for s in seeds)
        ap_cfg = config.autopilot
        self.clock = SimClock(config.clock)
        self.encoder = Encoder(ap_cfg.system_id, ap_cfg.component_id)
        specs = [LinkSpec.parse(s, listen=True) for s in config.listen]
        specs += [LinkSpec.parse(s, listen=False) for s in config.connect]
        self.hub = LinkHub(specs, LinkImpairment(config.faults.link, rng_link),
                           signing_key=config.signing_key)
        self.autopilot = Autopilot(ap_cfg, config.vehicle, self.encoder.mav, self._broadcast)
        for mc in config.faults.pilot.mode_changes:
            self.autopilot.flavour.mode(mc.mode)  # unknown names fail now, not mid-flight
        # Stream rates per link (a port, as ArduPilot's serial ports and PX4's instances).
        self.telemetry = [TelemetryScheduler(self.autopilot.link_intervals(config.free_streams))
                          for _ in self.hub.links]
        self.commands = CommandHandler(self.autopilot, self.encoder.mav)
        home = ap_cfg.home
        f = config.search_field
        field_origin = GeoOrigin(
            home.lat_deg if f.origin_lat_deg is None else f.origin_lat_deg,
            home.lon_deg if f.origin_lon_deg is None else f.origin_lon_deg, home.alt_m)
        self.emitters = [Emitter.place(field_origin, home, field_ne_m=e.field_ne_m,
                                       latlon=e.latlon, field_size_m=f.size_m, rng=rng_emitter,
                                       channel=e.channel)
                         for e in (config.emitter, *config.more_emitters)]  # fmt: skip
        self.emitter = self.emitters[0]
        self.payload: RadioPayload | None = None
        self.radio_out = None
        rc = config.radio
        if rc.sensor is not None:
            self.payload = RadioPayload(rc.sensor, self.emitter, rc.strength,
                                        RadioImpairment(config.faults.radio, rng_radio_faults),
                                        rng_radio)
            if rc.output == "udp":
                self.radio_out = UdpRadioOutput(*rc.udp_target)
            elif rc.output == "kraken":
                self.radio_out = KrakenRadioOutput(rc.kraken, rc.strength, rng_kraken)
            else:
                self.radio_out = MavlinkRadioOutput(ap_cfg.system_id, self._send_payload)
        self._next_radio_s = 1.0 / rc.rate_hz
        self._next_payload_hb_s = 0.0
        if config.signing_key is not None:
            start = signing.initial_timestamp(None, time.time())
            signing.apply(self.encoder.mav, config.signing_key, start)
            if isinstance(self.radio_out, MavlinkRadioOutput):
                signing.apply(self.radio_out.encoder.mav, config.signing_key, start, link_id=1)
        self._self_ids = {(ap_cfg.system_id, ap_cfg.component_id)}
        if isinstance(self.radio_out, MavlinkRadioOutput):
            self._self_ids.add((ap_cfg.system_id, self.radio_out.encoder.component_id))
        self._gps_lost = False
        gps = config.faults.gps  # the receiver's (north, east) error, m
        self._gps_error = (GaussMarkov(gps.error_m, gps.error_tau_s, rng_gps)
                           if gps.error_m > 0 else None)  # fmt: skip
        self._mode_changes = sorted(config.faults.pilot.mode_changes, key=lambda m: m.t_s)
        self._clock_restarts = sorted(config.faults.autopilot.clock_restarts)
        self._forgeries = sorted(config.faults.link.forgeries)
        # Genuine GLOBAL_POSITION_INT frames, (time, bytes), from the newest one at least
        # REPLAY_AGE_S old (the first) on: what a forger replays (``_forge``).
        self._position_frames: deque[tuple[float, bytes]] = deque()
        self.forged_sent = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.readings_sent = 0
        self.error: BaseException | None = None

    # -- output ---------------------------------------------------------------------------------

    @property
    def now_s(self) -> float:
        return self.clock.now_s

    def _broadcast(self, msg) -> None:
        if msg is None:
            return
        if self.config.echo_statustext and msg.get_type() == "STATUSTEXT":
            print(f"[{self.now_s:9.2f}] {msg.text}", file=sys.stderr, flush=True)
        self.hub.send(self.encoder.pack(msg), self.now_s)

    def _send_payload(self, data: bytes) -> None:
        self.hub.send(data, self.now_s)

    # -- simulation step ------------------------------------------------------------------------

    def _faults_step(self, t: float) -> None:
        gps = self.config.faults.gps
        if self._gps_error is not None:
            self.autopilot.set_gps_error(self._gps_error.step(self.clock.config.step_s),
                                         gps.error_m)  # fmt: skip
        lost = any(iv.contains(t) for iv in gps.loss)
        if lost != self._gps_lost:
            self._gps_lost = lost
            self.autopilot.set_gps_lost(lost)
        while self._mode_changes and self._mode_changes[0].t_s <= t:
            self.autopilot.pilot_mode_change(self._mode_changes.pop(0).mode)
        while self._clock_restarts and self._clock_restarts[0] <= t:
            self._clock_restarts.pop(0)
            self.autopilot.boot_s = t
            self.autopilot.status_text("Clock restarted (simulated reboot)")
        while self._forgeries and self._forgeries[0] <= t:
            self._forgeries.pop(0)
            self._forge()
        self.hub.inject_garbage(t)

    def _forge(self) -> None:
        """A stranger without the key speaks for the autopilot (``link.forgeries``)."""
        ap = self.config.autopilot
        forger = mavlink.MAVLink(None, srcSystem=ap.system_id, srcComponent=ap.component_id)
        key = self.config.signing_key or bytes(32)
        forger.signing.secret_key = bytes(b ^ 0x5A for b in key)  # not the key
        forger.signing.sign_outgoing = True
        ahead = 3 * 3600 * 100_000  # three hours, in the 10 us units of signing timestamps
        forger.signing.timestamp = signing.initial_timestamp(None, time.time()) + ahead
        lat, lon, _ = ap.home.ned_to_geodetic(10_000.0, 0.0)
        frame = forger.global_position_int_encode(
            self.autopilot.time_boot_ms, int(lat * 1e7), int(lon * 1e7),
            int(ap.home.alt_m * 1000) + 30_000, 30_000, 0, 0, 0, 0).pack(forger)
        frames = [frame]
        if self._position_frames:
            frames.append(self._position_frames[0][1])
        # Link garbage before may end in what reads as the start of a long frame, which would
        # swallow these whole: a frame's length of zeros completes it (as bad data) first.
        self.hub.inject(bytes(MAX_FRAME_BYTES))
        for data in frames:
            self.hub.inject(data)
            self.forged_sent += 1

    def _keep_position_frame(self, t: float, frame: bytes) -> None:
        """Keep a genuine position frame for a forger to replay, and drop those before the
        newest one at least ``REPLAY_AGE_S`` old (the forger replays that one).

        Not the very last: a lossy link may have dropped that one, and a frame the receiver never
        saw is, to it, a late genuine frame and no replay. The frames sent since (of the position
        stream and of every other message in the autopilot's signing stream) have moved the
        stream's timestamp past an older one's. Early in a flight the oldest is replayed.
        """
        frames = self._position_frames
        frames.append((t, frame))
        while len(frames) > 1 and frames[1][0] <= t - REPLAY_AGE_S:
            frames.popleft()

    def _radio_step(self, t: float) -> None:
        if self.payload is None:
            return
        out = self.radio_out
        if isinstance(out, MavlinkRadioOutput) and t >= self._next_payload_hb_s:
            self._next_payload_hb_s = t + 1.0
            out.heartbeat()
        if isinstance(out, UdpRadioOutput):
            for _ in range(self.payload.impairment.garbage.count_due(t)):
                out.send_raw(self.payload.garbage(self.autopilot.time_boot_ms))
        elif isinstance(out, KrakenRadioOutput):
            for _ in range(self.payload.impairment.garbage.count_due(t)):
                out.send_garbage(int(sim_utc_ms(t)))
        if t + 1e-9 < self._next_radio_s:
            return
        self._next_radio_s += 1.0 / self.config.radio.rate_hz
        n, e, yaw = self.autopilot.true_pose()
        readings = [(em, r) for em in self.emitters if (r := self.payload.measure(
            self.autopilot.time_boot_ms, t, n, e, yaw, em)) is not None]  # fmt: skip
        if isinstance(out, KrakenRadioOutput):
            # One frame, one line per channel, stamped in simulated UTC (as SYSTEM_TIME).
            frame = [(r, em.distance_m(n, e)) for em, r in readings]
            self.readings_sent += out.send_frame(frame, yaw, sim_utc_ms(t))
            return
        for _, reading in readings:
            out.send(reading)
            self.readings_sent += 1

    def _step(self) -> None:
        t = self.clock.advance()
        for msg, ch in self.hub.due(t):
            src = (msg.get_srcSystem(), msg.get_srcComponent())
            if src in self._self_ids:
                continue  # our own packets echoed back by a router
            try:
                self.commands.handle(msg, lambda m, ch=ch: self._reply(m, ch),
                                     self.telemetry[ch[0]])
            except Exception as e:  # noqa: BLE001 - one bad message must not kill the vehicle
                self.autopilot.status_text(f"handler error {type(e).__name__}")
            self.hub.forward(msg, ch, t, self._self_ids)
        self._faults_step(t)
        self.autopilot.step(t, self.clock.config.step_s)
        built: dict[str, bytes | None] = {}
        for link, scheduler in enumerate(self.telemetry):
            for name in scheduler.due(t):
                if name not in built:
                    msg = self.autopilot.build(name)
                    built[name] = None if msg is None else self.encoder.pack(msg)
                    if name == "GLOBAL_POSITION_INT" and built[name] is not None:
                        self._keep_position_frame(t, built[name])
                if built[name] is not None:
                    self.hub.send_to_link(link, built[name], t)
        self._radio_step(t)

    def _reply(self, msg, ch) -> None:
        if msg is not None:
            self.hub.send(self.encoder.pack(msg), self.now_s, to=ch)

    # -- loop -----------------------------------------------------------------------------------

    def run(self, duration_s: float = math.inf) -> None:
        """Run until ``stop()`` or ``duration_s`` of simulated time."""
        try:
            while not self._stop.is_set() and self.now_s < duration_s:
                n = min(self.clock.steps_due(), 200)
                for _ in range(n):
                    self._step()
                wait = 0.0 if n else max(0.0, self.clock.wall_due_s() - self.clock.wall_s())
                self.hub.poll(min(wait, 0.05), self.now_s)
        except BaseException as e:
            self.error = e
            raise
        finally:
            self.close()

    def start(self) -> Bridge:
        """Run in a daemon thread (tests); ``stop()`` ends it."""
        self._thread = threading.Thread(target=self.run, name="sim-bridge", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout_s: float = 5.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)

    def close(self) -> None:
        self.hub.close()
        if self.radio_out is not None:
            self.radio_out.close()
