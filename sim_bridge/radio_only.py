"""``sim-bridge radio --mavlink CONN``: the radio payload alone, attached to any MAVLink vehicle
(a real SITL behind a router, or this package's own bridge with ``--radio none``).

The pose comes from the vehicle's telemetry, asked for as the service asks for its own (an
ArduPilot port streams nothing until asked): GLOBAL_POSITION_INT (position and
``time_boot_ms``), ATTITUDE (yaw) and, without ``--field-origin``, HOME_POSITION for the field
origin. Readings are paced in vehicle time: the first position at or after each reading's due
time is measured from, and the reading carries that position's ``time_boot_ms``, so a simulator's
speed-up gives as many readings per simulated second as real time does. This pose is the
*estimated* one, not the truth the full bridge uses.
"""

from __future__ import annotations

import argparse
import math
import secrets
import sys
import time
from dataclasses import dataclass

import numpy as np

from onboard.geometry import GeoOrigin
from onboard.mavlink.link import open_connection
from onboard.mavlink.streams import StreamRequester, encode_request
from onboard.radio.wire import PAYLOAD_COMPONENT_ID
from onboard.vehicle import VehicleClock
from sim_bridge.faults import RadioImpairment
from sim_bridge.kraken import KrakenRadioOutput
from sim_bridge.mav import mavlink
from sim_bridge.options import (
    add_radio_options,
    emitter_fields,
    faults,
    kraken,
    radio_output,
    sensor,
    strength,
)
from sim_bridge.radio import (
    Emitter,
    MavlinkRadioOutput,
    RadioPayload,
    UdpRadioOutput,
    check_emitter_channels,
)

# Yaw from ATTITUDE is used with a position when it is at most this much older or newer, ms.
YAW_MATCH_MS = 500


@dataclass(frozen=True)
class TelemetryPose:
    """One vehicle pose from telemetry: degrees, autopilot ms."""

    lat_deg: float
    lon_deg: float
    yaw_deg: float
    time_boot_ms: int


class TelemetryTracker:
    """Follows one vehicle's GLOBAL_POSITION_INT / ATTITUDE / HOME_POSITION and its clock."""

    def __init__(self, system_id: int | None):
        self.system_id = system_id
        self.pose: TelemetryPose | None = None  # the newest
        self.home: tuple[float, float] | None = None
        self.clock = VehicleClock()
        self._yaw: tuple[int, float] | None = None  # (time_boot_ms, deg)

    def update(self, msg, local_s: float) -> str | None:
        """Take one message; returns its type when it came from the tracked vehicle."""
        kind = msg.get_type()
        src = msg.get_srcSystem()
        if kind == "HEARTBEAT" and self.system_id is None and msg.get_srcComponent() == 1 and (
            msg.type not in (mavlink.MAV_TYPE_GCS, mavlink.MAV_TYPE_ONBOARD_CONTROLLER)
        ):
            self.system_id = src
        if src != self.system_id or msg.get_srcComponent() != 1:
            return None
        t = getattr(msg, "time_boot_ms", None)
        if isinstance(t, int):
            self.clock.observe(local_s, t)
        if kind == "ATTITUDE":
            self._yaw = (msg.time_boot_ms, float(np.mod(math.degrees(msg.yaw), 360.0)))
        elif kind == "GLOBAL_POSITION_INT":
            yaw = None
            if self._yaw is not None and abs(self._yaw[0] - msg.time_boot_ms) <= YAW_MATCH_MS:
                yaw = self._yaw[1]
            elif msg.hdg != 65535:
                yaw = msg.hdg / 100.0
            if yaw is not None:
                self.pose = TelemetryPose(msg.lat * 1e-7, msg.lon * 1e-7, yaw, msg.time_boot_ms)
        elif kind == "HOME_POSITION":
            self.home = (msg.latitude * 1e-7, msg.longitude * 1e-7)
        return kind


class Telemetry:
    """The connection, the tracker and the stream requests, pumped by ``poll``."""

    def __init__(self, conn, tracker: TelemetryTracker, wanted: dict[str, float]):
        self.conn = conn
        self.tracker = tracker
        self.wanted = wanted
        self.streams: StreamRequester | None = None

    def poll(self, timeout_s: float) -> str | None:
        """Receive at most one message (waiting up to ``timeout_s``), then ask for what is
        missing; returns the type of a message from the vehicle."""
        try:
            msg = self.conn.recv_match(blocking=True, timeout=timeout_s)
        except OSError as e:  # the vehicle's link went away: keep trying, as the service does
            print(f"sim-bridge radio: link {e}; retrying", file=sys.stderr, flush=True)
            time.sleep(1.0)
            return None
        now = time.monotonic()
        kind = None if msg is None else self.tracker.update(msg, now)
        t = self.tracker
        if t.system_id is None:
            return kind
        if self.streams is None:
            self.streams = StreamRequester(self.wanted)
        now_ms = t.clock.now_ms(now)
        vehicle_s = None if now_ms is None else now_ms / 1000.0
        if kind is not None:
            self.streams.observe(kind, vehicle_s)
            if kind == "COMMAND_ACK":
                self.streams.on_ack(msg.command, msg.result)
        for r in self.streams.due(now, vehicle_s, t.clock.rate):
            self.conn.mav.send(encode_request(self.conn.mav, t.system_id, r))
        return kind


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="sim-bridge radio",
        description="Radio payload only: measures from a MAVLink vehicle's telemetry pose and "
                    "sends readings as UDP JSON (--radio-out udp) or as DEBUG_VECT from "
                    f"component {PAYLOAD_COMPONENT_ID} on the same connection (mavlink).",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--mavlink", required=True, metavar="CONN",
                   help="pymavlink connection string, e.g. udpin:127.0.0.1:14551, tcp:HOST:PORT")
    p.add_argument("--sysid", type=int, help="vehicle system id (default: first autopilot seen)")
    p.add_argument("--duration", type=float, help="stop after this many wall seconds")
    add_radio_options(p)
    # The field origin's older name.
    p.add_argument("--origin", dest="field_origin", type=p._option_string_actions[
        "--field-origin"].type, metavar="LAT,LON", help="same as --field-origin")
    return p


def _wait_for_origin(telemetry: Telemetry, deadline: float) -> tuple[float, float] | None:
    while time.monotonic() < deadline:
        telemetry.poll(0.2)
        if telemetry.tracker.home is not None:
            return telemetry.tracker.home
    return None


def main(argv: list[str] | None = None) -> int:
    from onboard.commands.args import join_negative_values

    parser = build_parser()
    a = parser.parse_args(join_negative_values(parser, list(sys.argv[1:] if argv is None
                                                            else argv)))  # fmt: skip
    if a.seed is None:
        a.seed = secrets.randbelow(2**31)
    payload_sensor = sensor(a)
    if payload_sensor is None:
        parser.error("--radio none makes no sense for the radio-only command")
    fault_config = faults(a)
    rng_emitter, rng_radio, rng_faults, rng_kraken = (
        np.random.default_rng(s) for s in np.random.SeedSequence(a.seed).spawn(4))
    try:
        conn = open_connection(a.mavlink, a.sysid or 1, PAYLOAD_COMPONENT_ID)
    except (ValueError, OSError) as e:
        parser.error(str(e))
    tracker = TelemetryTracker(a.sysid)
    wanted = {"GLOBAL_POSITION_INT": 10.0, "ATTITUDE": 10.0}
    if a.field_origin is None:
        wanted["HOME_POSITION"] = 0.5
    telemetry = Telemetry(conn, tracker, wanted)
    deadline = time.monotonic() + (a.duration if a.duration is not None else math.inf)
    origin = a.field_origin or _wait_for_origin(telemetry, deadline)
    if origin is None:
        print("no HOME_POSITION received and no --field-origin given", file=sys.stderr)
        return 1
    field_origin = GeoOrigin(origin[0], origin[1])
    try:
        emitters = [Emitter.place(field_origin, field_origin, field_size_m=a.field_size_m,
                                  rng=rng_emitter, **kw) for kw in emitter_fields(a)]
        check_emitter_channels(emitters)
    except ValueError as e:
        parser.error(str(e))
    print(f"sim-bridge radio seed={a.seed} origin={origin[0]:.7f},{origin[1]:.7f}", flush=True)
    for emitter in emitters:
        print(emitter.describe(), flush=True)
    payload = RadioPayload(payload_sensor, emitters[0], strength(a),
                           RadioImpairment(fault_config.radio, rng_faults),
                           rng_radio)
    if radio_output(a) == "udp":
        out = UdpRadioOutput(*a.radio_udp)
    elif radio_output(a) == "kraken":
        # The vehicle's UTC is not known here: the emulated Kraken stamps with this computer's
        # clock, as a real one on the companion computer does (the service's clock: companion).
        out = KrakenRadioOutput(kraken(a), strength(a), rng_kraken)
        print(f"radio kraken -> {out.url}", flush=True)
    else:
        out = MavlinkRadioOutput(tracker.system_id or 1, conn.write)
        conn.mav.srcSystem = tracker.system_id or 1
    period_ms = 1000.0 / a.radio_rate_hz
    next_reading_ms: float | None = None
    t0 = time.monotonic()
    next_hb = t0
    sent = 0
    while time.monotonic() < deadline:
        kind = telemetry.poll(0.05)
        now = time.monotonic()
        if isinstance(out, MavlinkRadioOutput) and now >= next_hb:
            next_hb = now + 1.0
            out.heartbeat()
        vehicle_ms = tracker.clock.now_ms(now)
        if isinstance(out, UdpRadioOutput) and vehicle_ms is not None:
            for _ in range(payload.impairment.garbage.count_due(vehicle_ms / 1000.0)):
                out.send_raw(payload.garbage(vehicle_ms))
        elif isinstance(out, KrakenRadioOutput) and vehicle_ms is not None:
            for _ in range(payload.impairment.garbage.count_due(vehicle_ms / 1000.0)):
                out.send_garbage(int(time.time() * 1000))
        pose = tracker.pose
        if kind != "GLOBAL_POSITION_INT" or pose is None:
            continue
        if next_reading_ms is None or pose.time_boot_ms < next_reading_ms - 10 * period_ms:
            next_reading_ms = pose.time_boot_ms + period_ms  # the first pose, or a reboot
            continue
        if pose.time_boot_ms < next_reading_ms:
            continue
        next_reading_ms = max(next_reading_ms + period_ms, pose.time_boot_ms)
        n, e, _ = field_origin.geodetic_to_ned(pose.lat_deg, pose.lon_deg)
        # Emitter and pose are both in the field frame here (home := field origin).
        readings = [(em, r) for em in emitters if (r := payload.measure(
            pose.time_boot_ms, pose.time_boot_ms / 1000.0, float(n), float(e), pose.yaw_deg,
            em)) is not None]  # fmt: skip
        if isinstance(out, KrakenRadioOutput):
            frame = [(r, em.distance_m(float(n), float(e))) for em, r in readings]
            sent += out.send_frame(frame, pose.yaw_deg, time.time() * 1000.0)
            continue
        for _, reading in readings:
            out.send(reading)
            sent += 1
    out.close()
    print(f"sim-bridge radio: {sent} readings sent", flush=True)
    return 0
