"""Wire formats of radio readings, shared by the service and the simulated payload.

A reading carries its own timestamp in the autopilot's clock (``time_boot_ms``, as in MAVLink
telemetry), so that the service can match it to the vehicle pose at that instant. A real front
end on the companion computer learns the offset between its clock and the autopilot's from
SYSTEM_TIME or TIMESYNC; the simulated payload uses the simulated clock directly.

Local source: one UDP datagram per reading, UTF-8 JSON, at most ``MAX_DATAGRAM_BYTES``::

    {"v": 1, "time_boot_ms": 123456, "bearing_deg": 231.5}
    {"v": 1, "time_boot_ms": 123456, "forward_dbm": -61.2, "aft_dbm": -67.9}
    {"v": 1, "epoch_ms": 1766500000123, "rssi_dbm": -71.5, "channel": 433920}
    {"v": 1, "epoch_ms": 1766500000123, "relative_bearing_deg": 12.0}

A reading is stamped either in the autopilot's boot time (``time_boot_ms``) or in Unix-epoch
milliseconds (``epoch_ms``, mapped to boot time by ``onboard.radio.clock``). ``channel`` (an
integer in [0, 2^24): a frequency in kHz or a tag id; 0 when absent) says which transmitter it
hears. ``relative_bearing_deg`` is clockwise from the vehicle's nose (the mounting offset
already applied); the service adds the yaw at the reading's time.

MAVLink source: the payload is a component of the vehicle's system that sends one DEBUG_VECT
per reading, ``time_usec`` the autopilot's boot time in microseconds, ``z`` the channel:

    name "RADIO_BRG": x = bearing_deg (from north)
    name "RADIO_BRB": x = bearing_deg (from the vehicle's nose)
    name "RADIO_FOV": x = forward_dbm, y = aft_dbm
    name "RADIO_RSS": x = rssi_dbm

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
DEBUG_VECT_BODY_BEARING = "RADIO_BRB"
DEBUG_VECT_RSSI = "RADIO_RSS"
# Channels are integers a float32 (DEBUG_VECT's z) carries exactly.
CHANNEL_LIMIT = 2**24
# Component id of the simulated payload (MAV_COMP_ID_PERIPHERAL).
PAYLOAD_COMPONENT_ID = 158


class WireError(ValueError):
    """A datagram or message that is not a valid reading; ``reason`` is a short stable label."""

    def __init__(self, reason: str, detail: str):
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


@dataclass(frozen=True)
class BearingReading:
    """A bearing in degrees, clockwise from north, or from the vehicle's nose when
    ``relative``."""

    time_boot_ms: int
    bearing_deg: float
    channel: int = 0
    relative: bool = False


@dataclass(frozen=True)
class FovReading:
    time_boot_ms: int
    forward_dbm: float
    aft_dbm: float
    channel: int = 0


@dataclass(frozen=True)
class RssiReading:
    """The received strength of an omnidirectional antenna, dBm."""

    time_boot_ms: int
    rssi_dbm: float
    channel: int = 0


Reading = BearingReading | FovReading | RssiReading


@dataclass(frozen=True)
class EpochStamped:
    """A reading stamped in Unix-epoch milliseconds of the clock ``clock`` names; its
    ``time_boot_ms`` is a placeholder until the service maps the stamp to boot time."""

    reading: Reading
    epoch_ms: float
    clock: str = "companion"


def _fields(reading: Reading) -> dict:
    if isinstance(reading, BearingReading):
        key = "relative_bearing_deg" if reading.relative else "bearing_deg"
        return {key: reading.bearing_deg}
    if isinstance(reading, FovReading):
        return {"forward_dbm": reading.forward_dbm, "aft_dbm": reading.aft_dbm}
    return {"rssi_dbm": reading.rssi_dbm}


def encode_json(reading: Reading | EpochStamped) -> bytes:
    if isinstance(reading, EpochStamped):
        d: dict = {"v": WIRE_VERSION, "epoch_ms": int(round(reading.epoch_ms))}
        reading = reading.reading
    else:
        d = {"v": WIRE_VERSION, "time_boot_ms": int(reading.time_boot_ms)}
    d.update(_fields(reading))
    if reading.channel:
        d["channel"] = int(reading.channel)
    return json.dumps(d, allow_nan=True).encode()


def _number(d: dict, key: str) -> float:
    v = d.get(key)
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise WireError("bad_field", f"{key} must be a number, got {v!r}")
    return float(v)


def check_channel(channel) -> int:
    """A channel must be an integer in [0, ``CHANNEL_LIMIT``); raises ``WireError``."""
    if isinstance(channel, bool) or not isinstance(channel, int) or not (
            0 <= channel < CHANNEL_LIMIT):
        raise WireError("bad_channel", f"channel={channel!r}")
    return channel


# The keys of each kind of reading (beside v, the stamp and channel).
_KINDS = {
    frozenset({"bearing_deg"}): lambda t, d, c: BearingReading(t, _number(d, "bearing_deg"), c),
    frozenset({"relative_bearing_deg"}): lambda t, d, c: BearingReading(
        t, _number(d, "relative_bearing_deg"), c, relative=True),
    frozenset({"forward_dbm", "aft_dbm"}): lambda t, d, c: FovReading(
        t, _number(d, "forward_dbm"), _number(d, "aft_dbm"), c),
    frozenset({"rssi_dbm"}): lambda t, d, c: RssiReading(t, _number(d, "rssi_dbm"), c),
}


def decode_json(data: bytes) -> Reading | EpochStamped:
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
    channel = check_channel(d.get("channel", 0))
    epoch = d.get("epoch_ms")
    if "time_boot_ms" in d or epoch is None:
        t = d.get("time_boot_ms")
        if isinstance(t, bool) or not isinstance(t, int) or not 0 <= t < 2**32 or (
                epoch is not None):
            raise WireError("bad_time", f"time_boot_ms={t!r}")
    elif isinstance(epoch, bool) or not isinstance(epoch, (int, float)) or not (
            0 < epoch < 2**53):
        raise WireError("bad_time", f"epoch_ms={epoch!r}")
    make = _KINDS.get(frozenset(d) - {"v", "time_boot_ms", "epoch_ms", "channel"})
    if make is None:
        raise WireError("unknown_kind", f"keys {sorted(d)[:6]}")
    if epoch is None:
        return make(t, d, channel)
    return EpochStamped(make(0, d, channel), float(epoch))


def debug_vect_fields(reading: Reading) -> tuple[str, int, float, float, float]:
    """(name, time_usec, x, y, z) of the DEBUG_VECT that carries a reading."""
    t_us = int(reading.time_boot_ms) * 1000
    c = float(reading.channel)
    if isinstance(reading, BearingReading):
        name = DEBUG_VECT_BODY_BEARING if reading.relative else DEBUG_VECT_BEARING
        return name, t_us, reading.bearing_deg, 0.0, c
    if isinstance(reading, FovReading):
        return DEBUG_VECT_FOV, t_us, reading.forward_dbm, reading.aft_dbm, c
    return DEBUG_VECT_RSSI, t_us, reading.rssi_dbm, 0.0, c


def reading_from_debug_vect(name: str, time_usec: int, x: float, y: float,
                            z: float = 0.0) -> Reading | None:
    """The reading a DEBUG_VECT carries, or None when the name is not one of ours (a channel
    that is not a whole number in range reads as ``WireError``)."""
    name = name.rstrip("\x00") if isinstance(name, str) else name
    if name not in (DEBUG_VECT_BEARING, DEBUG_VECT_BODY_BEARING, DEBUG_VECT_FOV,
                    DEBUG_VECT_RSSI):
        return None
    if not (math.isfinite(z) and z == int(z)):
        raise WireError("bad_channel", f"channel={z!r}")
    t, c = int(time_usec // 1000), check_channel(int(z))
    if name == DEBUG_VECT_FOV:
        return FovReading(t, float(x), float(y), c)
    if name == DEBUG_VECT_RSSI:
        return RssiReading(t, float(x), c)
    return BearingReading(t, float(x), c, relative=name == DEBUG_VECT_BODY_BEARING)


def is_finite_reading(reading: Reading) -> bool:
    if isinstance(reading, BearingReading):
        return math.isfinite(reading.bearing_deg)
    if isinstance(reading, RssiReading):
        return math.isfinite(reading.rssi_dbm)
    return math.isfinite(reading.forward_dbm) and math.isfinite(reading.aft_dbm)
