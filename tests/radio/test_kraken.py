"""KrakenSDR input: the real formats decoded to exact values, gates, malformed input and fuzz,
the poller and the POST server over loopback HTTP, and the emulator's bearings.

The sample lines follow krakenrf/krakensdr_doa at commit
71c319bd3de871159152b805f499a41f4a2a80ea, ``_sdr/_signal_processing/
kraken_sdr_signal_processor.py``: the DOA_value.html line (lines 759-770), the Kraken Pro JSON
(``wr_json``, lines 1177-1223) and the Full POST form (lines 892-912); the values are made up,
the layout is the source's.
"""

from __future__ import annotations

import json
import math
import threading
import time
import urllib.error
import urllib.parse
import urllib.request
from http.server import BaseHTTPRequestHandler

import numpy as np
import pytest

from onboard.geometry import bearing_deg, wrap_deg
from onboard.radio.kraken import (
    MAX_BODY_BYTES,
    KrakenHttpPoller,
    KrakenPostServer,
    KrakenSettings,
    QuietHttpServer,
    decode_csv,
    decode_post,
)
from onboard.radio.wire import BearingReading, EpochStamped, WireError
from onboard.sensors import BearingSensor, Pose
from sim_bridge.kraken import (
    DOA_PATH,
    KrakenDoa,
    KrakenEmulatorConfig,
    KrakenRadioOutput,
    KrakenSignalModel,
    csv_line,
    doa_spectrum,
    estimate,
    post_json,
)
from sim_bridge.radio import FovStrengthModel

SPECTRUM = ", ".join(f"{v:.2f}" for v in doa_spectrum(123.0, 19.374079843))
HEADER = ("1767225600123, 237.0, 19.374079843, -44.70123291015625, 433920000, UCA, 100, NOCALL, "
          "0.0, 0.0, 0.0, 0.0, GPS, R, R, R, R")  # fmt: skip
LINE = f"{HEADER}, {SPECTRUM} \n".encode()
# Kraken Pro Local / Remote: wr_json's keys and value types (strings where the source str()s).
PRO_JSON = {
    "station_id": "NOCALL", "tStamp": 1767225600123, "gps_timestamp": 0, "latitude": "0.0",
    "longitude": "0.0", "gpsBearing": "0.0", "speed": "0.0", "radioBearing": "123.0",
    "conf": "19.37", "power": "-44.7", "freq": 433920000, "antType": "UCA", "latency": 100,
    "processing_time": 31, "doaArray": "0.00,0.41,1.73,", "adc_overdrive": 0,
    "num_corr_sources": "1", "snr_db": 21.5,
}  # fmt: skip
# Full POST: requests.post(url, dict) form-encodes, every value a string.
FULL_POST = urllib.parse.urlencode({
    "id": "NOCALL", "ip": "127.0.0.1", "time": "1767225600123", "gps_timestamp": "0",
    "lat": "0.0", "lng": "0.0", "gpsheading": "0.0", "speed": "0.0", "radiobearing": "123.0",
    "conf": "19.37", "power": "-44.7", "freq": "433920000", "anttype": "UCA", "latency": "100",
    "processing_time": "31", "doaarray": ", 0.00, 0.41, 1.73", "adc_overdrive": "0",
    "num_corr_sources": "1", "snr_db": "21.5",
}).encode()  # fmt: skip
# The stamp is the frame's end; the reading is stamped at its middle, latency / 2 before.
MID_MS = 1767225600123 - 50.0


def expected(bearing: float, channel: int = 433920, clock: str = "companion") -> EpochStamped:
    return EpochStamped(BearingReading(0, bearing, channel, relative=True), MID_MS, clock)


def reasons(items) -> list[str]:
    return [i.reason if isinstance(i, WireError) else "ok" for i in items]


# -- the real formats ------------------------------------------------------------------------


def test_source_layout_is_what_the_emulator_writes():
    """The emulator's line is the source's f-string applied to the source's numpy types."""
    theta_0 = np.linspace(0, 359, 360)[123]
    conf, power = np.float64(19.374079843), np.maximum(-100, np.float64(-44.70123291015625))
    spectrum = doa_spectrum(123.0, 19.374079843)
    timestamp, freq, latency, station = 1767225600123, 433920000, 100, "NOCALL"
    latitude = longitude = heading = 0.0
    # Lines 759-770 of the source, as they are.
    sub_message = ""
    sub_message += f"{timestamp}, {360 - theta_0}, {conf}, {power}, "
    sub_message += f"{freq}, {'UCA'}, {latency}, {station}, "
    sub_message += f"{latitude}, {longitude}, {heading}, {heading}, "
    sub_message += "GPS, R, R, R, R"
    for i in range(len(spectrum)):
        sub_message += ", " + "{:.2f}".format(spectrum[i])  # noqa: UP032 - the source's
    sub_message += " \n"
    doa = KrakenDoa(timestamp, 123.0, 19.374079843, -44.70123291015625, freq, latency,
                    tuple(spectrum))
    assert csv_line(doa) == sub_message
    assert sub_message.encode() == LINE


def test_csv_line_decodes_to_exact_values():
    s = KrakenSettings(array_offset_deg=10.0)
    assert decode_csv(LINE, s) == [expected(247.0)]
    # Two VFOs in one write, Windows line ends, an empty line: one item per non-empty line.
    other = LINE.replace(b"433920000", b"868000000").replace(b" 237.0,", b" 360.0,")
    body = LINE + b"\r\n" + other.replace(b" \n", b" \r\n")
    assert decode_csv(body, s) == [expected(247.0), expected(10.0, 868000)]
    assert decode_csv(b"", s) == [] and decode_csv(b" \n\n", s) == []


def test_array_offset_clock_channel_and_older_convention():
    assert decode_csv(LINE, KrakenSettings(array_offset_deg=-250.0)) == [expected(347.0)]
    assert decode_csv(LINE, KrakenSettings(clock="utc", channel=7)) == [
        expected(237.0, channel=7, clock="utc")]
    # Before 2024-07-04 the line gave theta_0 itself, counter-clockwise.
    old = LINE.replace(b" 237.0,", b" 123.0,")
    assert decode_csv(old, KrakenSettings(csv_clockwise=False)) == [expected(237.0)]


def test_post_bodies_decode_to_exact_values():
    s = KrakenSettings(array_offset_deg=10.0)
    # radioBearing is theta_0, counter-clockwise: 360 - 123 = 237 clockwise.
    assert decode_post(json.dumps(PRO_JSON).encode(), s) == [expected(247.0)]
    assert decode_post(FULL_POST, s) == [expected(247.0)]
    two = [PRO_JSON, {**PRO_JSON, "freq": 868000000, "radioBearing": "0.0"}]
    assert decode_post(json.dumps(two).encode(), s) == [expected(247.0),
                                                        expected(10.0, 868000)]
    # The Full POST keys in JSON, numbers as numbers.
    mixed = {"time": 1767225600123, "radiobearing": 123, "conf": 19.37, "power": -44.7,
             "freq": 433920000, "latency": 100}
    assert decode_post(json.dumps(mixed).encode(), s) == [expected(247.0)]


@pytest.mark.parametrize(("settings", "reason"), [
    (KrakenSettings(min_confidence=20.0), "kraken.low_confidence"),
    (KrakenSettings(min_power_db=-40.0), "kraken.low_power"),
    (KrakenSettings(min_confidence=19.0, min_power_db=-45.0), "ok"),
], ids=["confidence", "power", "both-pass"])
def test_gates(settings, reason):
    assert reasons(decode_csv(LINE, settings)) == [reason]
    assert reasons(decode_post(json.dumps(PRO_JSON).encode(), settings)) == [reason]


def _line(**fields) -> bytes:
    names = ["t", "doa", "conf", "power", "freq", "array", "latency"]
    values = HEADER.split(", ")
    for k, v in fields.items():
        values[names.index(k)] = v
    return (", ".join(values) + " \n").encode()


@pytest.mark.parametrize(("line", "reason"), [
    (b"<DATA>\n", "kraken.not_csv"),
    (b"1767225600123, 237.0, 19.3, -44.7, 433920000, UCA, 100\n", "kraken.not_csv"),
    (b"\xff\xfe 237.0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16\n",
     "kraken.not_csv"),
    (_line(doa="north"), "kraken.bad_field"),
    (_line(doa="nan"), "kraken.bad_field"),
    (_line(t="inf"), "kraken.bad_field"),
    (_line(t="0"), "kraken.bad_field"),
    (_line(conf=""), "kraken.bad_field"),
    (_line(latency="-1"), "kraken.bad_field"),
    (_line(latency="1e9"), "kraken.bad_field"),
    (_line(freq="-5"), "kraken.bad_channel"),
    (_line(freq="20000000000"), "kraken.bad_channel"),
    (_line(freq="9" * 5000), "kraken.bad_field"),
], ids=["kerberos-xml", "short", "not-utf8", "doa-word", "doa-nan", "time-inf", "time-zero",
        "conf-empty", "latency-negative", "latency-huge", "freq-negative", "freq-20ghz",
        "freq-5000-digits"])
def test_malformed_lines_are_wire_errors(line, reason):
    assert reasons(decode_csv(line, KrakenSettings())) == [reason]


@pytest.mark.parametrize(("body", "reason"), [
    (b"\xff\x00", "kraken.not_json"),
    (b'{"tStamp": ', "kraken.not_json"),
    (b"[" * 5000, "kraken.not_json"),
    (b"no form here", "kraken.not_json"),
    (b"42", "kraken.not_json"),
    (b"[42]", "kraken.not_object"),
    (b"id=NOCALL&time=1767225600123&slat=1.0&slng=2.0&elat=3.0&elng=4.0", "kraken.no_bearing"),
    (json.dumps({**PRO_JSON, "conf": "high"}).encode(), "kraken.bad_field"),
    (json.dumps({**PRO_JSON, "radioBearing": True}).encode(), "kraken.bad_field"),
    (json.dumps({**PRO_JSON, "freq": None}).encode(), "kraken.bad_field"),
    (json.dumps({k: v for k, v in PRO_JSON.items() if k != "tStamp"}).encode(),
     "kraken.bad_field"),
    (json.dumps([PRO_JSON] * 65).encode(), "kraken.oversized"),
], ids=["not-utf8", "cut-json", "deep", "text", "number", "list-of-number", "rdf-mapper",
        "conf-word", "bearing-bool", "freq-null", "no-time", "65-objects"])
def test_malformed_posts_are_wire_errors(body, reason):
    assert reasons(decode_post(body, KrakenSettings())) == [reason]


def test_oversized_bodies_are_one_error():
    big = LINE * (MAX_BODY_BYTES // len(LINE) + 1)
    assert reasons(decode_csv(big, KrakenSettings())) == ["kraken.oversized"]
    assert reasons(decode_post(b" " * (MAX_BODY_BYTES + 1), KrakenSettings())) == [
        "kraken.oversized"]


def _valid(item) -> bool:
    if isinstance(item, WireError):
        return True
    r = item.reading
    return (isinstance(item, EpochStamped) and isinstance(r, BearingReading) and r.relative
            and 0.0 <= r.bearing_deg < 360.0 and 0 <= r.channel < 2**24
            and math.isfinite(item.epoch_ms))  # fmt: skip


def test_fuzz_random_bytes_and_truncations_give_only_readings_or_wire_errors():
    rng = np.random.default_rng(2024)
    s = KrakenSettings(array_offset_deg=33.0, min_power_db=-90.0)
    bodies = [LINE[:k] for k in range(0, len(LINE), 7)]
    bodies += [FULL_POST[:k] for k in range(len(FULL_POST))]
    pro = json.dumps([PRO_JSON, PRO_JSON]).encode()
    bodies += [pro[:k] for k in range(0, len(pro), 3)]
    for _ in range(600):
        bodies.append(rng.integers(0, 256, size=int(rng.integers(0, 400)),
                                   dtype=np.uint8).tobytes())  # fmt: skip
        flipped = bytearray(LINE[:200] + b" \n")
        for i in rng.integers(0, len(flipped), size=int(rng.integers(1, 6))):
            flipped[i] = int(rng.integers(0, 256))
        bodies.append(bytes(flipped))
        alphabet = np.frombuffer(b"0123456789.,-+eEinfa \n{}[]\":=&", dtype=np.uint8)
        bodies.append(rng.choice(alphabet, size=int(rng.integers(0, 300))).tobytes())
    for body in bodies:
        for decode in (decode_csv, decode_post):
            items = decode(body, s)
            assert isinstance(items, list) and all(_valid(i) for i in items), body


# -- the poller and the POST server -----------------------------------------------------------


class PageServer:
    """A page whose body and status the test sets, on 127.0.0.1."""

    def __init__(self):
        self.body = b""
        self.status = 200
        owner = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args):
                pass

            def do_GET(self):  # noqa: N802
                self.send_response(owner.status)
                self.send_header("Content-Length", str(len(owner.body)))
                self.end_headers()
                self.wfile.write(owner.body)

        self.server = QuietHttpServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}{DOA_PATH}"
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True,
                                       kwargs={"poll_interval": 0.05})
        self.thread.start()

    def close(self):
        self.server.shutdown()
        self.server.server_close()


@pytest.fixture
def page():
    p = PageServer()
    yield p
    p.close()


def test_poller_hands_on_changed_bodies_only(page):
    got = []
    poller = KrakenHttpPoller(page.url, lambda body, t: got.append((body, t)), timeout_s=2.0)
    page.body = LINE
    assert poller.poll_once() and not poller.poll_once()  # the same line twice: one reading
    page.body = LINE.replace(b"1767225600123", b"1767225601123")
    assert poller.poll_once()
    assert [b for b, _ in got] == [LINE, page.body] and poller.errors == 0
    assert all(abs(t - time.time()) < 60 for _, t in got)  # local Unix time


def test_poller_waits_for_a_half_written_page(page):
    got = []
    poller = KrakenHttpPoller(page.url, lambda body, t: got.append(body), timeout_s=2.0)
    page.body = LINE[:100]  # read while the software rewrites the file
    assert not poller.poll_once()
    page.body = LINE
    assert poller.poll_once() and got == [LINE] and poller.partial == 1
    page.body = b"garbage without a newline"  # stable: handed on the second time
    assert not poller.poll_once() and poller.poll_once()
    assert got[-1] == page.body


def test_poller_counts_errors_and_keeps_going(page):
    got = []
    poller = KrakenHttpPoller(page.url, lambda body, t: got.append(body), timeout_s=2.0)
    page.status = 500
    assert not poller.poll_once() and poller.errors == 1
    closed = PageServer()
    dead_url = closed.url
    closed.close()
    dead = KrakenHttpPoller(dead_url, lambda body, t: got.append(body), timeout_s=0.5)
    assert not dead.poll_once() and dead.errors == 1 and dead.polls == 1
    page.status, page.body = 200, LINE
    assert poller.poll_once() and got == [LINE]
    with pytest.raises(ValueError):
        KrakenHttpPoller("file:///etc/passwd", lambda body, t: None)


def test_poller_thread_polls_the_emulator_and_stops():
    out = KrakenRadioOutput(KrakenEmulatorConfig(http=("127.0.0.1", 0)), FovStrengthModel(),
                            np.random.default_rng(1))  # fmt: skip
    got = []
    arrived = threading.Event()

    def on_body(body, t):
        got.append(body)
        arrived.set()

    poller = KrakenHttpPoller(out.url, on_body, period_s=0.02)
    try:
        assert out.send_frame([(BearingReading(0, 90.0, 433920), 50.0)], 0.0, 1.7e12) == 1
        poller.start()
        assert arrived.wait(10.0)
    finally:
        poller.stop()
        poller.join(5.0)
        out.close()
    assert not poller.is_alive() and got[0] == out.body and poller.errors == 0
    (item,) = decode_csv(got[0], KrakenSettings())
    assert item.reading == BearingReading(0, 90.0, 433920, relative=True)
    assert item.epoch_ms == 1.7e12


def _post(url: str, data: bytes):
    req = urllib.request.Request(url, data=data, method="POST",
                                 headers={"Content-Type": "application/json"})
    opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))
    try:
        with opener.open(req, timeout=5.0) as resp:
            return resp.status
    except urllib.error.HTTPError as e:
        return e.code


def test_post_server_receives_posts():
    got = []
    server = KrakenPostServer("127.0.0.1:0", lambda body, t: got.append(body)).start()
    try:
        host, port = server.address
        assert host == "127.0.0.1" and port > 0
        body = json.dumps(PRO_JSON).encode()
        assert _post(f"http://127.0.0.1:{port}/doapost", body) == 200
        assert _post(f"http://127.0.0.1:{port}/any/path", FULL_POST) == 200
        assert _post(f"http://127.0.0.1:{port}/", b"x" * (MAX_BODY_BYTES + 10)) == 413
        opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))
        with pytest.raises(urllib.error.HTTPError) as e:
            opener.open(f"http://127.0.0.1:{port}/", timeout=5.0)
        assert e.value.code == 405
    finally:
        server.stop()
    assert got[:2] == [body, FULL_POST] and len(got[2]) == MAX_BODY_BYTES + 1
    assert server.received == 3 and not server.is_alive()
    assert reasons(decode_post(got[0], KrakenSettings())) == ["ok"]
    assert reasons(decode_post(got[2], KrakenSettings())) == ["kraken.oversized"]


def test_emulator_posts_the_kraken_pro_form():
    got = []
    arrived = threading.Event()

    def on_body(body, t):
        got.append(body)
        arrived.set()

    server = KrakenPostServer("127.0.0.1:0", on_body).start()
    url = f"http://127.0.0.1:{server.address[1]}/doapost"
    out = KrakenRadioOutput(KrakenEmulatorConfig(http=("127.0.0.1", 0), post_url=url),
                            FovStrengthModel(), np.random.default_rng(2))  # fmt: skip
    try:
        assert out.send_frame([(BearingReading(0, 300.0, 868000), 80.0)], 20.0, 1.7e12) == 1
        assert arrived.wait(10.0)
    finally:
        out.close()
        server.stop()
    assert set(json.loads(got[0])) == set(PRO_JSON)
    (item,) = decode_post(got[0], KrakenSettings())
    assert item.reading == BearingReading(0, 280.0, 868000, relative=True)
    assert item.epoch_ms == 1.7e12


# -- the emulator's measurements --------------------------------------------------------------


def test_emulator_bearings_made_absolute_match_the_truth_within_noise():
    """Bearing payload -> emulated Kraken line -> decoder -> + true yaw = the true bearing,
    with the sensor's noise (and the 1-degree grid's), whatever the yaw and array offset."""
    rng = np.random.default_rng(11)
    sensor = BearingSensor(sigma_deg=5.0)
    offset = 37.0
    config = KrakenEmulatorConfig(array_offset_deg=offset)
    settings = KrakenSettings(array_offset_deg=offset)
    errors = []
    for _ in range(2000):
        north, east, yaw = rng.uniform(-100, 100), rng.uniform(-100, 100), rng.uniform(0, 360)
        target = (rng.uniform(-300, 300), rng.uniform(-300, 300))
        z = sensor.sample(Pose(north, east, yaw), target, rng)
        dist = math.hypot(target[0] - north, target[1] - east)
        doa = estimate(z, yaw, dist, 433920, 1.7e12, config, FovStrengthModel(), rng)
        if doa is None:
            continue
        (item,) = decode_csv(csv_line(doa).encode(), settings)
        assert item.reading.relative and item.reading.channel == 433920
        absolute = item.reading.bearing_deg + yaw
        errors.append(float(wrap_deg(absolute - bearing_deg(north, east, *target))))
    err = np.array(errors)
    assert len(err) > 1900
    assert abs(err.mean()) < 4.5 * 5.0 / math.sqrt(len(err))
    assert abs(err.std() - math.hypot(5.0, 1 / math.sqrt(12))) < 0.4


def test_confidence_and_power_fall_with_distance_and_squelch():
    rng = np.random.default_rng(5)
    config, strength = KrakenEmulatorConfig(), FovStrengthModel()

    def levels(d):
        doas = [estimate(90.0, 0.0, d, 1, 1.7e12, config, strength, rng) for _ in range(300)]
        return [(x.confidence, x.power_db) for x in doas if x is not None]

    near, far = np.array(levels(10.0)), np.array(levels(500.0))
    assert len(near) == 300 and len(far) > 290  # far: SNR 16 dB, shadowing 3 dB, squelch 3 dB
    assert near[:, 0].mean() - far[:, 0].mean() > 5.0
    assert near[:, 1].mean() - far[:, 1].mean() > 30.0  # 10 * 2.2 * log10(50) = 37 dB
    assert np.all((near[:, 0] >= 0) & (near[:, 0] <= 25.6) & (near[:, 1] >= -100))
    assert levels(1e6) == []  # beyond the squelch: no line at all
    assert KrakenSignalModel().levels(-200.0, rng) is None


def test_spectrum_peaks_at_theta_with_the_confidence_as_its_ratio():
    for theta, conf in ((0.0, 3.0), (123.0, 12.0), (359.0, 22.0)):
        s = doa_spectrum(theta, conf)
        assert s.shape == (360,) and s.argmax() == theta and s.min() == 0.0
        lin = 10 ** ((s - s.max()) / 10)
        assert abs(10 * math.log10(lin.max() / lin.mean()) - conf) < 0.3


def test_post_form_of_an_estimate():
    doa = KrakenDoa(1767225600123, 123.0, 19.374079843, -44.70123291015625, 433920000, 100,
                    (0.0, 0.41, 1.73))
    assert post_json(doa) == {**PRO_JSON, "processing_time": 0, "snr_db": 0.0}
