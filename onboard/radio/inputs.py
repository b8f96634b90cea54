"""Front ends in: one adapter per ``radio.inputs[].kind`` (docs/radios.md).

Each adapter is two parts. Its *source* (a thread that owns a socket or polls a page) only
receives and hands ``(bytes, local_time_s)`` on, as the UDP source does; its *decoder* turns
those bytes into readings, ``EpochStamped`` readings or ``WireError`` items, in the pipeline's
loop, so that every rejection is counted in one place whatever the source. NAMED_VALUE_FLOAT
readings arrive over MAVLink and need no source of their own.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace

from onboard.config import RadioInput
from onboard.radio.wire import (
    BearingReading,
    EpochStamped,
    Reading,
    RssiReading,
    WireError,
    decode_json,
)

Item = Reading | EpochStamped | WireError


def kraken_settings(inp: RadioInput):
    from onboard.radio.kraken import KrakenSettings

    return KrakenSettings(array_offset_deg=inp.array_offset_deg,
                          min_confidence=inp.min_confidence, min_power_db=inp.min_power_db,
                          clock=inp.clock, channel=inp.channel)  # fmt: skip


def decoder_for(inp: RadioInput) -> Callable[[bytes], list[Item]]:
    """The function that reads one body or datagram of this input."""
    if inp.kind in ("kraken_http", "kraken_post"):
        from onboard.radio import kraken

        settings = kraken_settings(inp)
        decode = kraken.decode_csv if inp.kind == "kraken_http" else kraken.decode_post
        return lambda data: decode(data, settings)
    if inp.kind == "json_udp":
        def json_datagram(data: bytes) -> list[Item]:
            try:
                item = decode_json(data)
            except WireError as e:
                return [e]
            if isinstance(item, EpochStamped):
                item = replace(item, clock=inp.clock)
            return [item]

        return json_datagram
    raise ValueError(f"a {inp.kind} input has no byte decoder (it arrives over MAVLink)")


def start_source(inp: RadioInput, on_bytes: Callable[[bytes, float], None]):
    """The thread that receives this input's bytes (started), or None for MAVLink inputs."""
    if inp.kind == "kraken_http":
        from onboard.radio.kraken import KrakenHttpPoller

        source = KrakenHttpPoller(inp.url, on_bytes, period_s=inp.period_s)
    elif inp.kind == "kraken_post":
        from onboard.radio.kraken import KrakenPostServer

        source = KrakenPostServer(inp.listen, on_bytes)
    elif inp.kind == "json_udp":
        from onboard.radio.udp import UdpRadioSource

        source = UdpRadioSource(inp.listen, on_bytes)
    else:
        return None
    source.start()
    return source


def describe(inp: RadioInput) -> str:
    where = inp.url or inp.listen or f"NAMED_VALUE_FLOAT {inp.name!r}"
    return f"{inp.kind} {where} (clock {inp.clock})"


def named_value_reading(inp: RadioInput, time_boot_ms: int, value: float) -> Reading:
    """The reading a NAMED_VALUE_FLOAT of this input carries (stamped in boot time)."""
    channel = inp.channel or 0
    if inp.quantity == "rssi_dbm":
        return RssiReading(time_boot_ms, value, channel)
    return BearingReading(time_boot_ms, value, channel,
                          relative=inp.quantity == "relative_bearing_deg")  # fmt: skip
