"""What the pipeline sends: one encoder for everything it emits (and logs), one sink."""

from __future__ import annotations

from collections.abc import Callable

from onboard.mavlink import codec
from onboard.mavlink.codec import mavlink


class Output:
    """Encodes as the service's component and hands messages to ``send`` (the link's queue;
    None sends nothing, as in a replay). Everything the pipeline emits goes through here."""

    def __init__(self, system_id: int, send: Callable[..., None] | None,
                 component_id: int = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER):
        self.mav = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self._send = send

    def emit(self, msg) -> None:
        if self._send is not None:
            self._send(msg)

    def target(self, msg, expires_s: float, still_valid: Callable[[], bool]) -> None:
        """A position target: the link drops it after ``expires_s`` (local time) or once
        ``still_valid()`` turns false, instead of sending it late."""
        if self._send is not None:
            self._send(msg, expires_s=expires_s, still_valid=still_valid, tag="target")

    def statustext(self, text: str, severity: int = mavlink.MAV_SEVERITY_INFO) -> None:
        self.emit(codec.encode_statustext(self.mav, text[:50], severity))

    def command_long(self, target: int, comp: int, command: int, *params) -> None:
        self.emit(codec.encode_command(self.mav, target, comp, command, *params))


def packed(prefix: str, items: tuple[str, ...], width: int = 50) -> list[str]:
    """``prefix item item ...`` split into STATUSTEXT-sized lines (at most ``width`` chars)."""
    lines, line = [], prefix
    for item in items:
        if len(line) + 1 + len(item) > width and line != prefix:
            lines.append(line)
            line = prefix
        line = f"{line} {item}"
    lines.append(line[:width])
    return lines
