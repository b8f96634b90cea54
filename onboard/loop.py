"""The one loop that drives a pipeline, whether it flies or replays.

A source is an iterable of timestamped events: ``("mav", message, local_s)`` (a MAVLink
message), ``("udp", datagram, local_s)`` (a radio datagram) and ``("tick", None, local_s)``
(periodic work). The live service's source reads its link and radio threads' queue and ticks
whenever it is empty (at least every few milliseconds); a log's source is the tlog read through
the same connection factory as a live link, with a tick after every message. The pipeline sees
the same three calls either way.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path

from onboard.mavlink.link import open_connection

Event = tuple[str, object, float]


def drive(pipeline, events: Iterable[Event],
          after: Callable[[str, object, float], None] | None = None) -> None:
    """Feed every event to ``pipeline``; ``after(kind, payload, local_s)`` follows each."""
    for kind, payload, local_s in events:
        if kind == "mav":
            pipeline.on_mavlink(payload, local_s)
        elif kind == "udp":
            pipeline.on_datagram(payload, local_s)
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
