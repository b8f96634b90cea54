"""Wire formats of radio readings, shared by the service and the simulated payload.

A reading carries its own timestamp in the autopilot's clock (``time_boot_ms``, as in MAVLink
telemetry), so that the service can match it to the vehicle pose at that instant. A real front
end on the companion computer learns the offset between its clock and the autopilot's from
SYSTEM_TIME or TIMESYNC; the simulated payload uses the simulated clock directly.

Local source: one UDP datagram per reading, UTF-8 JSON, at most ``MAX_DATAGRAM_BYTES``::

    {"v": 1, "time_boot_ms": 123456, "bearing_deg": 231.5}
    {"v": 1, "time_boot_ms": 123456, "forward_dbm": -61.2, "aft_dbm": -67.9}

MAVLink source: the payload is a component of the vehicle's system that sends one DEBUG_VECT
per reading, ``time_usec`` the autopilot's boot time in microseconds:

    name "RADIO_BRG": x = bearing_deg, y = z = 0
    name "RADIO_FOV": x = forward_dbm, y = aft_dbm, z = 0

The service logs every reading, whatever its source, as that DEBUG_VECT in its .tlog, so one
file replays the whole flight.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass

WIRE_VERSION = 1
MAX_DATAGRAM_BYTES = 512
DEBUG_VECT_BEARING = "RADIO_BRG"
DEBUG_VECT_FOV = "RADIO_FOV"
# Component id of the simulated payload (MAV_COMP_ID_PERIPHERAL).
PAYLOAD_COMPONENT_ID = 158


class WireError(ValueError):
    """A datagram or message that is not a valid reading; ``reason`` is a short stable label."""

    def __init__(self, reason: str, detail: str):
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


@dataclass(frozen=True)
class BearingReading:
    time_boot_ms: int
    bearing_deg: float


@dataclass(frozen=True)
class FovReading:
    time_boot_ms: int
    forward_dbm: float
    aft_dbm: float


Reading = BearingReading | FovReading


def encode_json(reading: Reading) -> bytes:
    d: dict = {"v": WIRE_VERSION, "time_boot_ms": int(reading.time_boot_ms)}
    if isinstance(reading, BearingReading):
        d["bearing_deg"] = reading.bearing_deg
    else:
        d["forward_dbm"] = reading.forward_dbm
        d["aft_dbm"] = reading.aft_dbm
    return json.dumps(d, allow_nan=True).encode()


def _number(d: dict, key: str) -> float:
    v = d.get(key)
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise WireError("bad_field", f"{key} must be a number, got {v!r}")
    return float(v)


def decode_json(data: bytes) -> Reading:
    """Parse one datagram; raises ``WireError`` (never anything else) on malformed input.

    Only the structure is checked here; physical ranges (NaN, bearings outside [0, 360),
    implausible dBm) are the sensor model's to judge.
    """
    if len(data) > MAX_DATAGRAM_BYTES:
        raise WireError("oversized", f"{len(data)} bytes > {MAX_DATAGRAM_BYTES}")
    try:
        d = json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as e:
        raise WireError("not_json", str(e)[:80]) from None
    if not isinstance(d, dict):
        raise WireError("not_object", type(d).__name__)
    if d.get("v") != WIRE_VERSION:
        raise WireError("bad_version", f"v={d.get('v')!r}")
    t = d.get("time_boot_ms")
    if isinstance(t, bool) or not isinstance(t, int) or not 0 <= t < 2**32:
        raise WireError("bad_time", f"time_boot_ms={t!r}")
    if "bearing_deg" in d and "forward_dbm" not in d:
        return BearingReading(t, _number(d, "bearing_deg"))
    if "forward_dbm" in d and "aft_dbm" in d and "bearing_deg" not in d:
        return FovReading(t, _number(d, "forward_dbm"), _number(d, "aft_dbm"))
    raise WireError("unknown_kind", f"keys {sorted(d)[:6]}")


def debug_vect_fields(reading: Reading) -> tuple[str, int, float, float, float]:
    """(name, time_usec, x, y, z) of the DEBUG_VECT that carries a reading."""
    t_us = int(reading.time_boot_ms) * 1000
    if isinstance(reading, BearingReading):
        return DEBUG_VECT_BEARING, t_us, reading.bearing_deg, 0.0, 0.0
    return DEBUG_VECT_FOV, t_us, reading.forward_dbm, reading.aft_dbm, 0.0


def reading_from_debug_vect(name: str, time_usec: int, x: float, y: float) -> Reading | None:
    """The reading a DEBUG_VECT carries, or None when the name is not one of ours."""
    name = name.rstrip("\x00") if isinstance(name, str) else name
    if name == DEBUG_VECT_BEARING:
        return BearingReading(int(time_usec // 1000), float(x))
    if name == DEBUG_VECT_FOV:
        return FovReading(int(time_usec // 1000), float(x), float(y))
    return None


def is_finite_reading(reading: Reading) -> bool:
    if isinstance(reading, BearingReading):
        return math.isfinite(reading.bearing_deg)
    return math.isfinite(reading.forward_dbm) and math.isfinite(reading.aft_dbm)
