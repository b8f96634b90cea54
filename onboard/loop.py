"""The one loop that drives a pipeline, whether it flies or replays.

A source is an iterable of timestamped events: ``("mav", message, local_s)`` (a MAVLink
message), ``("udp", datagram, local_s)`` (a radio datagram), ``("radio", (index, bytes),
local_s)`` (what front end ``radio.inputs[index]`` received) and ``("tick", None, local_s)``
(periodic work). The live service's source (``LiveEvents``) reads what its link and radio
threads queued and ticks between bounded batches; a log's source is the tlog read through
the same connection factory as a live link, with a tick after every message. The pipeline sees
the same calls either way.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path

from onboard.mavlink.link import open_connection

Event = tuple[str, object, float]

# Between two ticks the live loop takes at most this many events of each lane, or this much
# time of work, whichever ends first: a reading costs milliseconds of belief update on a small
# computer, and the targets and safety checks must keep their rate.
MAX_EVENTS_PER_TICK = 200
TICK_BUDGET_S = 0.03
IDLE_WAIT_S = 0.002
# A gap between two ticks this long is said in the log: the computer stalled the loop.
PAUSE_WARN_S = 1.0

log = logging.getLogger("onboard.service")


class LiveEvents:
    """The live service's event source: two bounded lanes, the vehicle's MAVLink messages and
    the radio's datagrams, and a tick after each batch (at least every ``IDLE_WAIT_S`` when idle).

    The vehicle's lane is drained first: a flood of readings queued ahead of a position must
    not make the position stale (it would disengage the vehicle) or hold back the safety
    checks. Readings wait for a pose after their own time anyway, so taking poses first loses
    none of them. A full lane drops the new event and counts it in ``dropped``.
    """

    def __init__(self, maxsize: int = 20000):
        self._lanes = {"mav": queue.Queue(maxsize=maxsize), "udp": queue.Queue(maxsize=maxsize)}
        self._ready = threading.Event()
        self._dropped_lock = threading.Lock()  # the link and radio threads both put
        self.dropped = 0
        self.max_tick_gap_ms = 0.0  # longest local time between two ticks
        self.pauses = 0  # ticks at least PAUSE_WARN_S after the one before

    def put(self, event: Event) -> None:
        try:
            self._lanes["mav" if event[0] == "mav" else "udp"].put_nowait(event)
        except queue.Full:
            with self._dropped_lock:
                self.dropped += 1
        self._ready.set()

    def qsize(self) -> int:
        return sum(q.qsize() for q in self._lanes.values())

    def events(self, stop: threading.Event, deadline: float | None = None) -> Iterator[Event]:
        last_tick = None
        while not stop.is_set() and (deadline is None or time.monotonic() < deadline):
            self._ready.clear()
            budget_end = time.monotonic() + TICK_BUDGET_S
            taken = 0
            for lane in self._lanes.values():  # the vehicle's first
                for _ in range(MAX_EVENTS_PER_TICK):
                    if time.monotonic() > budget_end:
                        break
                    try:
                        event = lane.get_nowait()
                    except queue.Empty:
                        break
                    taken += 1
                    yield event
            if not taken:
                self._ready.wait(IDLE_WAIT_S)
            t = time.time()
            if last_tick is not None:
                gap_s = t - last_tick
                self.max_tick_gap_ms = max(self.max_tick_gap_ms, gap_s * 1e3)
                if gap_s >= PAUSE_WARN_S:
                    self.pauses += 1
                    log.warning("the service's loop did not run for %.1f s (this computer "
                                "stalled); %d such pauses", gap_s, self.pauses)  # fmt: skip
            last_tick = t
            yield ("tick", None, t)


def drive(pipeline, events: Iterable[Event],
          after: Callable[[str, object, float], None] | None = None) -> None:
    """Feed every event to ``pipeline``; ``after(kind, payload, local_s)`` follows each."""
    for kind, payload, local_s in events:
        if kind == "mav":
            pipeline.on_mavlink(payload, local_s)
        elif kind == "udp":
            pipeline.on_datagram(payload, local_s)
        elif kind == "radio":
            pipeline.on_radio(*payload, local_s)
        else:
            pipeline.tick(local_s)
        if after is not None:
            after(kind, payload, local_s)


def tlog_events(paths: Iterable[str | Path], realtime: bool = False,
                max_sleep_s: float = 5.0) -> Iterator[Event]:
    """Every message of the logs in order, at its logged local time, each followed by a tick;
    ``realtime`` paces them by those times (gaps capped at ``max_sleep_s``)."""
    wall0 = None
    for path in paths:
        if not Path(path).is_file():
            raise FileNotFoundError(f"no such log: {path}")
        conn = open_connection(str(path))
        try:
            while (msg := conn.recv_msg()) is not None:
                t = float(getattr(msg, "_timestamp", 0.0) or 0.0)
                if realtime:
                    if wall0 is None:
                        wall0 = (time.monotonic(), t)
                    ahead = t - (wall0[1] + (time.monotonic() - wall0[0]))
                    if ahead > 0:
                        time.sleep(min(ahead, max_sleep_s))
                    if ahead > max_sleep_s:
                        wall0 = (time.monotonic(), t)
                yield ("mav", msg, t)
                yield ("tick", None, t)
        finally:
            conn.close()
