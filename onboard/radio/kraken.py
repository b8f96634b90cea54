"""KrakenSDR front end: the direction finder's own outputs, read over HTTP.

Formats as read in the sources, krakenrf/krakensdr_doa at commit
71c319bd3de871159152b805f499a41f4a2a80ea (2025-02-18), file
``_sdr/_signal_processing/kraken_sdr_signal_processor.py`` (lines cited at that commit), and
krakenrf/heimdall_daq_fw at commit 1efc252e24501a6bd091699c4f22f140ee71d901 for the time stamp.

**DOA_value.html** (the "Kraken App" output, written on every processed frame whatever the
"DOA Data Format" setting but "Kerberos App"; lines 754-784): the file ``_share/DOA_value.html``,
served by ``php -S 0.0.0.0:8081 -t _share`` (or miniserve) from ``gui_run.sh``, so
``http://KRAKEN:8081/DOA_value.html``. The whole file is rewritten (``seek(0)``, ``write``,
``truncate``) with one line per VFO whose signal was above its squelch in that frame, all lines
of one write sharing one time stamp; a frame with none leaves the file as it was. Each line is
``", "``-separated and ends in ``" \\n"``::

    f"{timestamp}, {360 - theta_0}, {confidence}, {max_power}, {freq}, {DOA_ant_alignment}, "
    f"{latency}, {station_id}, {latitude}, {longitude}, {heading}, {heading}, "
    "GPS, R, R, R, R" + "".join(f", {v:.2f}" for v in spectrum) + " \\n"

1. epoch time, ms: ``iq_header.time_stamp``, the DAQ host's ``gettimeofday`` in ms
   (heimdall_daq_fw ``Firmware/_daq_core/rtl_daq.c`` lines 633-637), corrected in
   ``rebuffer.c`` so that it "marks end of the data frame" (krakensdr_doa line 747);
2. DOA, degrees: ``360 - theta_0``, clockwise from the array's zero direction (see below);
   a float printed by Python, ``"237.0"``, and 360.0 for theta_0 = 0;
3. confidence: ``calculate_doa_papr``, the peak-to-average ratio of the DoA pseudo-spectrum in
   dB (0 to 10 log10(360) = 25.6), printed unrounded;
4. max power, dB: the VFO's strongest FFT bin (uncalibrated, not dBm), floored at -100;
5. frequency, Hz: the VFO's, an integer;
6. array type: ``ULA``, ``UCA`` or ``Custom``;
7. latency, ms: the frame's acquisition time (CPI length / sampling rate);
8. station id (the UI restricts it to ``[A-Za-z0-9-]*``);
9, 10. latitude, longitude, deg (0.0 without a location source);
11, 12. heading twice, deg (the second is reserved for a compass);
13. heading source, always ``GPS``;
14-17. ``R``, reserved;
18-. the DoA spectrum: ``len(DOA_theta)`` = 360 values, always (``DOA_theta =
   np.linspace(0, 359, 360)``), in dB above its minimum, value i at theta = i degrees
   counter-clockwise (the order of theta_0, not of field 2).

A line in the real layout (values made up, spectrum cut to three values; one line, wrapped
here)::

    1767225600123, 237.0, 19.374, -44.7012, 433920000, UCA, 100, NOCALL, 0.0, 0.0, 0.0, 0.0,
    GPS, R, R, R, R, 0.00, 0.41, 1.73 \\n

**Angle convention.** ``theta_0`` is the argmax over the scanning vectors of
``gen_scanning_vectors`` (lines 1637-1657): element m of a UCA at ``x = r cos(2 pi m / M)``,
``y = -r sin(2 pi m / M)``, steering ``exp(j 2 pi (x cos theta + y sin theta))``: theta is the
mathematical angle, counter-clockwise from element 0's direction, with the elements numbered
clockwise. The UI's "Compass" view shows ``(360 - theta + compass_offset) % 360``
(``_ui/_web_interface/kraken_web_doa.py`` line 104) and the RDF Mapper output draws the line at
``heading + (360 - doa)`` (``calculate_end_lat_lng``, line 1251): ``360 - theta_0`` is
clockwise from the array's zero direction, and the absolute bearing is the heading plus it.
The software's own "Array Offset" rotates its scanning vectors (``theta + offset``), so what it
reports already includes it; ``KrakenSettings.array_offset_deg`` is the clockwise angle from
the vehicle's nose to the zero direction *as reported*. Field 2 was ``theta_0`` itself,
counter-clockwise, before commit 4de18a070ecc4ad8149467f9bcca71a206985697 (2024-07-04, "fix
local data recording max doa output"): for such software set ``csv_clockwise=False``.
Not verified here: that the x axis of the steering model points out of element 0 as marked on
the physical array, and the sign of the array offset against a real array; check both with a
transmitter at a known bearing before flying.

**The time stamp.** A bearing is an average over the frame, ``latency`` ms long, that ends at
the stamp, so a reading is stamped at the frame's middle: ``epoch_ms = timestamp - latency/2``.
The clock is the DAQ host's (a KrakenSDR on its own Pi, or the companion computer): say which in
``KrakenSettings.clock``.

**POST bodies.** ``decode_post`` reads both forms the software POSTs:

- "Kraken Pro Local" / "Kraken Pro Remote" (``wr_json``, lines 1177-1233): JSON to
  ``http://127.0.0.1:8042/doapost`` (hard-coded; ``_nodejs/index.js`` listens there and forwards
  to the Kraken Pro app), one object per VFO (Remote) or for VFO 0 (Local), keys
  ``station_id``, ``tStamp`` (int, ms), ``gps_timestamp``, ``latitude``, ``longitude``,
  ``gpsBearing``, ``speed`` (strings), ``radioBearing`` (the string ``f"{theta_0}"``:
  counter-clockwise, *not* ``360 - theta_0``), ``conf`` (``"%.2f"``), ``power`` (``"%.1f"``),
  ``freq`` (int, Hz), ``antType``, ``latency`` (int, ms), ``processing_time``, ``doaArray``
  (``"%.2f,"`` per value), ``adc_overdrive``, ``num_corr_sources``, ``snr_db``::

      {"station_id": "NOCALL", "tStamp": 1767225600123, "gps_timestamp": 0,
       "latitude": "0.0", "longitude": "0.0", "gpsBearing": "0.0", "speed": "0.0",
       "radioBearing": "123.0", "conf": "19.37", "power": "-44.7", "freq": 433920000,
       "antType": "UCA", "latency": 100, "processing_time": 31, "doaArray": "0.00,0.41,1.73,",
       "adc_overdrive": 0, "num_corr_sources": "1", "snr_db": 21.5}

- "Full POST" (lines 875-916; ``DOA_str`` set at line 792): at most once a second, for VFO 0,
  to the "RDF Mapper / Generic Server URL", form-encoded (``requests.post(url, dict)``), keys
  ``id``, ``ip``, ``time``, ``gps_timestamp``, ``lat``, ``lng``, ``gpsheading``, ``speed``,
  ``radiobearing`` (theta_0, counter-clockwise), ``conf``, ``power``, ``freq``, ``anttype``,
  ``latency``, ``processing_time``, ``doaarray``, ``adc_overdrive``, ``num_corr_sources``,
  ``snr_db`` (one body, wrapped here)::

      id=NOCALL&ip=127.0.0.1&time=1767225600123&gps_timestamp=0&lat=0.0&lng=0.0
      &gpsheading=0.0&speed=0.0&radiobearing=123.0&conf=19.37&power=-44.7&freq=433920000
      &anttype=UCA&latency=100&processing_time=31&doaarray=%2C+0.00%2C+0.41&adc_overdrive=0
      &num_corr_sources=1&snr_db=21.5

"RDF Mapper" posts only end points (``slat``, ``slng``, ``elat``, ``elng``), no bearing: it is
rejected (``kraken.no_bearing``). Either form is also accepted in the other encoding, and a JSON
list of objects gives one item per object.

Every decoder returns one item per line or object, an ``EpochStamped`` nose-relative
``BearingReading`` or a ``WireError`` (reasons ``kraken.*``), and raises nothing on any bytes.
"""

from __future__ import annotations

import http.client
import json
import logging
import math
import threading
import time
import urllib.parse
import urllib.request
from collections.abc import Callable
from dataclasses import dataclass
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

from onboard.radio.udp import parse_host_port
from onboard.radio.wire import CHANNEL_LIMIT, BearingReading, EpochStamped, WireError

log = logging.getLogger("onboard.radio")

# A body of 16 VFOs (the software's most) with 360-value spectra is about 40 kB.
MAX_BODY_BYTES = 64 * 1024
# Fields before the spectrum in a DOA_value.html line.
CSV_HEADER_FIELDS = 17
MAX_LATENCY_MS = 60_000.0
# What the POST server reads of an oversized body before it answers 413.
MAX_DRAIN_BYTES = 1 << 20
# Objects in one JSON list body, at most.
MAX_POST_OBJECTS = 64
# Seconds between two log lines about the same failing source.
LOG_EVERY_S = 10.0

# JSON / form keys of each quantity, in the order looked for (wr_json's, then Full POST's).
_POST_KEYS = {
    "bearing": ("radioBearing", "radiobearing"),
    "time": ("tStamp", "time"),
    "conf": ("conf",),
    "power": ("power",),
    "freq": ("freq",),
    "latency": ("latency",),
}


@dataclass(frozen=True)
class KrakenSettings:
    """How to read one KrakenSDR.

    ``array_offset_deg``: clockwise angle from the vehicle's nose to the array's zero direction
    as the software reports it, deg. ``min_confidence`` (the software's PAPR, dB) and
    ``min_power_db`` (its max power, dB; None: no gate) reject weak readings. ``clock``: whose
    clock the DAQ host's stamps are (``onboard.radio.clock``). ``channel``: the readings'
    channel; None: the line's frequency in kHz. ``csv_clockwise``: False for software before
    2024-07-04, whose DOA_value.html gave theta_0 counter-clockwise (module docstring).
    """

    array_offset_deg: float = 0.0
    min_confidence: float = 0.0
    min_power_db: float | None = None
    clock: str = "companion"
    channel: int | None = None
    csv_clockwise: bool = True

    def __post_init__(self):
        if not math.isfinite(self.array_offset_deg):
            raise ValueError(f"kraken array_offset_deg must be finite, got "
                             f"{self.array_offset_deg!r}")  # fmt: skip
        if not math.isfinite(self.min_confidence):
            raise ValueError(f"kraken min_confidence must be finite, got {self.min_confidence!r}")
        if self.min_power_db is not None and not math.isfinite(self.min_power_db):
            raise ValueError(f"kraken min_power_db must be finite, got {self.min_power_db!r}")
        if self.channel is not None and (isinstance(self.channel, bool) or not isinstance(
                self.channel, int) or not 0 <= self.channel < CHANNEL_LIMIT):
            raise ValueError(f"kraken channel must be an integer in [0, {CHANNEL_LIMIT}), got "
                             f"{self.channel!r}")  # fmt: skip


def wrap360(angle_deg: float) -> float:
    """An angle in [0, 360) degrees (``x % 360`` can round to 360.0 for tiny negatives)."""
    a = angle_deg % 360.0
    return 0.0 if a >= 360.0 else a


def _number(value, name: str) -> float:
    """A finite number from a JSON number or a decimal string; ``WireError`` otherwise."""
    if isinstance(value, str):
        try:
            value = float(value.strip())
        except ValueError:
            raise WireError("kraken.bad_field", f"{name}={value[:24]!r}") from None
    elif isinstance(value, bool) or not isinstance(value, (int, float)):
        raise WireError("kraken.bad_field", f"{name}={str(value)[:24]!r}")
    try:
        v = float(value)
    except OverflowError:
        v = math.inf
    if not math.isfinite(v):
        raise WireError("kraken.bad_field", f"{name}={value!r}")
    return v


def _reading(cw_from_array_deg: float, t_end_ms: float, latency_ms: float, confidence: float,
             power_db: float, freq_hz: float, settings: KrakenSettings) -> EpochStamped:
    """The reading of one DoA estimate, all inputs already numbers; gates raise ``WireError``."""
    if not 0 < t_end_ms < 2**53:
        raise WireError("kraken.bad_field", f"epoch_ms={t_end_ms!r}")
    if not 0 <= latency_ms <= MAX_LATENCY_MS:
        raise WireError("kraken.bad_field", f"latency_ms={latency_ms!r}")
    if settings.channel is not None:
        channel = settings.channel
    else:
        # channel = round(f / 1 kHz): a frequency in kHz, as docs/formats.md defines channels.
        channel = round(freq_hz / 1000.0) if 0 <= freq_hz < CHANNEL_LIMIT * 1000.0 else -1
        if not 0 <= channel < CHANNEL_LIMIT:
            raise WireError("kraken.bad_channel", f"freq_hz={freq_hz!r}")
    if confidence < settings.min_confidence:
        raise WireError("kraken.low_confidence",
                        f"{confidence:.2f} < {settings.min_confidence:g}")  # fmt: skip
    if settings.min_power_db is not None and power_db < settings.min_power_db:
        raise WireError("kraken.low_power", f"{power_db:.1f} dB < {settings.min_power_db:g} dB")
    # Nose-relative = clockwise from the array's zero + the zero's clockwise angle off the nose.
    bearing = wrap360(cw_from_array_deg + settings.array_offset_deg)
    # The estimate averages the frame that ends at the stamp: its middle is latency / 2 before.
    return EpochStamped(BearingReading(0, bearing, channel, relative=True),
                        t_end_ms - latency_ms / 2.0, settings.clock)


def _csv_line(line: bytes, settings: KrakenSettings) -> EpochStamped:
    try:
        text = line.decode("utf-8")
    except UnicodeDecodeError:
        raise WireError("kraken.not_csv", f"not UTF-8: {line[:24]!r}") from None
    fields = [f.strip() for f in text.split(",")]
    if len(fields) < CSV_HEADER_FIELDS:
        hint = " (Kerberos XML: set the DOA data format to Kraken App)" if "<" in text else ""
        raise WireError("kraken.not_csv",
                        f"{len(fields)} fields < {CSV_HEADER_FIELDS}{hint}: {text[:32]!r}")
    doa = _number(fields[1], "doa_deg")
    cw = doa if settings.csv_clockwise else 360.0 - doa
    return _reading(cw, _number(fields[0], "epoch_ms"), _number(fields[6], "latency_ms"),
                    _number(fields[2], "confidence"), _number(fields[3], "power_db"),
                    _number(fields[4], "freq_hz"), settings)


def _oversized(data: bytes) -> list[EpochStamped | WireError]:
    return [WireError("kraken.oversized", f"{len(data)} bytes > {MAX_BODY_BYTES}")]


def decode_csv(data: bytes, settings: KrakenSettings) -> list[EpochStamped | WireError]:
    """One item per non-empty line of a DOA_value.html body (module docstring); never raises
    on any bytes."""
    if len(data) > MAX_BODY_BYTES:
        return _oversized(data)
    items: list[EpochStamped | WireError] = []
    for line in data.split(b"\n"):
        if not line.strip():
            continue
        try:
            items.append(_csv_line(line, settings))
        except WireError as e:
            items.append(e)
    return items


def _post_object(d, settings: KrakenSettings) -> EpochStamped:
    if not isinstance(d, dict):
        raise WireError("kraken.not_object", type(d).__name__)

    def get(quantity: str, default=None):
        for key in _POST_KEYS[quantity]:
            if key in d:
                return _number(d[key], key)
        if default is None:
            raise WireError("kraken.no_bearing" if quantity == "bearing" else "kraken.bad_field",
                            f"no {'/'.join(_POST_KEYS[quantity])} in keys {sorted(d)[:8]}")
        return default

    ccw = get("bearing")
    # radioBearing is theta_0, counter-clockwise from the array's zero direction.
    return _reading(360.0 - ccw, get("time"), get("latency", 0.0), get("conf"), get("power"),
                    get("freq"), settings)


def _post_body(data: bytes):
    """The JSON value or the form of a POST body; ``WireError`` when it is neither."""
    try:
        text = data.decode("utf-8").strip()
    except UnicodeDecodeError:
        raise WireError("kraken.not_json", f"not UTF-8: {data[:24]!r}") from None
    if text[:1] in ("{", "["):
        try:
            return json.loads(text)
        except (ValueError, RecursionError) as e:  # ValueError: also an int of 5,000 digits
            raise WireError("kraken.not_json", str(e)[:80]) from None
    try:
        pairs = urllib.parse.parse_qsl(text, keep_blank_values=True, strict_parsing=True,
                                       max_num_fields=100)  # fmt: skip
    except ValueError as e:
        raise WireError("kraken.not_json", f"neither JSON nor a form: {str(e)[:60]}") from None
    return dict(pairs)


def decode_post(data: bytes, settings: KrakenSettings) -> list[EpochStamped | WireError]:
    """One item per object of a POST body (JSON object, JSON list or form; module docstring);
    never raises on any bytes."""
    if len(data) > MAX_BODY_BYTES:
        return _oversized(data)
    try:
        body = _post_body(data)
    except WireError as e:
        return [e]
    objects = body if isinstance(body, list) else [body]
    if len(objects) > MAX_POST_OBJECTS:
        return [WireError("kraken.oversized", f"{len(objects)} objects > {MAX_POST_OBJECTS}")]
    items: list[EpochStamped | WireError] = []
    for d in objects:
        try:
            items.append(_post_object(d, settings))
        except WireError as e:
            items.append(e)
    return items


def _no_proxy_opener() -> urllib.request.OpenerDirector:
    # The KrakenSDR is on the vehicle: an http_proxy in the environment must not take the poll.
    return urllib.request.build_opener(urllib.request.ProxyHandler({}))


class _Throttled:
    """Logs a warning at most once per ``LOG_EVERY_S``."""

    def __init__(self):
        self._last = -math.inf

    def warning(self, fmt: str, *args) -> None:
        now = time.monotonic()
        if now - self._last >= LOG_EVERY_S:
            self._last = now
            log.warning(fmt, *args)


class KrakenHttpPoller(threading.Thread):
    """GETs ``url`` every ``period_s`` and hands ``(body, local_time_s)`` to ``on_body`` when
    the body changed since the last one handed on (the page keeps the last frame's lines until
    the next frame: the same line twice is one reading).

    The page is rewritten in place, so a poll can read it half-written: a body that does not end
    in a newline (every complete one does) is handed on only when the next poll reads it again
    unchanged. HTTP and network errors are counted (``errors``) and logged at most once per
    ``LOG_EVERY_S``, never fatal. A poll reads at most ``MAX_BODY_BYTES + 1`` bytes (the decoder
    rejects the oversized as such) and gives up after about ``timeout_s``.
    """

    def __init__(self, url: str, on_body: Callable[[bytes, float], None], period_s: float = 0.2,
                 timeout_s: float = 1.0):
        super().__init__(name=f"radio-kraken[{url}]", daemon=True)
        if urllib.parse.urlsplit(url).scheme not in ("http", "https"):
            raise ValueError(f"kraken url must be http:// or https://, got {url!r}")
        if not (period_s > 0 and timeout_s > 0):
            raise ValueError(f"kraken period_s and timeout_s must be > 0, got {period_s!r}, "
                             f"{timeout_s!r}")  # fmt: skip
        self.url = url
        self.period_s = period_s
        self.timeout_s = timeout_s
        self._on_body = on_body
        self._opener = _no_proxy_opener()
        self._halt = threading.Event()
        self._last: bytes | None = None
        self._pending: bytes | None = None
        self._log = _Throttled()
        self.polls = 0
        self.errors = 0
        self.bodies = 0  # handed on
        self.partial = 0  # half-written bodies superseded before they were read again

    def stop(self) -> None:
        self._halt.set()

    def _get(self) -> bytes:
        deadline = time.monotonic() + self.timeout_s
        req = urllib.request.Request(self.url, headers={"Cache-Control": "no-cache"})
        with self._opener.open(req, timeout=self.timeout_s) as resp:
            chunks: list[bytes] = []
            size = 0
            while size <= MAX_BODY_BYTES:
                # read1: one receive at most, so that a server dripping bytes meets the deadline.
                chunk = resp.read1(min(16384, MAX_BODY_BYTES + 1 - size))
                if not chunk:
                    break
                chunks.append(chunk)
                size += len(chunk)
                if time.monotonic() > deadline:
                    raise TimeoutError(f"body not complete after {self.timeout_s:g} s")
            return b"".join(chunks)

    def poll_once(self) -> bool:
        """One GET; True when a new body was handed on."""
        self.polls += 1
        try:
            body = self._get()
        except (OSError, http.client.HTTPException, ValueError) as e:
            self.errors += 1
            self._log.warning("kraken %s: %s (%d errors in %d polls)", self.url, e, self.errors,
                              self.polls)  # fmt: skip
            return False
        stable = body == self._pending
        if self._pending is not None and not stable:
            self.partial += 1
        self._pending = None
        if body == self._last:
            return False
        if not body.endswith(b"\n") and not stable:
            self._pending = body
            return False
        self._last = body
        self.bodies += 1
        try:
            self._on_body(body, time.time())
        except Exception:
            log.exception("kraken body handler failed")
        return True

    def run(self) -> None:
        while not self._halt.is_set():
            start = time.monotonic()
            self.poll_once()
            self._halt.wait(max(0.0, self.period_s - (time.monotonic() - start)))


class QuietHttpServer(ThreadingHTTPServer):
    """A threading HTTP server whose failed requests (a client that stalls or hangs up) are
    logged, throttled, instead of printed as tracebacks."""

    daemon_threads = True

    def __init__(self, address, handler):
        super().__init__(address, handler)
        self._log = _Throttled()

    def handle_error(self, request, client_address):
        self._log.warning("http request from %s failed", client_address[0])


class KrakenPostServer:
    """An HTTP server on ``listen`` (``HOST:PORT``; port 0 picks one, see ``address``) that
    hands the body of every POST, on any path, and the local time to ``on_body`` and answers
    200; a body over ``MAX_BODY_BYTES`` is handed on cut to ``MAX_BODY_BYTES + 1`` bytes (the
    decoder rejects it as oversized) and answered 413. ``start()`` serves in a thread,
    ``stop()`` ends it."""

    def __init__(self, listen: str, on_body: Callable[[bytes, float], None]):
        host, port = parse_host_port(listen)
        owner = self

        class Handler(BaseHTTPRequestHandler):
            timeout = 2.0  # per socket operation: a client that stalls is dropped
            server_version = "onboard-kraken"

            def log_message(self, fmt, *args):
                log.debug("kraken post %s: " + fmt, self.client_address[0], *args)

            def _answer(self, code: int) -> None:
                self.send_response(code)
                self.send_header("Content-Length", "0")
                self.end_headers()

            def do_POST(self):  # noqa: N802 - the name http.server calls
                try:
                    length = int(self.headers.get("Content-Length", ""))
                except ValueError:
                    length = -1
                if length < 0:
                    owner.refused += 1
                    self.close_connection = True
                    self._answer(411)
                    return
                body = self.rfile.read(min(length, MAX_BODY_BYTES + 1))
                # The rest of an oversized body is read and dropped (up to a bound), so that
                # closing does not reset the connection before the client reads the 413.
                left = min(length - len(body), MAX_DRAIN_BYTES)
                while left > 0 and (chunk := self.rfile.read(min(left, 65536))):
                    left -= len(chunk)
                owner.received += 1
                try:
                    on_body(body, time.time())
                except Exception:
                    log.exception("kraken body handler failed")
                if length > MAX_BODY_BYTES:
                    self.close_connection = True
                    self._answer(413)
                else:
                    self._answer(200)

            def do_GET(self):  # noqa: N802
                self.close_connection = True
                self.send_response(405)
                self.send_header("Allow", "POST")
                self.send_header("Content-Length", "0")
                self.end_headers()

        self._server = QuietHttpServer((host, port), Handler)
        self.address = self._server.server_address[:2]
        self._thread = threading.Thread(target=self._server.serve_forever, kwargs={
            "poll_interval": 0.1}, name=f"radio-kraken-post[{listen}]", daemon=True)
        self.received = 0
        self.refused = 0

    def start(self) -> KrakenPostServer:
        self._thread.start()
        return self

    def stop(self, timeout_s: float = 2.0) -> None:
        if self._thread.is_alive():
            self._server.shutdown()
            self._thread.join(timeout_s)
        self._server.server_close()

    def is_alive(self) -> bool:
        return self._thread.is_alive()
