"""Front ends' clocks: Unix-epoch stamps mapped to the autopilot's boot time.

A reading is matched to the vehicle's pose in the autopilot's clock (``time_boot_ms``). A real
front end stamps its readings in Unix-epoch time of its own computer's clock instead, so the
service maps each stamp to boot time with one of two references (``radio.inputs[].clock``):

- ``companion``: the companion computer's clock (``time.time()``), which a front end on the same
  computer stamps with. The service sends TIMESYNC requests (``tc1 = 0``, ``ts1`` its clock in
  ns); the autopilot answers with ``tc1`` its boot time in ns and ``ts1`` echoed. A round trip
  that left at ``t0`` and came back at ``t1`` gives the pair ``((t0 + t1) / 2, tc1)`` with
  uncertainty ``(t1 - t0) / 2``. Until the autopilot has answered, the vehicle clock's own map
  of local time (``VehicleClock.boot_ms_at``: the newest ``time_boot_ms`` plus the local time since,
  at the measured rate) stands in; it is late by the link's delay.
- ``utc``: UTC as the autopilot knows it from its GPS, for a front end disciplined to GPS or
  NTP: SYSTEM_TIME pairs ``(time_unix_usec / 1000, time_boot_ms)``, sampled together on the
  autopilot (``time_unix_usec`` is 0 until it has GPS time: no pair).

Each reference is a straight line fitted by weighted least squares over its newest ``WINDOW``
pairs, ``boot = b + r (epoch - e)``: the offset and the drift (``r`` is 1 for a real autopilot
to within its crystal's ppm, the speed-up for a simulator). A pair more than ``JUMP_MS`` off the
line restarts the fit (the autopilot rebooted, or a clock was stepped). A stamp is mapped with
the line's standard error at that stamp (``sigma_ms``), which the service logs; a reference
with fewer than two pairs ``SPAN_MS`` apart, or whose newest pair is more than ``STALE_MS``
older than the stamp, maps nothing (``ClockError``).
"""

from __future__ import annotations

import logging
import math
from collections import deque
from dataclasses import dataclass

import numpy as np

log = logging.getLogger("onboard.service")

WINDOW = 128
JUMP_MS = 2000.0
SPAN_MS = 500.0
STALE_MS = 60_000.0
# Uncertainty floor of a pair, ms: SYSTEM_TIME's two stamps are taken in the same millisecond.
PAIR_FLOOR_MS = 1.0
# TIMESYNC requests in flight, at most (the oldest is forgotten).
INFLIGHT = 16


class ClockError(ValueError):
    """A stamp that cannot be mapped; ``reason`` is a stable counter label."""

    def __init__(self, reason: str, detail: str):
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


@dataclass(frozen=True)
class Mapping:
    """The fitted line and its fit: ``boot = boot_ref + rate (epoch - epoch_ref)``, ms."""

    epoch_ref_ms: float
    boot_ref_ms: float
    rate: float
    residual_ms: float  # weighted RMS of the pairs about the line
    pairs: int


class LinearClockFit:
    """Boot time from epoch time, fitted on ``(epoch_ms, boot_ms, uncertainty_ms)`` pairs."""

    def __init__(self, window: int = WINDOW):
        self._pairs: deque[tuple[float, float, float]] = deque(maxlen=window)
        self.mapping: Mapping | None = None
        self.restarts = 0
        self.added = 0

    def add(self, epoch_ms: float, boot_ms: float, uncertainty_ms: float) -> None:
        if not all(math.isfinite(v) for v in (epoch_ms, boot_ms, uncertainty_ms)):
            return
        if self._pairs and epoch_ms <= self._pairs[-1][0]:
            return  # not newer: a reordered or repeated pair
        if self.mapping is not None and abs(
                self.predict(epoch_ms) - boot_ms) > JUMP_MS + 5 * uncertainty_ms:
            self._pairs.clear()
            self.mapping = None
            self.restarts += 1
        self._pairs.append((epoch_ms, boot_ms, max(uncertainty_ms, PAIR_FLOOR_MS)))
        self.added += 1
        self._fit()

    def _fit(self) -> None:
        e, b, u = np.array(self._pairs).T
        if e[-1] - e[0] < SPAN_MS:
            self.mapping = None
            return
        w = 1.0 / u**2
        e0, b0 = np.average(e, weights=w), np.average(b, weights=w)
        de, db = e - e0, b - b0
        rate = float((w * de * db).sum() / (w * de * de).sum())
        resid = db - rate * de
        rms = float(math.sqrt((w * resid**2).sum() / w.sum()))
        self.mapping = Mapping(float(e0), float(b0), rate, rms, len(e))
        self._w, self._de = w, de

    def predict(self, epoch_ms: float) -> float:
        m = self.mapping
        return m.boot_ref_ms + m.rate * (epoch_ms - m.epoch_ref_ms)

    def sigma_ms(self, epoch_ms: float) -> float:
        """The standard error of the line at ``epoch_ms``: the pairs' scatter (at least their
        own uncertainty) through the offset's and the rate's uncertainty."""
        m = self.mapping
        w, de = self._w, self._de
        scale = max(m.residual_ms, 1.0 / math.sqrt(w.mean()))
        x = epoch_ms - m.epoch_ref_ms
        return float(scale * math.sqrt(1.0 / len(w) + x * x * w.mean() / (w * de * de).sum()))

    def to_boot_ms(self, epoch_ms: float) -> tuple[float, float]:
        """``(boot_ms, sigma_ms)`` of a stamp; raises ClockError."""
        if self.mapping is None:
            raise ClockError("unlocked", "fewer than two pairs to fit")
        if epoch_ms - self._pairs[-1][0] > STALE_MS:
            raise ClockError("stale", f"the newest pair is {epoch_ms - self._pairs[-1][0]:.0f} "
                             "ms older than the stamp")
        return self.predict(epoch_ms), self.sigma_ms(epoch_ms)

    def describe(self) -> dict:
        m = self.mapping
        if m is None:
            return {"locked": False, "pairs": len(self._pairs), "restarts": self.restarts}
        return {"locked": True, "pairs": m.pairs, "rate": m.rate,
                "residual_ms": m.residual_ms, "sigma_now_ms": self.sigma_ms(self._pairs[-1][0]),
                "restarts": self.restarts}


class EpochClocks:
    """The ``companion`` and ``utc`` references (module docstring), fed by the autopilot's
    SYSTEM_TIME and TIMESYNC messages; ``vehicle_clock`` stands in for ``companion`` until
    TIMESYNC is answered."""

    def __init__(self, vehicle_clock, timesync_period_s: float = 1.0):
        self.vehicle_clock = vehicle_clock
        self.utc = LinearClockFit()
        self.timesync = LinearClockFit()
        self.period_s = timesync_period_s
        self._inflight: deque[int] = deque(maxlen=INFLIGHT)
        self._next_request_s = -math.inf
        self._said: set[str] = set()

    # -- from the autopilot -------------------------------------------------------------------

    def system_time(self, msg) -> None:
        if msg.time_unix_usec > 0:
            self.utc.add(msg.time_unix_usec / 1000.0, float(msg.time_boot_ms), PAIR_FLOOR_MS)
            self._say_locked("utc", self.utc)

    def timesync_reply(self, msg, local_s: float) -> bool:
        """A TIMESYNC that answers one of ours (``ts1`` ours, ``tc1`` set); False otherwise."""
        if msg.tc1 == 0 or msg.ts1 not in self._inflight:
            return False
        self._inflight.remove(msg.ts1)
        sent_ms, back_ms = msg.ts1 / 1e6, local_s * 1000.0
        if not 0 <= back_ms - sent_ms < 10_000:
            return False
        self.timesync.add(0.5 * (sent_ms + back_ms), msg.tc1 / 1e6, 0.5 * (back_ms - sent_ms))
        self._say_locked("companion", self.timesync)
        return True

    def request_due(self, local_s: float) -> int | None:
        """The ``ts1`` (ns) of a TIMESYNC request to send now, or None."""
        if local_s < self._next_request_s:
            return None
        self._next_request_s = local_s + self.period_s
        ts1 = int(local_s * 1e9)
        self._inflight.append(ts1)
        return ts1

    def _say_locked(self, name: str, fit: LinearClockFit) -> None:
        if fit.mapping is not None and name not in self._said:
            self._said.add(name)
            m = fit.mapping
            log.info("radio clock %s locked: rate %.6f, residual %.2f ms over %d pairs", name,
                     m.rate, m.residual_ms, m.pairs)

    # -- for readings ---------------------------------------------------------------------------

    def to_boot_ms(self, epoch_ms: float, clock: str) -> tuple[float, float]:
        """``(boot_ms, sigma_ms)`` of an epoch stamp in the reference ``clock``; raises
        ClockError (reason ``<clock>_unlocked`` or ``<clock>_stale``)."""
        if clock == "utc":
            fit = self.utc
        elif clock == "companion":
            if self.timesync.mapping is None:
                boot = self.vehicle_clock.boot_ms_at(epoch_ms / 1000.0)
                if boot is None:
                    raise ClockError("companion_unlocked", "no vehicle time yet")
                return boot, math.nan
            fit = self.timesync
        else:
            raise ClockError("unknown", f"clock {clock!r}")
        try:
            return fit.to_boot_ms(epoch_ms)
        except ClockError as e:
            raise ClockError(f"{clock}_{e.reason}", str(e)) from None

    def describe(self) -> dict:
        return {"utc": self.utc.describe(), "companion_timesync": self.timesync.describe()}
