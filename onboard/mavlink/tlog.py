"""Telemetry log writer: 8-byte big-endian microseconds since the epoch, then the raw packet.

pymavlink's ``setup_logfile`` writes nothing for UDP and never logs outgoing messages, so the
service writes its own: every message in and out, in the order the service processed them.
MAVProxy's and pymavlink's tools (mavlogdump.py) read the result.

A write that fails (a full disk, a removed card) never reaches the caller: the writer stops
writing, keeps the error in ``error`` for the service to report, and the flight goes on.
"""

from __future__ import annotations

import logging
import struct
import threading
from pathlib import Path

log = logging.getLogger("onboard.mavlink")


class TlogWriter:
    """Append-only .tlog; ``write`` may be called from several threads."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "ab")  # noqa: SIM115 (closed in close())
        self._lock = threading.Lock()
        self.packets = 0
        self.error: OSError | None = None  # the first failed write; nothing is written after

    def _failed(self, e: OSError) -> None:
        self.error = e
        log.error("telemetry log %s: %s; no more is logged", self.path, e)

    def write(self, packet: bytes, t_unix_s: float) -> None:
        stamp = struct.pack(">Q", int(t_unix_s * 1e6))
        with self._lock:
            if self.error is not None:
                return
            try:
                self._file.write(stamp + bytes(packet))
            except OSError as e:
                self._failed(e)
                return
            self.packets += 1

    def flush(self) -> None:
        with self._lock:
            if self.error is None:
                try:
                    self._file.flush()
                except OSError as e:
                    self._failed(e)

    def close(self) -> None:
        with self._lock:
            if not self._file.closed:
                try:
                    self._file.close()
                except OSError as e:
                    if self.error is None:
                        self._failed(e)
