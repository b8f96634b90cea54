"""Local radio source: UDP datagrams on loopback (see ``onboard.radio.wire`` for the format).

The thread only receives; parsing, validation and counting happen in the pipeline, so that
rejects are counted in one place whatever the source.
"""

from __future__ import annotations

import logging
import socket
import threading
import time
from collections.abc import Callable

from onboard.radio.wire import MAX_DATAGRAM_BYTES

log = logging.getLogger("onboard.radio")


def parse_host_port(spec: str) -> tuple[str, int]:
    host, sep, port = spec.rpartition(":")
    if not sep or not port.isdigit() or not 0 <= int(port) < 65536:
        raise ValueError(f"expected HOST:PORT, got {spec!r}")
    return host or "127.0.0.1", int(port)


class UdpRadioSource(threading.Thread):
    """Receives datagrams and hands ``(bytes, local_time_s)`` to ``on_datagram``."""

    def __init__(self, listen: str, on_datagram: Callable[[bytes, float], None]):
        super().__init__(name=f"radio-udp[{listen}]", daemon=True)
        host, port = parse_host_port(listen)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        # No SO_REUSEADDR: a second process must not be able to bind the port and take the
        # readings (for UDP it would share the port, and the newest socket gets them).
        self.sock.bind((host, port))
        self.sock.settimeout(0.1)
        self.address = self.sock.getsockname()
        self._on_datagram = on_datagram
        self._halt = threading.Event()
        self.received = 0

    def stop(self) -> None:
        self._halt.set()

    def run(self) -> None:
        while not self._halt.is_set():
            try:
                # One byte more than allowed, so that oversized datagrams are seen as such.
                data = self.sock.recv(MAX_DATAGRAM_BYTES + 1)
            except TimeoutError:
                continue
            except OSError as e:
                if self._halt.is_set():
                    break
                log.warning("radio socket error: %s", e)
                time.sleep(0.05)
                continue
            self.received += 1
            try:
                self._on_datagram(data, time.time())
            except Exception:
                log.exception("radio datagram handler failed")
        self.sock.close()
