"""Shared helpers: an in-process bridge on free loopback ports and a bounded pymavlink client."""

from __future__ import annotations

import os
import socket
import time
from dataclasses import replace

import pytest

os.environ["MAVLINK20"] = "1"

from pymavlink import mavutil  # noqa: E402

from sim_bridge.autopilot import STREAM_INTERVALS_S, AutopilotConfig  # noqa: E402
from sim_bridge.bridge import Bridge, BridgeConfig, RadioConfig  # noqa: E402
from sim_bridge.clock import ClockConfig  # noqa: E402
from sim_bridge.mav import mavlink  # noqa: E402

SPEEDUP = 20.0


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    """A port that was free a moment ago on 127.0.0.1 (for subprocesses that need a number)."""
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Client:
    """A pymavlink GCS on the bridge, every wait bounded in wall time."""

    def __init__(self, url: str, source_system: int = 255, source_component: int = 190):
        self.conn = mavutil.mavlink_connection(url, source_system=source_system,
                                               source_component=source_component,
                                               autoreconnect=False)
        self.mav = self.conn.mav
        self.texts: list[str] = []
        self.conn.message_hooks.append(self._hook)

    def _hook(self, _conn, msg):
        if msg.get_type() == "STATUSTEXT":
            self.texts.append(msg.text)

    def wait(self, kind, pred=None, timeout_s: float = 5.0):
        """Next message of ``kind`` (a name or list) satisfying ``pred``, or None."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            m = self.conn.recv_match(type=kind, blocking=True, timeout=0.1)
            if m is not None and (pred is None or pred(m)):
                return m
        return None

    def collect(self, kinds, sim_duration_s: float, bridge: Bridge, timeout_s: float = 20.0):
        """All messages of ``kinds`` received while ``sim_duration_s`` of simulated time pass."""
        out = []
        end = bridge.now_s + sim_duration_s
        deadline = time.monotonic() + timeout_s
        while bridge.now_s < end and time.monotonic() < deadline:
            m = self.conn.recv_match(type=kinds, blocking=True, timeout=0.05)
            if m is not None:
                out.append(m)
        return out

    def command(self, cmd: int, *params, target=(1, 1), timeout_s: float = 5.0):
        p = list(params) + [0.0] * (7 - len(params))
        self.mav.command_long_send(target[0], target[1], cmd, 0, *p)
        return self.wait("COMMAND_ACK", lambda m: m.command == cmd, timeout_s)

    def ask_for_streams(self, intervals_s: dict[str, float] = STREAM_INTERVALS_S,
                        tries: int = 8) -> None:
        """Ask for each message as a ground station does (an ArduPilot link is silent until
        asked): all at once, again while acknowledgements are missing (a lossy link)."""
        cmd = mavlink.MAV_CMD_SET_MESSAGE_INTERVAL
        for _ in range(tries):
            for name, interval_s in intervals_s.items():
                msg_id = getattr(mavlink, f"MAVLINK_MSG_ID_{name}")
                self.mav.command_long_send(1, 1, cmd, 0, msg_id, int(interval_s * 1e6),
                                           0, 0, 0, 0, 0)  # fmt: skip
            acks = 0
            while acks < len(intervals_s) and self.wait(
                "COMMAND_ACK", lambda m: m.command == cmd, timeout_s=1.0
            ):
                acks += 1
            if acks == len(intervals_s):
                return

    def close(self):
        self.conn.close()


def wait_sim(bridge: Bridge, t_s: float, timeout_s: float = 20.0) -> None:
    """Block until the bridge's simulated clock reaches ``t_s``."""
    deadline = time.monotonic() + timeout_s
    while bridge.now_s < t_s and time.monotonic() < deadline:
        time.sleep(0.005)
    assert bridge.now_s >= t_s, f"simulation stuck at {bridge.now_s:.2f} s"


@pytest.fixture
def radio_sink():
    """A UDP socket standing in for the service's radio input."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.settimeout(0.1)
    yield s
    s.close()


@pytest.fixture
def make_bridge(radio_sink):
    """Factory: a started in-process bridge on a free TCP port; stopped at teardown."""
    bridges = []

    def make(flavour: str = "ardupilot", speedup: float = SPEEDUP, **overrides) -> Bridge:
        cfg = BridgeConfig(
            autopilot=AutopilotConfig(flavour=flavour, ahrs_ready_s=0.5, gps_fix_s=1.0),
            clock=ClockConfig(speedup=speedup),
            listen=("tcp:127.0.0.1:0",),
            connect=(),
            radio=RadioConfig(udp_target=radio_sink.getsockname()),
            seed=1234,
        )
        cfg = replace(cfg, **overrides)
        b = Bridge(cfg).start()
        bridges.append(b)
        return b

    yield make
    for b in bridges:
        b.stop()


def tcp_url(bridge: Bridge) -> str:
    for kind, addr in bridge.hub.addresses():
        if kind == "tcp_listen":
            return f"tcp:{addr[0]}:{addr[1]}"
    raise AssertionError("bridge has no TCP listener")


@pytest.fixture
def client_of():
    clients = []

    def connect(bridge: Bridge, streams: bool = True, **kw) -> Client:
        """A client on the bridge's TCP port; ``streams``: it asks for the telemetry."""
        c = Client(tcp_url(bridge), **kw)
        clients.append(c)
        assert c.wait("HEARTBEAT", timeout_s=5.0) is not None, "no heartbeat from the bridge"
        if streams:
            c.ask_for_streams()
        return c

    yield connect
    for c in clients:
        c.close()


def kraken_bodies(url: str, count: int, period_s: float = 0.02, timeout_s: float = 30.0):
    """The first ``count`` non-empty bodies of an (emulated) KrakenSDR page, polled by the
    service's own poller; fails after ``timeout_s`` of wall time."""
    import threading

    from onboard.radio.kraken import KrakenHttpPoller

    bodies, enough = [], threading.Event()

    def on_body(body: bytes, _t: float) -> None:
        if body:  # the page is empty until the first frame
            bodies.append(body)
        if len(bodies) >= count:
            enough.set()

    poller = KrakenHttpPoller(url, on_body, period_s=period_s)
    poller.start()
    try:
        assert enough.wait(timeout_s), (poller.polls, poller.errors)
    finally:
        poller.stop()
        poller.join(5.0)
    return bodies

