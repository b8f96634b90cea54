"""Hostile input: random, truncated, oversized and absurd radio datagrams and MAVLink packets.

The bulk runs against the Pipeline directly (hypothesis, modest example counts); one test
throws the same at a running Service over loopback. After every input the belief must still be
a valid distribution and every reject must be counted under a reason. Figures (inputs tried,
rejects by reason, memory before and after) are printed; run with ``-s`` to see them.
"""

from __future__ import annotations

import gc
import json
import math
import os
import socket
import time
from collections import Counter

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

os.environ["MAVLINK20"] = "1"

from onboard.belief import validate_belief  # noqa: E402
from onboard.config import Config, build  # noqa: E402
from onboard.mavlink.codec import mavlink  # noqa: E402
from onboard.pipeline import Pipeline  # noqa: E402
from tests.replay.flight import ORIGIN, Running, free_port, rss_kb, wait_until  # noqa: E402

SETTINGS = settings(max_examples=100, deadline=None, derandomize=True,
                    suppress_health_check=[HealthCheck.function_scoped_fixture,
                                           HealthCheck.too_slow])  # fmt: skip
FIGURES: Counter = Counter()


def _config(modality="bearing") -> Config:
    return build(Config, {"sensor": {"modality": modality}, "maps": {"provider": "exact"}})


class Vehicle:
    """Packs an ArduPilot's HEARTBEAT and GLOBAL_POSITION_INT, and a payload's DEBUG_VECT."""

    def __init__(self):
        self.ap = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        self.payload = mavlink.MAVLink(None, srcSystem=1, srcComponent=158)
        self.parser = mavlink.MAVLink(None)
        self.parser.robust_parsing = True

    def heartbeat(self):
        return self.ap.heartbeat_encode(
            mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
            mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_SAFETY_ARMED, 4,
            mavlink.MAV_STATE_ACTIVE)  # fmt: skip

    def position(self, t_ms: int, north_m: float, east_m: float):
        lat, lon, _ = ORIGIN.ned_to_geodetic(north_m, east_m)
        return self.ap.global_position_int_encode(t_ms, int(lat * 1e7), int(lon * 1e7), 0, 30000,
                                                  0, 0, 0, 0)  # fmt: skip

    def wire(self, msg, mav=None) -> bytes:
        return bytes(msg.pack(mav or self.ap))

    def packed(self, msg, mav=None):
        """The message as a receiver sees it (header filled in by packing, then parsed)."""
        (out,) = self.parse(self.wire(msg, mav))
        return out

    def parse(self, data: bytes) -> list:
        try:
            return self.parser.parse_buffer(data) or []
        except Exception:  # noqa: BLE001 - what the link's parser would drop
            FIGURES["mavlink.parser_exception"] += 1
            return []


def flying_pipeline(modality="bearing", seconds=5) -> tuple[Pipeline, Vehicle, int]:
    """A pipeline with a known vehicle and a pose history up to the returned vehicle time."""
    p = Pipeline(_config(modality), planner=None)
    v = Vehicle()
    t = 1000
    p.on_mavlink(v.packed(v.heartbeat()), 0.0)
    for k in range(seconds * 10):
        t = 1000 + 100 * k
        p.on_mavlink(v.packed(v.position(t, 50.0 + k * 0.5, 60.0)), t / 1000.0)
    return p, v, t


def assert_valid(p: Pipeline) -> None:
    assert np.all(np.isfinite(p.filter.log_joint))
    validate_belief(p.filter.belief, p.grid.n)
    assert abs(p.filter.belief.sum() - 1.0) < 1e-9
    assert len(p.pending) <= p.config.radio.pending_max


def _count(p: Pipeline, before_rejects: Counter, before_meas: int, inputs: int) -> None:
    """Every input is either applied, pending, counted as a reject, or a non-reading message."""
    FIGURES["inputs"] += inputs
    for k, v in (p.rejects - before_rejects).items():
        FIGURES[f"reject.{k}"] += v
    FIGURES["applied"] += len(p.measurements) - before_meas


numbers = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([math.nan, math.inf, -math.inf, 360.0, -0.0, 1e300, -1e300, 100.0, 720.5]),
    st.integers(min_value=-(2**70), max_value=2**70),
    st.booleans(), st.none(), st.text(max_size=5),
)
times = st.one_of(st.integers(min_value=-(2**40), max_value=2**40),
                  st.sampled_from([0, 2**32 - 1, 2**32, 5900, 6000, 6500, 10**12]),
                  st.floats(allow_nan=True), st.text(max_size=3), st.none())  # fmt: skip


@st.composite
def datagrams(draw) -> bytes:
    kind = draw(st.sampled_from(["random", "json", "truncated", "oversized", "absurd"]))
    if kind == "random":
        return draw(st.binary(max_size=700))
    obj = {"v": draw(st.sampled_from([1, 1, 1, 2, "1", None])), "time_boot_ms": draw(times)}
    if draw(st.booleans()):
        obj["bearing_deg"] = draw(numbers)
    else:
        obj["forward_dbm"] = draw(numbers)
        obj["aft_dbm"] = draw(numbers)
    if kind == "absurd":
        obj["time_boot_ms"] = draw(st.integers(min_value=0, max_value=2**32 - 1))
    try:
        data = json.dumps(obj, allow_nan=True).encode()
    except (ValueError, OverflowError):
        data = b"{}"
    if kind == "truncated":
        return data[: draw(st.integers(min_value=0, max_value=max(0, len(data) - 1)))]
    if kind == "oversized":
        return data + b" " * draw(st.integers(min_value=512, max_value=4000))
    return data


@SETTINGS
@given(st.lists(datagrams(), min_size=1, max_size=20), st.sampled_from(["bearing", "fov"]))
def test_radio_datagrams_never_break_the_pipeline(batch, modality):
    p, _, _ = flying_pipeline(modality, seconds=2)
    r0, m0 = Counter(p.rejects), len(p.measurements)
    for data in batch:
        p.on_datagram(data, 10.0)
        assert_valid(p)
    _count(p, r0, m0, len(batch))
    assert sum((p.rejects - r0).values()) + len(p.measurements) - m0 + len(p.pending) >= len(batch)


@st.composite
def mavlink_inputs(draw, v: Vehicle) -> bytes:
    kind = draw(st.sampled_from(["random", "flipped", "truncated", "absurd", "debug_vect"]))
    if kind == "random":
        return draw(st.binary(max_size=300))
    t = draw(st.integers(min_value=0, max_value=2**32 - 1))
    f = draw(st.floats(allow_nan=True, allow_infinity=True, width=32))
    i32 = draw(st.integers(min_value=-(2**31), max_value=2**31 - 1))
    msgs = [
        v.ap.global_position_int_encode(t, i32, i32, i32, i32, 0, 0, 0, 65535),
        v.ap.attitude_encode(t, f, f, f, 0, 0, 0),
        v.ap.heartbeat_encode(draw(st.integers(0, 255)), draw(st.integers(0, 255)),
                              draw(st.integers(0, 255)), draw(st.integers(0, 2**32 - 1)), 4),
        v.ap.extended_sys_state_encode(0, draw(st.integers(0, 255))),
        v.ap.ekf_status_report_encode(draw(st.integers(0, 65535)), f, f, f, f, f),
    ]
    if kind == "debug_vect":
        name = draw(st.sampled_from([b"RADIO_BRG", b"RADIO_FOV", b"OTHER", b""]))
        tu = draw(st.integers(min_value=0, max_value=2**64 - 1))
        return v.wire(v.payload.debug_vect_encode(name, tu, f, f, f), v.payload)
    data = v.wire(draw(st.sampled_from(msgs)))
    if kind == "flipped":
        b = bytearray(data)
        for _ in range(draw(st.integers(1, 4))):
            b[draw(st.integers(0, len(b) - 1))] ^= 1 << draw(st.integers(0, 7))
        return bytes(b)
    if kind == "truncated":
        return data[: draw(st.integers(0, len(data) - 1))]
    return data


@SETTINGS
@given(st.data())
def test_malformed_and_absurd_mavlink_never_break_the_pipeline(data):
    p, v, _ = flying_pipeline("bearing", seconds=2)
    r0, m0 = Counter(p.rejects), len(p.measurements)
    n = data.draw(st.integers(1, 15))
    for _ in range(n):
        for msg in v.parse(data.draw(mavlink_inputs(v))):
            p.on_mavlink(msg, 10.0)
            p.tick(10.0)
            assert_valid(p)
    _count(p, r0, m0, n)


def test_burst_of_1000_readings_a_second_for_10_s_keeps_memory_bounded():
    """10 s of vehicle time: positions at 10 Hz, 1,000 readings a second (UDP and MAVLink)."""
    p, v, t = flying_pipeline("bearing", seconds=2)
    rng = np.random.default_rng(7)
    gc.collect()
    warm = None
    r0, m0 = Counter(p.rejects), len(p.measurements)
    t0 = time.monotonic()
    n = 0
    for k in range(100):  # 100 position steps of 100 ms
        t += 100
        p.on_mavlink(v.packed(v.position(t, 60.0 + 0.1 * k, 60.0 + 0.2 * k)), t / 1000.0)
        for j in range(100):
            tr = t - 100 + j
            bearing = float(rng.uniform(0, 360)) if j % 10 else float(rng.choice([np.nan, 400.0]))
            if j % 2:
                p.on_datagram(json.dumps({"v": 1, "time_boot_ms": tr, "bearing_deg": bearing},
                                         allow_nan=True).encode(), t / 1000.0)  # fmt: skip
            else:
                msg = v.payload.debug_vect_encode(b"RADIO_BRG", tr * 1000, bearing, 0, 0)
                p.on_mavlink(v.packed(msg, v.payload), t / 1000.0)
            n += 1
        p.tick(t / 1000.0)
        if k == 9:
            gc.collect()
            warm = rss_kb() * 1024
        assert time.monotonic() - t0 < 60.0
    gc.collect()
    end = rss_kb() * 1024
    assert_valid(p)
    applied = len(p.measurements) - m0
    rejects = p.rejects - r0
    assert applied + sum(rejects.values()) + len(p.pending) == n
    assert rejects["reading.out_of_range"] >= n // 10 - 1, dict(rejects)
    # RSS: the flight record (one Measurement per applied reading) grows; nothing else does.
    per_reading = (end - warm) / max(applied - applied // 10, 1)
    print(f"\nburst: {n} readings in {time.monotonic() - t0:.1f} s wall, {applied} applied, "
          f"rejects {dict(rejects)}, RSS after 1 s {warm / 1e6:.1f} MB, after 10 s "
          f"{end / 1e6:.1f} MB, {per_reading:.0f} B per applied reading")
    assert per_reading < 2000
    FIGURES["inputs"] += n


class _Autopilot:
    def __init__(self, port):
        self.v = Vehicle()
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.to = ("127.0.0.1", port)

    def send(self, data: bytes):
        self.sock.sendto(data, self.to)


def test_running_service_survives_hostile_input_over_loopback(tmp_path):
    from onboard.service import Service

    mav_port, radio_port = free_port(), free_port()
    config = build(Config, {
        "sensor": {"modality": "bearing"}, "maps": {"provider": "exact"},
        "mavlink": {"connection": f"udpin:127.0.0.1:{mav_port}"},
        "radio": {"udp_listen": f"127.0.0.1:{radio_port}"},
        "logging": {"log_dir": str(tmp_path)}, "mission_id": "fuzz",
    })  # fmt: skip
    service = Service(config)
    run = Running(service)
    ap = _Autopilot(mav_port)
    radio = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rng = np.random.default_rng(3)
    sent = Counter()
    rss0 = None
    try:
        t = 1000
        wall0 = time.monotonic()
        for k in range(300):  # 30 s of vehicle time, 3 s of wall time
            t += 100
            ap.send(ap.v.wire(ap.v.heartbeat()) if k % 10 == 0 else b"")
            ap.send(ap.v.wire(ap.v.position(t, 50.0 + 0.3 * k, 80.0)))
            ap.send(bytes(rng.integers(0, 256, int(rng.integers(1, 200)), dtype=np.uint8)))
            sent["mavlink"] += 3
            for j in range(100):  # 1,000 readings per second of vehicle time
                choice = j % 10
                if choice == 0:
                    data = bytes(rng.integers(0, 256, int(rng.integers(0, 600)), dtype=np.uint8))
                elif choice == 1:
                    data = b'{"v": 1, "time_boot_ms": 5, "bearing_deg"' + b" " * 600
                elif choice == 2:
                    data = json.dumps({"v": 1, "time_boot_ms": t + 10**7, "bearing_deg": 10.0}
                                      ).encode()  # fmt: skip
                elif choice == 3:
                    data = b'{"v": 1, "time_boot_ms": %d, "bearing_deg": NaN}' % t
                elif choice == 4:
                    data = json.dumps({"v": 1, "time_boot_ms": t, "forward_dbm": 100.0,
                                       "aft_dbm": -60}).encode()  # fmt: skip
                else:
                    data = json.dumps({"v": 1, "time_boot_ms": t - 100 + j,
                                       "bearing_deg": float(rng.uniform(0, 360))}).encode()
                try:
                    radio.sendto(data, ("127.0.0.1", radio_port))
                except OSError:
                    sent["send_error"] += 1
                sent["radio"] += 1
            if k == 30:
                rss0 = rss_kb()
            time.sleep(max(0.0, wall0 + 0.01 * (k + 1) - time.monotonic()))
        wait_until(lambda: service._queue.qsize() == 0, 10.0)
        time.sleep(0.3)
        assert run.thread.is_alive(), "the service loop died"
        rss1 = rss_kb()
    finally:
        summary = run.stop()
        ap.sock.close()
        radio.close()
    p = service.pipeline
    assert_valid(p)
    rejects = summary["rejects"]
    # 3,000 valid readings pass the pacing, more than the loop can apply at 10x: the vehicle's
    # messages go first, and what waits beyond radio.max_age_s of vehicle time is too old.
    assert summary["measurements"] > 300, summary["measurements"]
    assert summary["measurements"] + rejects.get("pose.too_old", 0) > 2500, dict(rejects)
    for reason in ("udp.not_json", "udp.oversized", "reading.out_of_range",
                   "reading.wrong_modality", "pose.future"):  # fmt: skip
        assert rejects.get(reason, 0) > 0, (reason, rejects)
    print(f"\nservice over loopback: sent {dict(sent)}; applied {summary['measurements']}, "
          f"dropped events {summary['dropped_events']}, rejects {rejects}; "
          f"RSS {rss0 / 1024:.1f} MB after 3 s, {rss1 / 1024:.1f} MB at the end")
    assert rss1 - rss0 < 100 * 1024


def test_zz_print_figures():
    print(f"\nfuzz figures (pipeline): {dict(sorted(FIGURES.items()))}")
