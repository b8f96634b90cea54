"""The link thread's receiving is bounded: garbage is skipped at once, floods do not hold back
what it sends."""

from __future__ import annotations

import socket

import numpy as np

from onboard.mavlink import link as link_module
from onboard.mavlink.codec import mavlink
from onboard.mavlink.link import MavlinkLink
from tests.replay.flight import free_port, wait_until


def _link(on_message):
    rx = free_port()
    link = MavlinkLink(f"udpin:127.0.0.1:{rx}", heartbeat_hz=0, on_message=on_message)
    link.start()
    out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    out.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 22)
    out.connect(("127.0.0.1", rx))
    return link, out


def _close(link, out):
    link.stop()
    link.join(2)
    out.close()


def test_100_kb_of_garbage_delays_nothing_behind_it():
    """pymavlink's default parser skips line noise one byte per receive call, and the call
    then waits for the socket: 100 kB in two datagrams held back the messages behind it for
    minutes (3 of 10 heartbeats in 30 s)."""
    got = []
    link, out = _link(lambda m, t: got.append(m.get_type()))
    enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    try:
        noise = np.random.default_rng().integers(0, 256, size=100_000, dtype=np.uint8)
        # A frame the noise leaves half-read would swallow what follows it, as on any byte
        # stream: the last 300 bytes hold no frame start.
        tail = noise[-300:]
        tail[(tail == 0xFD) | (tail == 0xFE)] = 0
        out.send(noise[:60_000].tobytes())
        out.send(noise[60_000:].tobytes())
        for _ in range(10):
            out.send(enc.heartbeat_encode(2, 3, 0, 4, 4).pack(enc))
        assert wait_until(lambda: got.count("HEARTBEAT") == 10, 10.0), (
            got.count("HEARTBEAT"), link.bad_data)
        # Each run of noise is counted by the link, none handed on (noise that happens to
        # frame an unknown message id passes as UNKNOWN_*, which nothing reads).
        assert link.bad_data >= 100 and "BAD_DATA" not in got, link.bad_data
        assert all(k == "HEARTBEAT" or k.startswith("UNKNOWN_") for k in got), set(got)
    finally:
        _close(link, out)


def test_a_flood_of_input_does_not_hold_back_the_outbox():
    """A message queued while 5,000 are waiting to be parsed goes out after at most two
    receive passes, not after the flood."""
    seen = {"received_when_written": None}
    cap = link_module.MAX_MESSAGES_PER_PASS

    def on_message(m, t):
        if link.received == 1:
            link.send(link.mav.heartbeat_encode(18, 8, 0, 0, 4), tag="probe")
        if seen["received_when_written"] is None and link.written["probe"]:
            seen["received_when_written"] = link.received

    link, out = _link(on_message)
    enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    frames = [enc.heartbeat_encode(2, 3, 0, 4, 4).pack(enc) for _ in range(5000)]
    try:
        # 100 frames a datagram: the kernel's receive buffer holds the whole burst however
        # slowly the link drains it, and all 5,000 wait to be parsed.
        for k in range(0, len(frames), 100):
            out.send(b"".join(frames[k:k + 100]))
        assert wait_until(lambda: link.received >= 4 * cap, 20.0), link.received
        assert seen["received_when_written"] is not None
        assert seen["received_when_written"] <= 2 * cap + 1, seen
    finally:
        _close(link, out)
