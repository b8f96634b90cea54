"""sim_bridge's MAVLink: the service's own dialect module (MAVLink 2, ardupilotmega, set up
by ``onboard.mavlink``), per-component encoders and a robust parser. Encoders here never share
state with a pymavlink connection."""

from __future__ import annotations

import time

from onboard.mavlink import signing
from onboard.mavlink.codec import mavlink  # MAVLink 2, the ardupilotmega dialect

__all__ = ["mavlink", "Encoder", "new_parser"]


class _Capture:
    """File-like sink that keeps the last packet ``MAVLink.send`` wrote."""

    def __init__(self):
        self.buf = b""

    def write(self, data: bytes) -> None:
        self.buf = bytes(data)


class Encoder:
    """Packs messages as one (system, component), with its own sequence counter."""

    def __init__(self, system_id: int, component_id: int):
        self._sink = _Capture()
        self.mav = mavlink.MAVLink(self._sink, srcSystem=system_id, srcComponent=component_id)

    @property
    def system_id(self) -> int:
        return self.mav.srcSystem

    @property
    def component_id(self) -> int:
        return self.mav.srcComponent

    def pack(self, msg) -> bytes:
        """Serialise one message (MAVLink 2 framing), advancing the sequence number; a signed
        one is stamped no earlier than the clock, as an autopilot does."""
        signing.keep_up(self.mav, time.time())
        self.mav.send(msg)
        return self._sink.buf


def new_parser() -> mavlink.MAVLink:
    """A receive-side parser that skips garbage instead of raising."""
    p = mavlink.MAVLink(None)
    p.robust_parsing = True
    return p
