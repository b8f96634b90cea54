"""``sim-bridge radio --mavlink CONN``: the radio payload alone, attached to any MAVLink vehicle
(a real SITL behind a router, or this package's own bridge with ``--radio none``).

The pose comes from the vehicle's telemetry: GLOBAL_POSITION_INT (position, and
``time_boot_ms`` for the reading timestamps) and ATTITUDE (yaw). The field origin is
``--origin LAT,LON`` or, failing that, the vehicle's HOME_POSITION (requested with
MAV_CMD_REQUEST_MESSAGE). Readings are paced by the wall clock (a real vehicle runs in real
time); their ``time_boot_ms`` is the last GLOBAL_POSITION_INT's plus the wall time since it.
This pose is the *estimated* one, not the truth the full bridge uses.
"""

from __future__ import annotations

import argparse
import math
import secrets
import sys
import time
from dataclasses import dataclass

import numpy as np

import sim_bridge.mav  # noqa: F401 - sets MAVLINK20 before pymavlink.mavutil loads
from onboard.geometry import GeoOrigin
from onboard.radio.wire import PAYLOAD_COMPONENT_ID
from sim_bridge.faults import RadioImpairment
from sim_bridge.mav import mavlink
from sim_bridge.radio import Emitter, MavlinkRadioOutput, RadioPayload, UdpRadioOutput


@dataclass(frozen=True)
class TelemetryPose:
    """Last known vehicle pose from telemetry: degrees, metres AMSL, autopilot ms."""

    lat_deg: float
    lon_deg: float
    yaw_deg: float
    time_boot_ms: int
    wall_s: float


class TelemetryTracker:
    """Follows one vehicle's GLOBAL_POSITION_INT / ATTITUDE / HOME_POSITION."""

    def __init__(self, system_id: int | None):
        self.system_id = system_id
        self.pose: TelemetryPose | None = None
        self.home: tuple[float, float] | None = None
        self._yaw_deg: float | None = None

    def update(self, msg, wall_s: float) -> None:
        kind = msg.get_type()
        src = msg.get_srcSystem()
        if kind == "HEARTBEAT" and self.system_id is None and msg.get_srcComponent() == 1 and (
            msg.type not in (mavlink.MAV_TYPE_GCS, mavlink.MAV_TYPE_ONBOARD_CONTROLLER)
        ):
            self.system_id = src
        if src != self.system_id:
            return
        if kind == "ATTITUDE":
            self._yaw_deg = float(np.mod(math.degrees(msg.yaw), 360.0))
        elif kind == "GLOBAL_POSITION_INT":
            yaw = self._yaw_deg
            if yaw is None and msg.hdg != 65535:
                yaw = msg.hdg / 100.0
            if yaw is not None:
                self.pose = TelemetryPose(msg.lat * 1e-7, msg.lon * 1e-7, yaw, msg.time_boot_ms,
                                          wall_s)
        elif kind == "HOME_POSITION":
            self.home = (msg.latitude * 1e-7, msg.longitude * 1e-7)


def build_parser() -> argparse.ArgumentParser:
    from sim_bridge.cli import add_radio_options

    p = argparse.ArgumentParser(
        prog="sim-bridge radio",
        description="Radio payload only: measures from a MAVLink vehicle's telemetry pose and "
                    "sends readings as UDP JSON (--radio-out udp) or as DEBUG_VECT from "
                    f"component {PAYLOAD_COMPONENT_ID} on the same connection (mavlink).",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--mavlink", required=True, metavar="CONN",
                   help="pymavlink connection string, e.g. udpin:0.0.0.0:14551, tcp:HOST:PORT")
    p.add_argument("--origin", type=lambda s: tuple(float(v) for v in s.split(",")),
                   metavar="LAT,LON", help="field origin (SW corner); default: HOME_POSITION")
    p.add_argument("--sysid", type=int, help="vehicle system id (default: first autopilot seen)")
    p.add_argument("--duration", type=float, help="stop after this many wall seconds")
    p.add_argument("--stale-s", type=float, default=2.0,
                   help="no readings when the last position is older than this, wall s")
    add_radio_options(p)
    return p


def main(argv: list[str] | None = None) -> int:
    from pymavlink import mavutil

    from sim_bridge.cli import _faults, _sensor, _strength

    parser = build_parser()
    a = parser.parse_args(argv)
    if a.seed is None:
        a.seed = secrets.randbelow(2**31)
    sensor = _sensor(a)
    if sensor is None:
        parser.error("--radio none makes no sense for the radio-only command")
    faults = _faults(a)
    rng_emitter, rng_radio, rng_faults = (np.random.default_rng(s) for s in
                                          np.random.SeedSequence(a.seed).spawn(3))
    conn = mavutil.mavlink_connection(a.mavlink, source_system=a.sysid or 1,
                                      source_component=PAYLOAD_COMPONENT_ID)
    tracker = TelemetryTracker(a.sysid)
    deadline = time.monotonic() + (a.duration if a.duration is not None else math.inf)
    origin = None if a.origin is None else (a.origin[0], a.origin[1])
    next_request = 0.0
    while origin is None and time.monotonic() < deadline:
        msg = conn.recv_match(blocking=True, timeout=0.2)
        now = time.monotonic()
        if msg is not None:
            tracker.update(msg, now)
        if tracker.home is not None:
            origin = tracker.home
        elif tracker.system_id is not None and now >= next_request:
            next_request = now + 1.0
            conn.mav.command_long_send(tracker.system_id, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0,
                                       mavlink.MAVLINK_MSG_ID_HOME_POSITION, 0, 0, 0, 0, 0, 0)
    if origin is None:
        print("no HOME_POSITION received and no --origin given", file=sys.stderr)
        return 1
    field_origin = GeoOrigin(origin[0], origin[1])
    emitter = Emitter.place(field_origin, field_origin, field_ne_m=a.emitter_ned,
                            latlon=a.emitter_latlon, field_size_m=a.field_size_m, rng=rng_emitter)
    print(f"sim-bridge radio seed={a.seed} origin={origin[0]:.7f},{origin[1]:.7f}", flush=True)
    print(emitter.describe(), flush=True)
    payload = RadioPayload(sensor, emitter, _strength(a), RadioImpairment(faults.radio, rng_faults),
                           rng_radio)
    if a.radio_out == "udp":
        out = UdpRadioOutput(*a.radio_udp)
    else:
        out = MavlinkRadioOutput(tracker.system_id or 1, conn.write)
        conn.mav.srcSystem = tracker.system_id or 1
    period = 1.0 / a.radio_rate_hz
    t0 = time.monotonic()
    next_reading = t0 + period
    next_hb = t0
    while time.monotonic() < deadline:
        msg = conn.recv_match(blocking=True, timeout=min(0.05, max(0.0, next_reading -
                                                                   time.monotonic())))
        now = time.monotonic()
        if msg is not None:
            tracker.update(msg, now)
        if isinstance(out, MavlinkRadioOutput) and now >= next_hb:
            next_hb = now + 1.0
            out.heartbeat()
        if isinstance(out, UdpRadioOutput):
            for _ in range(payload.impairment.garbage.count_due(now - t0)):
                out.send_raw(payload.garbage(0))
        if now < next_reading:
            continue
        next_reading += period
        pose = tracker.pose
        if pose is None or now - pose.wall_s > a.stale_s:
            continue
        n, e, _ = field_origin.geodetic_to_ned(pose.lat_deg, pose.lon_deg)
        t_ms = (pose.time_boot_ms + int(round((now - pose.wall_s) * 1000))) % 2**32
        # Emitter and pose are both in the field frame here (home := field origin).
        reading = payload.measure(t_ms, now - t0, float(n), float(e), pose.yaw_deg)
        if reading is not None:
            out.send(reading)
    out.close()
    return 0
