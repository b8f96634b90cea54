"""A KrakenSDR emulator: the direction finder's HTTP outputs, fed by the simulated payload.

It serves ``GET /DOA_value.html`` on loopback (the real software's data server is port 8081)
with the lines of the newest frame, one per channel, in exactly the real layout, and optionally
POSTs each estimate in the "Kraken Pro" JSON form to a URL. The formats, their provenance and
the angle convention are in ``onboard.radio.kraken``'s docstring; in short a line is::

    {timestamp}, {360 - theta_0}, {confidence}, {max_power}, {freq}, UCA, {latency}, NOCALL,
    0.0, 0.0, 0.0, 0.0, GPS, R, R, R, R, {360 spectrum values, "%.2f"} \\n

with ``theta_0`` counter-clockwise from the array's zero direction, on the software's 1-degree
grid (``DOA_theta = linspace(0, 359, 360)``), so ``360 - theta_0`` is clockwise from it.

Measurement, per emitter (channel = frequency in kHz, so ``freq = channel * 1000`` Hz) and
reading period: the payload's bearing reading (``BearingSensor.sample`` at the vehicle's *true*
pose: the true bearing plus Gaussian noise of ``BearingSensor.sigma_deg``, and the radio
faults), made relative to the array, ``cw = bearing - yaw - array_offset`` (the true yaw), then
``theta_0 = round(360 - cw) mod 360``. The emulated Kraken has no location source (latitude,
longitude and heading 0.0, as the software writes them without one).

Levels (``KrakenSignalModel``), a plausible model, not a calibrated one:

- received power ``P = P_tx - PL0 - 10 n log10(d / 1 m) + X_shadow`` dBm, with the payload's
  path-loss parameters (``FovStrengthModel``: ``P_tx`` 10 dBm, ``PL0`` 40 dB, ``n`` 2.2,
  shadowing 3 dB);
- max power (field 4) ``clip(P + gain_db, -100, 0)`` dB: the software's uncalibrated FFT scale,
  floored at -100 as the software floors it;
- ``SNR = P - noise_floor_dbm``; below ``squelch_snr_db`` the channel's squelch stays shut and
  the frame has no line for it (the real software writes only channels above squelch);
- confidence (field 3, the pseudo-spectrum's peak-to-average ratio, dB)
  ``confidence_max (1 - exp(-SNR / snr_scale_db)) + N(0, confidence_noise^2)``, clipped to
  [0, 10 log10(360)];
- the spectrum: a Gaussian peak at ``theta_0`` whose width makes its peak-to-average ratio the
  confidence (narrower the stronger the signal, as MUSIC's), in dB above its minimum and at most
  100 dB deep, as the software writes it (value i at theta = i degrees counter-clockwise).

The stamp marks the end of the frame, ``latency_ms`` long, as the real one does; the frame is
centred on the instant measured, so ``timestamp = epoch_ms + latency_ms / 2``, and the
decoder's ``timestamp - latency / 2`` gives that instant back. ``epoch_ms`` is the caller's
clock: the bridge's simulated UTC (``sim_bridge.clock.sim_utc_ms``, which SYSTEM_TIME reports
too), the wall clock in ``sim-bridge radio``.
"""

from __future__ import annotations

import contextlib
import http.client
import json
import logging
import math
import queue
import threading
import urllib.parse
import urllib.request
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler

import numpy as np

from onboard.geometry import wrap_deg
from onboard.radio.kraken import QuietHttpServer, wrap360
from onboard.radio.wire import BearingReading
from sim_bridge.radio import FovStrengthModel

log = logging.getLogger("sim_bridge.kraken")

DOA_PATH = "/DOA_value.html"
DEFAULT_HTTP = ("127.0.0.1", 8081)
SPECTRUM_BINS = 360
# The highest peak-to-average ratio of a 360-value spectrum, dB.
MAX_CONFIDENCE = 10.0 * math.log10(SPECTRUM_BINS)
# POSTs waiting for the sender, at most (the newest are dropped beyond).
POST_QUEUE = 64


@dataclass(frozen=True)
class KrakenSignalModel:
    """Confidence and max power of an estimate from the received power (module docstring);
    dB, dBm."""

    gain_db: float = 30.0
    noise_floor_dbm: float = -105.0
    squelch_snr_db: float = 3.0
    confidence_max: float = 24.0
    confidence_snr_scale_db: float = 20.0
    confidence_noise: float = 0.5

    def __post_init__(self):
        if not self.confidence_snr_scale_db > 0:
            raise ValueError("kraken confidence_snr_scale_db must be > 0")
        if not 0 < self.confidence_max <= MAX_CONFIDENCE:
            raise ValueError(f"kraken confidence_max must be in (0, {MAX_CONFIDENCE:.1f}]")

    def levels(self, received_dbm: float,
               rng: np.random.Generator) -> tuple[float, float] | None:
        """(confidence, max power dB), or None when the squelch stays shut."""
        snr = received_dbm - self.noise_floor_dbm
        if snr < self.squelch_snr_db:
            return None
        conf = (self.confidence_max * (1.0 - math.exp(-snr / self.confidence_snr_scale_db)) +
                rng.normal(0.0, self.confidence_noise))  # fmt: skip
        power = min(max(received_dbm + self.gain_db, -100.0), 0.0)
        return float(min(max(conf, 0.0), MAX_CONFIDENCE)), float(power)


@dataclass(frozen=True)
class KrakenEmulatorConfig:
    """Where the emulator serves (``http``, port 0 picks one) and POSTs (``post_url``, None:
    no POST), the array's mounting (``array_offset_deg``: clockwise from the nose to the
    array's zero direction) and what the lines say beside the estimate."""

    http: tuple[str, int] = DEFAULT_HTTP
    post_url: str | None = None
    array_offset_deg: float = 0.0
    latency_ms: int = 100
    station_id: str = "NOCALL"
    array_type: str = "UCA"
    model: KrakenSignalModel = field(default_factory=KrakenSignalModel)

    def __post_init__(self):
        if self.post_url is not None and urllib.parse.urlsplit(self.post_url).scheme not in (
                "http", "https"):
            raise ValueError(f"kraken post url must be http:// or https://, got "
                             f"{self.post_url!r}")  # fmt: skip
        if not math.isfinite(self.array_offset_deg):
            raise ValueError(f"kraken array offset must be finite, got {self.array_offset_deg!r}")
        if not 0 <= self.latency_ms <= 10_000:
            raise ValueError(f"kraken latency_ms must be in [0, 10000], got {self.latency_ms!r}")


@dataclass(frozen=True)
class KrakenDoa:
    """One estimate as the software holds it: ``theta_deg`` is theta_0 (counter-clockwise from
    the array's zero, on the 1-degree grid), ``timestamp_ms`` the end of its frame."""

    timestamp_ms: int
    theta_deg: float
    confidence: float
    power_db: float
    freq_hz: int
    latency_ms: int
    spectrum: tuple[float, ...]
    station_id: str = "NOCALL"
    array_type: str = "UCA"


def doa_spectrum(theta_deg: float, confidence: float) -> np.ndarray:
    """(360,) the software's spectrum for a peak at ``theta_deg``: ``10 log10(D / max D)``
    floored at -100 and raised by its minimum (``DOA_plot_util``, then ``+ |min|``), with ``D``
    a Gaussian whose peak-to-average ratio ``10 log10(max D / mean D)`` is ``confidence``:
    ``mean D = w sqrt(2 pi) / 360`` for a width ``w`` of at least half a degree."""
    width = max(0.5, SPECTRUM_BINS / math.sqrt(2.0 * math.pi) * 10.0 ** (-confidence / 10.0))
    g = np.exp(-0.5 * (wrap_deg(np.arange(SPECTRUM_BINS) - theta_deg) / width) ** 2)
    db = np.maximum(10.0 * np.log10(np.maximum(g, 1e-30) / g.max()), -100.0)
    return db - db.min()


def csv_line(doa: KrakenDoa) -> str:
    """The DOA_value.html line, as ``kraken_sdr_signal_processor.py`` writes it (lines
    759-770 at 71c319bd): ``360 - theta_0``, confidence and power printed unrounded."""
    s = (f"{doa.timestamp_ms}, {360 - doa.theta_deg}, {doa.confidence}, {doa.power_db}, "
         f"{doa.freq_hz}, {doa.array_type}, {doa.latency_ms}, {doa.station_id}, "
         "0.0, 0.0, 0.0, 0.0, GPS, R, R, R, R")  # fmt: skip
    s += "".join(", " + f"{v:.2f}" for v in doa.spectrum)
    return s + " \n"


def post_json(doa: KrakenDoa) -> dict:
    """The "Kraken Pro" POST body (``wr_json``): ``radioBearing`` is theta_0 itself."""
    return {
        "station_id": doa.station_id, "tStamp": doa.timestamp_ms, "gps_timestamp": 0,
        "latitude": "0.0", "longitude": "0.0", "gpsBearing": "0.0", "speed": "0.0",
        "radioBearing": f"{doa.theta_deg}", "conf": f"{doa.confidence:.2f}",
        "power": f"{max(-100.0, doa.power_db):.1f}", "freq": doa.freq_hz,
        "antType": doa.array_type, "latency": doa.latency_ms, "processing_time": 0,
        "doaArray": "".join(f"{v:.2f}," for v in doa.spectrum), "adc_overdrive": 0,
        "num_corr_sources": "1", "snr_db": 0.0,
    }  # fmt: skip


def estimate(bearing_deg: float, yaw_deg: float, distance_m: float, channel: int,
             epoch_ms: float, config: KrakenEmulatorConfig, strength: FovStrengthModel,
             rng: np.random.Generator) -> KrakenDoa | None:
    """The Kraken's estimate of one measured absolute bearing (deg), or None when it would
    write none (a non-finite bearing, as the software skips; a shut squelch)."""
    if not math.isfinite(bearing_deg):
        return None
    received = (strength.tx_power_dbm - strength.ref_loss_db - 10.0 * strength.path_loss_exponent
                * math.log10(max(distance_m, 1.0)) + rng.normal(0.0, strength.shadowing_db))
    levels = config.model.levels(received, rng)
    if levels is None:
        return None
    confidence, power = levels
    cw = wrap360(bearing_deg - yaw_deg - config.array_offset_deg)
    theta = float(round(360.0 - cw) % 360)  # the software's argmax over whole degrees
    return KrakenDoa(
        timestamp_ms=int(round(epoch_ms + config.latency_ms / 2.0)), theta_deg=theta,
        confidence=confidence, power_db=power, freq_hz=int(channel) * 1000,
        latency_ms=int(config.latency_ms),
        spectrum=tuple(doa_spectrum(theta, confidence)),
        station_id=config.station_id, array_type=config.array_type)


def garbage_body(rng: np.random.Generator, timestamp_ms: int) -> bytes:
    """A malformed page: random bytes, a line cut short, the Kerberos XML form, or a
    non-number DOA, picked uniformly."""
    k = int(rng.integers(0, 4))
    if k == 0:
        return rng.integers(0, 256, size=int(rng.integers(1, 200)), dtype=np.uint8).tobytes()
    if k == 1:
        return f"{timestamp_ms}, 237.0, 12.5, -50.0, 433920000, UCA\n".encode()
    if k == 2:
        return b"<DATA>\n<DOA>237</DOA>\n<CONF>12</CONF>\n<PWR>50.0</PWR>\n</DATA>\n"
    return (f"{timestamp_ms}, north, 12.5, -50.0, 433920000, UCA, 100, NOCALL, 0.0, 0.0, 0.0, "
            "0.0, GPS, R, R, R, R \n").encode()  # fmt: skip


class KrakenRadioOutput:
    """The emulator: an HTTP server (``address``) with the newest frame's page, and a POST
    sender when ``config.post_url`` is set. ``send_frame`` is called from the simulation's
    thread; the server and the sender run in their own, so neither ever blocks the loop."""

    def __init__(self, config: KrakenEmulatorConfig, strength: FovStrengthModel,
                 rng: np.random.Generator):
        self.config = config
        self.strength = strength
        self._rng = rng
        self._lock = threading.Lock()
        self._body = b""  # the software creates the file empty
        self.sent = 0  # lines published
        self.served = 0
        self.posted = 0
        self.post_errors = 0
        self.post_dropped = 0
        owner = self

        class Handler(BaseHTTPRequestHandler):
            timeout = 2.0

            def log_message(self, fmt, *args):
                log.debug("kraken emulator %s: " + fmt, self.client_address[0], *args)

            def do_GET(self):  # noqa: N802 - the name http.server calls
                if urllib.parse.urlsplit(self.path).path != DOA_PATH:
                    self.send_error(404)
                    return
                body = owner.body
                owner.served += 1
                self.send_response(200)
                self.send_header("Content-Type", "text/html")
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)

        self._server = QuietHttpServer(config.http, Handler)
        self.address = self._server.server_address[:2]
        self._serve = threading.Thread(target=self._server.serve_forever,
                                       kwargs={"poll_interval": 0.1},
                                       name="kraken-emulator", daemon=True)  # fmt: skip
        self._serve.start()
        self._posts: queue.Queue[bytes | None] | None = None
        self._poster: threading.Thread | None = None
        if config.post_url is not None:
            self._posts = queue.Queue(POST_QUEUE)
            self._poster = threading.Thread(target=self._post_loop, name="kraken-emulator-post",
                                            daemon=True)  # fmt: skip
            self._poster.start()

    @property
    def url(self) -> str:
        return f"http://{self.address[0]}:{self.address[1]}{DOA_PATH}"

    @property
    def body(self) -> bytes:
        with self._lock:
            return self._body

    def _publish(self, body: bytes) -> None:
        with self._lock:
            self._body = body

    def send_frame(self, frame: list[tuple[BearingReading, float]], yaw_deg: float,
                   epoch_ms: float) -> int:
        """One frame: each (absolute bearing reading, distance to its emitter m) measured at
        true yaw ``yaw_deg`` and at ``epoch_ms``; returns the lines written. A frame with none
        leaves the page as it was, as the software leaves its file."""
        doas = [d for r, dist in frame if (d := estimate(
            r.bearing_deg, yaw_deg, dist, r.channel, epoch_ms, self.config, self.strength,
            self._rng)) is not None]  # fmt: skip
        if not doas:
            return 0
        self._publish("".join(csv_line(d) for d in doas).encode())
        self.sent += len(doas)
        if self._posts is not None:
            for d in doas:
                try:
                    self._posts.put_nowait(json.dumps(post_json(d)).encode())
                except queue.Full:
                    self.post_dropped += 1
        return len(doas)

    def send_garbage(self, timestamp_ms: int) -> None:
        """A malformed page until the next frame (``radio.garbage_rate_hz``)."""
        self._publish(garbage_body(self._rng, timestamp_ms))

    def _post_loop(self) -> None:
        opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))
        while True:
            data = self._posts.get()
            if data is None:
                return
            req = urllib.request.Request(self.config.post_url, data=data, method="POST",
                                         headers={"Content-Type": "application/json"})
            try:
                with opener.open(req, timeout=1.0) as resp:
                    resp.read(1024)
                self.posted += 1
            except (OSError, http.client.HTTPException, ValueError) as e:
                self.post_errors += 1
                if self.post_errors == 1:
                    log.warning("kraken emulator POST to %s: %s", self.config.post_url, e)

    def close(self) -> None:
        self._server.shutdown()
        self._server.server_close()
        while self._posts is not None:
            try:
                self._posts.put_nowait(None)
                break
            except queue.Full:
                with contextlib.suppress(queue.Empty):
                    self._posts.get_nowait()  # the sender stops sooner without the oldest
