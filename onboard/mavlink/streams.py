"""Asking the autopilot for the telemetry the service needs, until it arrives at its rate.

ArduPilot's default stream rates are zero on every port (``MAVn_*`` parameters): a companion
that does not ask hears HEARTBEAT and STATUSTEXT and nothing else. PX4 streams by default, but
not necessarily at the rates wanted. So the requester asks as soon as the vehicle's heartbeat is
heard (it needs no vehicle clock for that: on a silent port there is none yet), judges each
message's rate on the vehicle clock, and asks again, with back-off, for every message that does
not arrive at its rate:

- first with MAV_CMD_SET_MESSAGE_INTERVAL (ArduPilot >= 3.6, PX4);
- for a message still absent after ``FALLBACK_AFTER`` tries, or once the autopilot answers that
  command with MAV_RESULT_UNSUPPORTED (old firmware), also with REQUEST_DATA_STREAM for the
  ArduPilot stream group that holds it, or MAV_CMD_REQUEST_MESSAGE where no group does.

A message that arrives, but slower than asked after ``SETTLE_AFTER`` tries, is accepted as it
comes (the link or the autopilot may not go faster) and no longer asked for. The class is pure
bookkeeping: ``due`` returns what to send, the caller encodes it; times are passed in.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

from onboard.mavlink import codec
from onboard.mavlink.codec import mavlink

# Tries of SET_MESSAGE_INTERVAL before REQUEST_DATA_STREAM is sent as well.
FALLBACK_AFTER = 2
# Tries after which a message that arrives, however slowly, is no longer asked for.
SETTLE_AFTER = 4
# Local seconds between tries: the first retry, and the cap of the doubling back-off.
RETRY_S = 1.0
MAX_RETRY_S = 10.0

# ArduPilot's REQUEST_DATA_STREAM groups (libraries/GCS_MAVLink, STREAM_*_msgs).
ARDUPILOT_STREAM_OF = {
    "SYS_STATUS": mavlink.MAV_DATA_STREAM_EXTENDED_STATUS,
    "GPS_RAW_INT": mavlink.MAV_DATA_STREAM_EXTENDED_STATUS,
    "GLOBAL_POSITION_INT": mavlink.MAV_DATA_STREAM_POSITION,
    "LOCAL_POSITION_NED": mavlink.MAV_DATA_STREAM_POSITION,
    "ATTITUDE": mavlink.MAV_DATA_STREAM_EXTRA1,
    "VFR_HUD": mavlink.MAV_DATA_STREAM_EXTRA2,
    "SYSTEM_TIME": mavlink.MAV_DATA_STREAM_EXTRA3,
    "EKF_STATUS_REPORT": mavlink.MAV_DATA_STREAM_EXTRA3,
    "BATTERY_STATUS": mavlink.MAV_DATA_STREAM_EXTRA3,
}


def msg_id(name: str) -> int:
    return getattr(mavlink, f"MAVLINK_MSG_ID_{name}")


@dataclass(frozen=True)
class Request:
    """One thing to send: ``kind`` in {"interval", "data_stream", "request_message"}.

    ``ident``: the message id (interval, request_message) or the stream id (data_stream);
    ``hz``: the rate asked for (0 for request_message).
    """

    kind: str
    ident: int
    hz: float


def encode_request(mav, target_system: int, r: Request,
                   target_component: int = mavlink.MAV_COMP_ID_AUTOPILOT1):  # fmt: skip
    """The MAVLink message that carries one request."""
    if r.kind == "interval":
        return codec.encode_message_interval(mav, target_system, target_component, r.ident, r.hz)
    if r.kind == "data_stream":
        rate_hz = max(1, math.ceil(r.hz))  # the field is an integer
        return mav.request_data_stream_encode(target_system, target_component, r.ident, rate_hz, 1)
    return codec.encode_command(
        mav, target_system, target_component, mavlink.MAV_CMD_REQUEST_MESSAGE, r.ident
    )


@dataclass
class _Stream:
    name: str
    hz: float
    arrivals_s: deque = field(default_factory=lambda: deque(maxlen=6))  # vehicle seconds
    tries: int = 0
    next_try_s: float = 0.0  # local seconds
    first_try_s: float | None = None
    settled: bool = False

    @property
    def period_s(self) -> float:
        return 1.0 / self.hz

    def at_rate(self, vehicle_s: float | None) -> bool:
        """Arriving now, at no less than 5/8 of the rate asked for."""
        a = self.arrivals_s
        if vehicle_s is None or len(a) < 2:
            return False
        if vehicle_s - a[-1] > 2.5 * self.period_s + 0.5:
            return False
        return (a[-1] - a[0]) / (len(a) - 1) <= 1.6 * self.period_s

    def arriving(self, vehicle_s: float | None) -> bool:
        """Heard recently, at whatever rate."""
        a = self.arrivals_s
        if not a or vehicle_s is None:
            return False
        return vehicle_s - a[-1] <= max(3.0 * self.period_s, 3.0) + 0.5

    def observed_hz(self) -> float | None:
        a = self.arrivals_s
        if len(a) < 2 or a[-1] <= a[0]:
            return None
        return (len(a) - 1) / (a[-1] - a[0])


class StreamRequester:
    """Which telemetry to ask for, and when; ``wanted`` maps message names to rates in Hz."""

    def __init__(self, wanted: dict[str, float], use_data_streams: bool = True):
        for name, hz in wanted.items():
            msg_id(name)  # an unknown name fails here, not in flight
            if not (math.isfinite(hz) and hz > 0):
                raise ValueError(f"stream {name}: rate must be a positive number, got {hz!r}")
        self.streams = {name: _Stream(name, float(hz)) for name, hz in wanted.items()}
        self.use_data_streams = use_data_streams
        self.legacy = False  # the autopilot answered SET_MESSAGE_INTERVAL with UNSUPPORTED
        self.requests_sent = 0

    def observe(self, name: str, vehicle_s: float | None) -> None:
        """One message of type ``name`` arrived at vehicle time ``vehicle_s``."""
        s = self.streams.get(name)
        if s is None or vehicle_s is None:
            return
        if s.arrivals_s and vehicle_s < s.arrivals_s[-1]:
            s.arrivals_s.clear()  # the vehicle clock went back: a reboot
        s.arrivals_s.append(vehicle_s)

    def on_ack(self, command: int, result: int) -> None:
        if command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL and (
            result == mavlink.MAV_RESULT_UNSUPPORTED
        ):
            self.legacy = True

    def due(self, local_s: float, vehicle_s: float | None, rate: float = 1.0) -> list[Request]:
        """What to send now. ``rate``: vehicle seconds per local second (a simulator's
        speed-up), so that a slow message is given a few of its periods before it is judged."""
        out: list[Request] = []
        groups: dict[int, float] = {}
        for s in self.streams.values():
            if s.at_rate(vehicle_s):
                s.tries, s.settled = 0, False  # a later stop (a reboot) is asked for at once
                continue
            if s.settled:
                if s.arriving(vehicle_s):
                    continue
                s.tries, s.settled = 0, False
            if local_s < s.next_try_s:
                continue
            if s.tries >= SETTLE_AFTER and s.arriving(vehicle_s):
                s.settled = True
                continue
            if s.first_try_s is None:
                s.first_try_s = local_s
            s.tries += 1
            back_off = min(RETRY_S * 2 ** (s.tries - 1), MAX_RETRY_S)
            s.next_try_s = local_s + max(back_off, 3.0 * s.period_s / max(rate, 1e-3))
            if not self.legacy:
                out.append(Request("interval", msg_id(s.name), s.hz))
            fall_back = self.legacy or (s.tries > FALLBACK_AFTER and not s.arriving(vehicle_s))
            if fall_back and self.use_data_streams:
                group = ARDUPILOT_STREAM_OF.get(s.name)
                if group is not None:
                    groups[group] = max(groups.get(group, 0.0), s.hz)
                elif s.name != "HEARTBEAT":  # always sent, at 1 Hz, whatever is asked
                    out.append(Request("request_message", msg_id(s.name), 0.0))
        out += [Request("data_stream", g, hz) for g, hz in sorted(groups.items())]
        self.requests_sent += len(out)
        return out

    def missing(self, local_s: float, vehicle_s: float | None, grace_s: float) -> list[str]:
        """Messages asked for at least ``grace_s`` local seconds ago that are not arriving."""
        return [
            s.name
            for s in self.streams.values()
            if s.first_try_s is not None
            and local_s - s.first_try_s >= grace_s
            and not s.arriving(vehicle_s)
        ]

    def slow(self) -> dict[str, tuple[float, float | None]]:
        """Messages accepted below their rate: name -> (asked Hz, observed Hz)."""
        return {s.name: (s.hz, s.observed_hz()) for s in self.streams.values() if s.settled}
