"""Telemetry pacing: which message is due when, in simulated time.

One scheduler per link. Intervals start from the link's defaults (``Autopilot.link_intervals``)
and change through MAV_CMD_SET_MESSAGE_INTERVAL (microseconds; 0 restores the default, -1 stops
the message) or REQUEST_DATA_STREAM.
"""

from __future__ import annotations

import math


class TelemetryScheduler:
    """Due times per message name; intervals in simulated seconds (``inf`` = not streamed)."""

    def __init__(self, defaults_s: dict[str, float], t0_s: float = 0.0):
        self._defaults = dict(defaults_s)
        self.intervals_s: dict[str, float] = dict(defaults_s)
        self._next: dict[str, float] = {name: t0_s for name in defaults_s}

    def set_interval(self, name: str, interval_s: float | None, now_s: float) -> None:
        """``interval_s``: seconds; None restores the default; ``inf`` disables."""
        iv = self._defaults.get(name, math.inf) if interval_s is None else float(interval_s)
        self.intervals_s[name] = iv
        self._next[name] = now_s + iv if math.isfinite(iv) else math.inf

    def interval_s(self, name: str) -> float:
        return self.intervals_s.get(name, math.inf)

    def due(self, now_s: float) -> list[str]:
        """Names due at ``now_s``; each due message is rescheduled one interval later.

        Missed slots are skipped (a message is never sent twice to catch up).
        """
        out = []
        for name, t in self._next.items():
            if t <= now_s + 1e-9:
                out.append(name)
                iv = self.intervals_s[name]
                nxt = t + iv
                if nxt <= now_s:
                    nxt = now_s + iv
                self._next[name] = nxt
        return out
