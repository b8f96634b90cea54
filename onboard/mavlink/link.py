"""One thread owns one pymavlink connection: it receives, sends, and heartbeats.

pymavlink has no locks, so nothing else touches the connection: other threads hand messages to
``send`` (a queue), and received messages go out through the ``on_message`` callback.
Exceptions in the callback are logged and counted, never allowed to kill the link.

A queued message may carry a deadline and a validity check: a TCP link that reconnects holds
its thread for seconds, and a position target sent after that would steer by a state that has
ended. Such a message is dropped (counted per tag) instead, and only what was actually written
reaches the tlog.

Receiving is bounded. One pass parses at most ``MAX_MESSAGES_PER_PASS`` messages before the
thread sends again, so a flood of input cannot hold back the targets and the heartbeat. What
does not parse (line noise, and with signing every unsigned or badly signed frame) is counted
here, ``bad_data`` and ``bad_signature``, and not handed on: over TCP, 100 kB of noise parses into
about 6,000 such pieces, which would otherwise crowd genuine messages out of the receiver's
queue.
"""

from __future__ import annotations

import ipaddress
import logging
import queue
import socket
import threading
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path

from pymavlink import mavutil

from onboard.mavlink import signing
from onboard.mavlink.codec import is_bad_signature, mavlink

log = logging.getLogger("onboard.mavlink")

# Messages parsed in one receive pass before the outbox and the heartbeat get their turn.
MAX_MESSAGES_PER_PASS = 200
# How long a pass waits for input when nothing is buffered (s): the outbox's latency.
IDLE_WAIT_S = 0.01


def open_connection(spec: str, source_system: int = 255, source_component: int = 0):
    """The project's one MAVLink connection factory: ``mavutil.mavlink_connection`` (live links
    and .tlog files behind the same receive call) with the pitfalls handled.

    A path that does not exist would silently fall through to a serial open; it is refused.
    A live link reconnects by itself; both parse robustly (garbage is skipped as BAD_DATA,
    never raised).
    """
    kinds = ("tcp:", "tcpin:", "udp:", "udpin:", "udpout:", "udpbcast:", "serial:")
    live = spec.startswith(kinds) or spec.startswith("/dev/")
    if not live and not Path(spec).exists():
        raise ValueError(f"mavlink connection {spec!r}: not a known scheme and no such file "
                         "or device")  # fmt: skip
    if not live and Path(spec).is_file():
        return mavutil.mavlink_connection(spec, dialect="ardupilotmega", robust_parsing=True)
    conn = mavutil.mavlink_connection(
        spec,
        source_system=source_system,
        source_component=source_component,
        autoreconnect=True,
        dialect="ardupilotmega",
    )
    if spec.startswith("udpout:") and is_loopback(spec.split(":")[1]):
        # Unbound, the first datagram would bind the socket on every interface, and anyone
        # could send to it: to a loopback peer it listens on loopback only.
        conn.port.bind(("127.0.0.1", 0))
    return conn


def is_loopback(host: str) -> bool:
    """Whether ``host`` (a name or an address) is this machine's loopback."""
    try:
        return ipaddress.ip_address(socket.gethostbyname(host)).is_loopback
    except (OSError, ValueError):
        return False


class MavlinkLink(threading.Thread):
    """The owner thread of one connection."""

    def __init__(
        self,
        spec: str,
        on_message: Callable[[object, float], None],
        source_system: int = 1,
        source_component: int = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER,
        heartbeat_hz: float = 1.0,
        setup: Callable[[object], None] | None = None,
    ):
        super().__init__(name=f"mavlink[{spec}]", daemon=True)
        self.spec = spec
        self._on_message = on_message
        self._outbox: queue.Queue = queue.Queue(maxsize=1000)
        self._halt = threading.Event()
        self._heartbeat_period = 1.0 / heartbeat_hz if heartbeat_hz > 0 else None
        self.source_system = source_system
        self.source_component = source_component
        self.conn = open_connection(spec, source_system, source_component)
        if setup is not None:
            setup(self.conn)
        self.received = 0
        self.sent = 0
        self.callback_errors = 0
        self.send_errors = 0
        self.dropped = 0
        self.written: Counter[str] = Counter()  # tag -> messages written
        self.expired: Counter[str] = Counter()  # tag -> dropped for age or an ended state
        self.full_passes = 0  # receive passes that stopped at MAX_MESSAGES_PER_PASS
        self.bad_data = 0  # BAD_DATA pieces: noise, broken frames
        self.bad_signature = 0  # BAD_DATA for a missing, wrong or replayed signature
        self.tlog = None  # a TlogWriter: every sent packet is logged after it went out

    @property
    def mav(self):
        """The encoder (``mav.*_encode``); encoding is safe from any thread, sending is not."""
        return self.conn.mav

    def send(
        self,
        msg,
        expires_s: float | None = None,
        still_valid: Callable[[], bool] | None = None,
        tag: str = "other",
    ) -> bool:
        """Queue a message for the owner thread; False (and counted) when the queue is full.

        ``expires_s``: local time (``time.time()``) after which it is not sent;
        ``still_valid``: asked just before writing, False drops it.
        """
        try:
            self._outbox.put_nowait((msg, expires_s, still_valid, tag))
            return True
        except queue.Full:
            self.dropped += 1
            return False

    def stop(self) -> None:
        self._halt.set()

    def _heartbeat(self) -> None:
        self._write(self.conn.mav.heartbeat_encode(
            mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
            mavlink.MAV_STATE_ACTIVE,
        ))  # fmt: skip

    def _write(self, msg) -> None:
        signing.keep_up(self.conn.mav, time.time())
        self.conn.mav.send(msg)
        self.sent += 1
        if self.tlog is not None:
            self.tlog.write(msg.get_msgbuf(), time.time())

    def _receive_pass(self) -> None:
        """Hand on what has arrived, at most ``MAX_MESSAGES_PER_PASS`` messages; wait up to
        ``IDLE_WAIT_S`` for input only when there was none."""
        for _ in range(MAX_MESSAGES_PER_PASS):
            msg = self.conn.recv_msg()
            if msg is None:
                break
            if msg.get_type() == "BAD_DATA":
                if is_bad_signature(msg):
                    self.bad_signature += 1
                else:
                    self.bad_data += 1
                continue
            self.received += 1
            try:
                self._on_message(msg, time.time())
            except Exception:
                self.callback_errors += 1
                log.exception("message handler failed on %s", msg.get_type())
        else:
            self.full_passes += 1
            return
        self.conn.select(IDLE_WAIT_S)

    def run(self) -> None:
        next_heartbeat = time.monotonic()
        while not self._halt.is_set():
            try:
                if self._heartbeat_period and time.monotonic() >= next_heartbeat:
                    self._heartbeat()
                    # After a stall, one heartbeat, not a burst to catch up.
                    next_heartbeat = max(next_heartbeat + self._heartbeat_period,
                                         time.monotonic())  # fmt: skip
                while True:
                    try:
                        msg, expires_s, still_valid, tag = self._outbox.get_nowait()
                    except queue.Empty:
                        break
                    if (expires_s is not None and time.time() > expires_s) or (
                        still_valid is not None and not still_valid()
                    ):
                        self.expired[tag] += 1
                        continue
                    try:
                        self._write(msg)
                        self.written[tag] += 1
                    except Exception as e:  # a closed socket; autoreconnect will retry
                        self.send_errors += 1
                        log.debug("send failed on %s: %s", self.spec, e)
                self._receive_pass()
            except Exception as e:  # socket errors: keep the thread alive, retry shortly
                log.warning("link %s: %s", self.spec, e)
                time.sleep(0.1)
        try:
            self.conn.close()
        except Exception:
            pass
