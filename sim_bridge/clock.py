"""Simulated time: fixed physics steps paced against the wall clock by a speed-up factor.

Simulated time is the count of physics steps times the step length, so everything stamped
with it (``time_boot_ms``, fault schedules, radio readings) agrees with the physics exactly.
The wall clock only decides *when* the next step runs. When the host cannot keep up, the
simulation slows down instead of skipping steps (the lag is re-based and counted).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

# Simulated UTC at simulated time zero (2026-01-01T00:00:00Z): the GPS time the simulated
# autopilot reports in SYSTEM_TIME once it has a fix, and the simulated front ends stamp with.
SIM_EPOCH_S = 1_767_225_600.0


def sim_utc_ms(t_s: float) -> float:
    """Simulated UTC, ms since the Unix epoch, at simulated time ``t_s`` (never reset: an
    autopilot's reboot restarts its boot clock, not the GPS's)."""
    return (SIM_EPOCH_S + t_s) * 1000.0


@dataclass(frozen=True)
class ClockConfig:
    """``speedup``: simulated seconds per wall second (> 0); ``step_s``: physics step, s."""

    speedup: float = 1.0
    step_s: float = 0.01
    max_lag_s: float = 0.5

    def __post_init__(self):
        if not (self.speedup > 0 and self.speedup < 1e4):
            raise ValueError(f"speedup must be in (0, 1e4), got {self.speedup!r}")
        if not (0 < self.step_s <= 0.1):
            raise ValueError(f"step_s must be in (0, 0.1] s, got {self.step_s!r}")


class SimClock:
    """Counts physics steps; ``now_s`` is simulated seconds since boot."""

    def __init__(self, config: ClockConfig, wall: Callable[[], float] = time.monotonic):
        self.config = config
        self._wall = wall
        self._wall0 = wall()
        self.steps = 0
        self.rebases = 0

    @property
    def now_s(self) -> float:
        return self.steps * self.config.step_s

    @property
    def time_boot_ms(self) -> int:
        return int(round(self.now_s * 1000.0)) % 2**32

    @property
    def time_boot_us(self) -> int:
        return int(round(self.now_s * 1e6))

    def wall_due_s(self) -> float:
        """Wall time (``wall()`` units) at which the next step is due."""
        return self._wall0 + (self.steps + 1) * self.config.step_s / self.config.speedup

    def steps_due(self) -> int:
        """Number of steps the simulation is behind the paced wall clock (>= 0).

        A lag beyond ``max_lag_s`` of simulated time is forgiven: the wall reference moves so
        that the simulation runs slower rather than jumping.
        """
        c = self.config
        target = (self._wall() - self._wall0) * c.speedup
        behind = target - self.now_s
        if behind > c.max_lag_s:
            self._wall0 += (behind - c.max_lag_s) / c.speedup
            self.rebases += 1
            behind = c.max_lag_s
        return max(0, int(behind / c.step_s))

    def advance(self) -> float:
        """One physics step; returns the new simulated time, s."""
        self.steps += 1
        return self.now_s

    def wall_s(self) -> float:
        return self._wall()
