"""Telemetry log writer: 8-byte big-endian microseconds since the epoch, then the raw packet.

pymavlink's ``setup_logfile`` writes nothing for UDP and never logs outgoing messages, so the
service writes its own: every message in and out, in the order the service processed them.
MAVProxy's and pymavlink's tools (mavlogdump.py) read the result.
"""

from __future__ import annotations

import struct
import threading
from pathlib import Path


class TlogWriter:
    """Append-only .tlog; ``write`` may be called from several threads."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "ab")  # noqa: SIM115 (closed in close())
        self._lock = threading.Lock()
        self.packets = 0

    def write(self, packet: bytes, t_unix_s: float) -> None:
        stamp = struct.pack(">Q", int(t_unix_s * 1e6))
        with self._lock:
            self._file.write(stamp + bytes(packet))
            self.packets += 1

    def flush(self) -> None:
        with self._lock:
            self._file.flush()

    def close(self) -> None:
        with self._lock:
            if not self._file.closed:
                self._file.close()
