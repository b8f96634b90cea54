"""``onboard bench`` stage ``loop.flood``: the service's loop in real time under a reading flood.

A synthetic engaged vehicle (positions and attitude at 10 Hz, heartbeat at 4 Hz, health at
2 Hz, stamped with the wall clock as a real autopilot's would be) and a flood of valid-looking
bearings at ``rate_hz`` are put into the service's own event source (``onboard.loop.LiveEvents``)
as the link and radio threads put them, and drained batch by batch between ticks as the
service drains them. What matters is whether the target stream keeps its 10 Hz:
``max_target_gap_ms``, the longest wall-clock gap between two targets while the flood lasts
(the target at 10 Hz is 100 ms).
"""

from __future__ import annotations

import dataclasses
import threading
import time

import numpy as np

from onboard.config import Config
from onboard.mavlink.codec import mavlink

EKF_OK = mavlink.EKF_ATTITUDE | mavlink.EKF_VELOCITY_HORIZ | mavlink.EKF_POS_HORIZ_ABS
ARMED = mavlink.MAV_MODE_FLAG_SAFETY_ARMED | mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED


def run_flood(config: Config, rate_hz: float = 5000.0, seconds: float = 3.0,
              warmup_s: float = 1.0) -> dict:
    """Fly the synthetic vehicle for ``warmup_s`` (to engage), then ``seconds`` under the
    flood; returns the figures (all wall-clock)."""
    import logging

    quiet = logging.getLogger("onboard.service")
    level = quiet.level
    quiet.setLevel(logging.ERROR)  # the synthetic vehicle's missing messages are expected
    try:
        return _run(config, rate_hz, seconds, warmup_s)
    finally:
        quiet.setLevel(level)


def _run(config: Config, rate_hz: float, seconds: float, warmup_s: float) -> dict:
    from onboard.loop import LiveEvents
    from onboard.pipeline import Pipeline

    cfg = dataclasses.replace(config, sensor=dataclasses.replace(config.sensor,
                                                                 modality="bearing"))
    target_times: list[float] = []

    def send(msg, **_):
        if msg.get_type() == "SET_POSITION_TARGET_GLOBAL_INT":
            target_times.append(time.perf_counter())

    p = Pipeline(cfg, send=send)
    enc = mavlink.MAVLink(None, srcSystem=cfg.mavlink.system_id, srcComponent=1)
    parse = mavlink.MAVLink(None)
    lat, lon, _ = cfg.field.origin.ned_to_geodetic(cfg.field.size_m / 2, cfg.field.size_m / 2)
    lat_i, lon_i = int(round(float(lat) * 1e7)), int(round(float(lon) * 1e7))
    source = LiveEvents(maxsize=10**6)
    batches = source.events(threading.Event())

    def vehicle(name: str, *fields):
        m = getattr(enc, f"{name.lower()}_encode")(*fields)
        source.put(("mav", parse.parse_char(bytearray(m.pack(enc))), time.time()))

    rng = np.random.default_rng(0)
    t0 = time.perf_counter()
    boot0 = 100_000
    next_telemetry = next_health = 0.0
    flood_from = t0 + warmup_s
    offered = 0
    ticks = 0
    while (now := time.perf_counter()) < flood_from + seconds:
        boot_ms = boot0 + int((now - t0) * 1000)
        if now >= next_telemetry:
            next_telemetry = now + 0.1
            vehicle("GLOBAL_POSITION_INT", boot_ms, lat_i, lon_i, 614000, 30000, 0, 0, 0, 0)
            vehicle("ATTITUDE", boot_ms, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
            vehicle("EXTENDED_SYS_STATE", 0, mavlink.MAV_LANDED_STATE_IN_AIR)
            vehicle("HEARTBEAT", mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                    ARMED, 4, mavlink.MAV_STATE_ACTIVE)  # fmt: skip
        if now >= next_health:
            next_health = now + 0.5
            vehicle("EKF_STATUS_REPORT", EKF_OK, 0, 0, 0, 0, 0)
            vehicle("GPS_RAW_INT", 0, 3, lat_i, lon_i, 0, 0, 0, 0, 0, 10)
        if now >= flood_from:
            due = int((now - flood_from) * rate_hz) - offered
            for _ in range(due):
                body = f'{{"v": 1, "time_boot_ms": {boot_ms}, "bearing_deg": ' \
                       f'{float(rng.uniform(0.0, 360.0)):.2f}}}'
                source.put(("udp", body.encode(), time.time()))
            offered += due
        for kind, payload, t in batches:  # one batch, up to its tick
            if kind == "mav":
                p.on_mavlink(payload, t)
            elif kind == "udp":
                p.on_datagram(payload, t)
            else:
                p.tick(t)
                break
        ticks += 1
    during = [t for t in target_times if t >= flood_from]
    gaps = np.diff(during) * 1e3 if len(during) > 1 else np.array([np.inf])
    return {
        "engaged": p.engagement.state.value == "engaged",
        "readings_offered": offered,
        "readings_applied": p.applied,
        "rate_limited": p.rejects["reading.rate_limited"] + p.rejects["reading.duplicate"],
        "targets": len(during),
        "max_target_gap_ms": float(gaps.max()),
        "median_target_gap_ms": float(np.median(gaps)),
        "backlog_at_end": source.qsize(),
        "ticks_per_s": ticks / (time.perf_counter() - t0),
    }
