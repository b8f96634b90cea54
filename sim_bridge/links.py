"""MAVLink links: TCP listeners (several clients each), UDP listeners, udpout and tcpout,
with MAVLink routing between them and the link faults applied per packet.

Link strings follow pymavlink/MAVProxy:

- ``tcp:HOST:PORT`` with ``--listen``: TCP server; every client is its own channel.
- ``udp:HOST:PORT`` / ``udpin:HOST:PORT`` with ``--listen``: bound UDP socket; every remote
  address that sends is a channel and receives all telemetry from then on.
- ``udpout:HOST:PORT`` (or ``udp:`` with ``--connect``): send to that address; replies come back.
- ``tcp:HOST:PORT`` / ``tcpout:HOST:PORT`` with ``--connect``: TCP client, reconnecting.

Routing follows the MAVLink routing rules that ArduPilot implements: a message from one
channel is forwarded to every other channel when it is broadcast, or to the channels where
its target system/component was seen; messages for the autopilot itself are not forwarded.
A port of 0 picks a free port (``LinkHub.addresses`` tells which).
"""

from __future__ import annotations

import errno
import heapq
import itertools
import select
import socket
import time
import types
from dataclasses import dataclass

from onboard.mavlink import signing
from onboard.mavlink.link import is_loopback
from sim_bridge.faults import LinkImpairment
from sim_bridge.mav import new_parser

Channel = tuple[int, object]
_MAX_TCP_BACKLOG_BYTES = 1 << 20


@dataclass(frozen=True)
class LinkSpec:
    """``kind`` in {tcp_listen, udp_listen, udp_out, tcp_out}; ``host``, ``port``."""

    kind: str
    host: str
    port: int

    @classmethod
    def parse(cls, text: str, listen: bool) -> LinkSpec:
        try:
            scheme, host, port_s = text.split(":")
            port = int(port_s)
        except ValueError:
            raise ValueError(f"link {text!r} must look like SCHEME:HOST:PORT") from None
        if not 0 <= port < 65536:
            raise ValueError(f"link {text!r}: port must be in [0, 65535]")
        scheme = scheme.lower()
        if listen:
            kinds = {"tcp": "tcp_listen", "tcpin": "tcp_listen", "udp": "udp_listen",
                     "udpin": "udp_listen"}
        else:
            kinds = {"udp": "udp_out", "udpout": "udp_out", "tcp": "tcp_out", "tcpout": "tcp_out"}
        if scheme not in kinds:
            raise ValueError(f"link {text!r}: scheme must be one of {sorted(kinds)} here")
        return cls(kinds[scheme], host, port)


class _Link:
    """One socket-level endpoint; channels are its peers."""

    def __init__(self, spec: LinkSpec):
        self.spec = spec

    def sockets(self) -> list[socket.socket]:
        raise NotImplementedError

    def read(self, sock: socket.socket) -> list[tuple[object, bytes]]:
        raise NotImplementedError

    def write(self, peer, data: bytes) -> None:
        raise NotImplementedError

    def peers(self) -> list:
        raise NotImplementedError

    def service(self) -> None:
        """Periodic housekeeping (reconnects, flushing)."""

    def address(self) -> tuple[str, int] | None:
        return None

    def close(self) -> None:
        for s in self.sockets():
            s.close()


class TcpListenLink(_Link):
    def __init__(self, spec: LinkSpec):
        super().__init__(spec)
        self._server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._server.bind((spec.host, spec.port))
        self._server.listen(8)
        self._server.setblocking(False)
        self._clients: dict[socket.socket, bytearray] = {}
        self.closed_peers: list = []

    def address(self):
        return self._server.getsockname()[:2]

    def sockets(self):
        return [self._server, *self._clients]

    def peers(self):
        return list(self._clients)

    def read(self, sock):
        if sock is self._server:
            try:
                conn, _ = self._server.accept()
            except OSError:
                return []
            conn.setblocking(False)
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._clients[conn] = bytearray()
            return []
        try:
            data = sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return []
        except OSError:
            data = b""
        if not data:
            self._drop(sock)
            return []
        return [(sock, data)]

    def _drop(self, sock):
        self._clients.pop(sock, None)
        self.closed_peers.append(sock)
        sock.close()

    def write(self, peer, data):
        buf = self._clients.get(peer)
        if buf is None:
            return
        if len(buf) > _MAX_TCP_BACKLOG_BYTES:
            return  # a stalled client loses packets, as a full serial buffer would
        buf += data
        self._flush(peer)

    def _flush(self, peer):
        buf = self._clients.get(peer)
        while buf:
            try:
                n = peer.send(buf)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                self._drop(peer)
                return
            del buf[:n]

    def service(self):
        for peer in list(self._clients):
            self._flush(peer)

    def close(self):
        for c in list(self._clients):
            c.close()
        self._clients.clear()
        self._server.close()


class UdpListenLink(_Link):
    def __init__(self, spec: LinkSpec):
        super().__init__(spec)
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.bind((spec.host, spec.port))
        self._sock.setblocking(False)
        self._peers: list = []

    def address(self):
        return self._sock.getsockname()[:2]

    def sockets(self):
        return [self._sock]

    def peers(self):
        return list(self._peers)

    def read(self, sock):
        out = []
        for _ in range(256):
            try:
                data, addr = sock.recvfrom(65536)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                break
            if addr not in self._peers:
                self._peers.append(addr)
            out.append((addr, data))
        return out

    def write(self, peer, data):
        try:
            self._sock.sendto(data, peer)
        except OSError:
            pass  # no listener or a full buffer: UDP loses it, as a radio would


def loopback_sender() -> socket.socket:
    """A UDP socket for sending to a loopback address, bound to 127.0.0.1 (unbound, its first
    datagram would bind it to every interface, and anyone could send to it)."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    return s


class UdpOutLink(_Link):
    def __init__(self, spec: LinkSpec):
        super().__init__(spec)
        self._sock = (loopback_sender() if is_loopback(spec.host)
                      else socket.socket(socket.AF_INET, socket.SOCK_DGRAM))  # fmt: skip
        self._sock.setblocking(False)
        self._target = (spec.host, spec.port)

    def address(self):
        return self._target

    def sockets(self):
        return [self._sock]

    def peers(self):
        return ["out"]

    def read(self, sock):
        out = []
        for _ in range(256):
            try:
                data, _addr = sock.recvfrom(65536)
            except OSError:
                break
            out.append(("out", data))
        return out

    def write(self, peer, data):
        try:
            self._sock.sendto(data, self._target)
        except OSError:
            pass  # ECONNREFUSED from an earlier datagram, or no route: the packet is lost


class TcpOutLink(_Link):
    RETRY_S = 1.0

    def __init__(self, spec: LinkSpec):
        super().__init__(spec)
        self._sock: socket.socket | None = None
        self._connected = False
        self._next_try = 0.0
        self._buf = bytearray()

    def address(self):
        return (self.spec.host, self.spec.port)

    def _try_connect(self):
        now = time.monotonic()
        if self._sock is not None or now < self._next_try:
            return
        self._next_try = now + self.RETRY_S
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.setblocking(False)
        err = s.connect_ex((self.spec.host, self.spec.port))
        if err not in (0, errno.EINPROGRESS, errno.EWOULDBLOCK):
            s.close()
            return
        self._sock = s
        self._connected = err == 0

    def service(self):
        self._try_connect()
        if self._sock is not None and not self._connected:
            _, w, _ = select.select([], [self._sock], [], 0)
            if w:
                if self._sock.getsockopt(socket.SOL_SOCKET, socket.SO_ERROR) == 0:
                    self._connected = True
                else:
                    self._reset()
        self._flush()

    def _reset(self):
        if self._sock is not None:
            self._sock.close()
        self._sock = None
        self._connected = False
        self._buf.clear()

    def sockets(self):
        return [self._sock] if self._sock is not None and self._connected else []

    def peers(self):
        return ["out"] if self._connected else []

    def read(self, sock):
        try:
            data = sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return []
        except OSError:
            data = b""
        if not data:
            self._reset()
            return []
        return [("out", data)]

    def write(self, peer, data):
        if self._connected and len(self._buf) < _MAX_TCP_BACKLOG_BYTES:
            self._buf += data
            self._flush()

    def _flush(self):
        while self._connected and self._buf:
            try:
                n = self._sock.send(self._buf)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                self._reset()
                return
            del self._buf[:n]

    def close(self):
        self._reset()


_KINDS = {"tcp_listen": TcpListenLink, "udp_listen": UdpListenLink, "udp_out": UdpOutLink,
          "tcp_out": TcpOutLink}


class LinkHub:
    """Owns every link: parsing, routing, and the fault schedule (in simulated time).

    ``self_ids``: (system, component) pairs that are this process (never forwarded to).
    """

    def __init__(self, specs: list[LinkSpec], impairment: LinkImpairment,
                 signing_key: bytes | None = None):
        self.links = [_KINDS[s.kind](s) for s in specs]
        self.impairment = impairment
        # MAVLink 2 signing: with a key, unsigned or badly signed input is dropped (counted).
        self.signing_key = signing_key
        self.rejected_unsigned = 0
        self._parsers: dict[Channel, object] = {}
        self._routes: dict[tuple[int, int], set[Channel]] = {}
        self._queue: list = []
        self._seq = itertools.count()
        self._last_due: dict[Channel, float] = {}
        self.received = 0
        self.sent = 0

    # -- addressing -----------------------------------------------------------------------------

    def addresses(self) -> list[tuple[str, tuple[str, int] | None]]:
        return [(link.spec.kind, link.address()) for link in self.links]

    def channels(self) -> list[Channel]:
        return [(i, p) for i, link in enumerate(self.links) for p in link.peers()]

    # -- sending --------------------------------------------------------------------------------

    def _enqueue(self, ch: Channel, data: bytes, now_s: float) -> None:
        delay = self.impairment.fate(now_s)
        if delay is None:
            return
        due = now_s + delay
        if self.links[ch[0]].spec.kind.startswith("tcp"):
            due = max(due, self._last_due.get(ch, 0.0))  # a stream keeps its order
            self._last_due[ch] = due
        if due <= now_s:
            self._write(ch, data)
        else:
            heapq.heappush(self._queue, (due, next(self._seq), "out", ch, data))

    def _write(self, ch: Channel, data: bytes) -> None:
        self.sent += 1
        self.links[ch[0]].write(ch[1], data)

    def send_to_link(self, link: int, data: bytes, now_s: float) -> None:
        """Send to every channel (peer) of one link."""
        for peer in self.links[link].peers():
            self._enqueue((link, peer), data, now_s)

    def send(self, data: bytes, now_s: float, to: Channel | None = None,
             exclude: Channel | None = None) -> None:
        """Send to one channel, or to all channels (but ``exclude``) when ``to`` is None."""
        targets = [to] if to is not None else [c for c in self.channels() if c != exclude]
        for ch in targets:
            self._enqueue(ch, data, now_s)

    # -- receiving ------------------------------------------------------------------------------

    def poll(self, timeout_s: float, now_s: float) -> None:
        """Wait up to ``timeout_s`` wall seconds for input; parsed messages enter the delay
        queue (incoming faults) and come out of ``due_incoming``."""
        socks = {}
        for i, link in enumerate(self.links):
            link.service()
            for s in link.sockets():
                socks[s] = i
        if not socks:
            time.sleep(max(0.0, timeout_s))
            return
        try:
            readable, _, _ = select.select(list(socks), [], [], max(0.0, timeout_s))
        except (OSError, ValueError):
            return
        for s in readable:
            i = socks[s]
            for peer, data in self.links[i].read(s):
                self._parse((i, peer), data, now_s)
        for i, link in enumerate(self.links):
            for peer in getattr(link, "closed_peers", []):
                self._forget((i, peer))
            if hasattr(link, "closed_peers"):
                link.closed_peers.clear()

    def _forget(self, ch: Channel) -> None:
        self._parsers.pop(ch, None)
        for chans in self._routes.values():
            chans.discard(ch)

    def _parse(self, ch: Channel, data: bytes, now_s: float) -> None:
        parser = self._parsers.get(ch)
        if parser is None:
            parser = self._parsers[ch] = new_parser()
            if self.signing_key is not None:
                parser.signing.secret_key = self.signing_key
                parser.signing.allow_unsigned_callback = lambda mav, msg_id: False
                # Signature first, state after: a forged frame cannot lock a stream out.
                parser.check_signature = types.MethodType(signing.check_signature, parser)
        try:
            msgs = parser.parse_buffer(data) or []
        except Exception:  # noqa: BLE001 - a malformed packet must never kill the link
            return
        for msg in msgs:
            if msg.get_type() == "BAD_DATA":
                if "signature" in str(getattr(msg, "reason", "")):
                    self.rejected_unsigned += 1
                continue
            delay = self.impairment.fate(now_s)
            if delay is None:
                continue
            heapq.heappush(self._queue, (now_s + delay, next(self._seq), "in", ch, msg))

    def due(self, now_s: float) -> list[tuple[object, Channel]]:
        """Deliver delayed outgoing packets and return incoming messages now due."""
        incoming = []
        while self._queue and self._queue[0][0] <= now_s:
            _, _, direction, ch, item = heapq.heappop(self._queue)
            if direction == "out":
                self._write(ch, item)
            else:
                self.received += 1
                src = (item.get_srcSystem(), item.get_srcComponent())
                self._routes.setdefault(src, set()).add(ch)
                incoming.append((item, ch))
        return incoming

    def forward(self, msg, origin: Channel, now_s: float, self_ids: set[tuple[int, int]]) -> None:
        """Route a received message to the other channels (MAVLink routing rules)."""
        ts = getattr(msg, "target_system", 0)
        tc = getattr(msg, "target_component", 0)
        if (ts, tc) in self_ids:
            return
        data = msg.get_msgbuf()
        if ts == 0:
            self.send(bytes(data), now_s, exclude=origin)
            return
        dests = set()
        for (s, c), chans in self._routes.items():
            if s == ts and (tc == 0 or c == tc):
                dests |= chans
        for ch in dests - {origin}:
            self._enqueue(ch, bytes(data), now_s)

    def inject_garbage(self, now_s: float) -> None:
        for _ in range(self.impairment.garbage.count_due(now_s)):
            self.inject(self.impairment.garbage_bytes())

    def inject(self, data: bytes) -> None:
        """Bytes from outside the vehicle, to every peer at once (no loss or delay)."""
        for ch in self.channels():
            self._write(ch, data)

    def close(self) -> None:
        for link in self.links:
            link.close()
