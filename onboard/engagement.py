"""Authority: when the service may command the vehicle (docs/conventions.md §8).

States:

- ``waiting``: no fresh heartbeat or position from the autopilot yet.
- ``ready``: the vehicle is known; the service is not commanding.
- ``engaged``: armed, airborne, in the guided mode (ArduPilot GUIDED, PX4 OFFBOARD), fresh
  position, fresh and healthy estimator and GPS reports: targets stream.
- ``disengaged``: something broke engagement (mode change, disarm, stale position, bad or
  missing estimator report, lost heartbeat). Latched: the service engages again only after the
  operator selects the guided mode anew (the vehicle is seen out of guided, then in it).

The machine is a pure function of the observed conditions, so that replaying a log goes
through the same transitions.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum


class State(str, Enum):
    WAITING = "waiting"
    READY = "ready"
    ENGAGED = "engaged"
    DISENGAGED = "disengaged"


@dataclass(frozen=True)
class Conditions:
    """What the engagement decision looks at, evaluated on the vehicle's clock."""

    vehicle_known: bool
    armed: bool
    airborne: bool
    guided: bool
    position_fresh: bool
    # Why navigation cannot be trusted ("no EKF_STATUS_REPORT", "bad estimator", ...); empty
    # when the estimator and GPS reports are fresh and good.
    health: tuple[str, ...] = ()
    # The vehicle's own state is believable (not far outside the search area, say).
    plausible: bool = True
    planner_ok: bool = True  # the planner is not failing plan after plan
    paused: bool = False  # the operator paused the search (a command to the service)

    def blockers(self) -> list[str]:
        out = []
        if not self.armed:
            out.append("disarmed")
        if not self.airborne:
            out.append("not airborne")
        if not self.guided:
            out.append("not in guided mode")
        if not self.position_fresh:
            out.append("stale position")
        out.extend(self.health)
        if not self.plausible:
            out.append("vehicle far outside the field")
        if not self.planner_ok:
            out.append("planner failing")
        if self.paused:
            out.append("paused by the operator")
        return out


@dataclass(frozen=True)
class Transition:
    old: State
    new: State
    reason: str


class Engagement:
    def __init__(self, state: State = State.WAITING, latch_cleared: bool = False):
        self.state = state
        # In ``disengaged``: has the vehicle been seen outside guided since the latch?
        self.latch_cleared = latch_cleared

    @property
    def commanding(self) -> bool:
        return self.state == State.ENGAGED

    def _go(self, new: State, reason: str) -> Transition:
        t = Transition(self.state, new, reason)
        self.state = new
        if new == State.DISENGAGED:
            self.latch_cleared = False
        return t

    def update(self, c: Conditions) -> Transition | None:
        """Advance on fresh conditions; returns the transition taken, if any."""
        ok = not c.blockers()
        if self.state == State.WAITING:
            if c.vehicle_known and c.position_fresh:
                return self._go(State.READY, "vehicle and position received")
            return None
        if self.state == State.READY:
            if not c.vehicle_known:
                return self._go(State.WAITING, "lost the vehicle")
            if ok:
                return self._go(State.ENGAGED, "guided mode selected, armed, airborne, healthy")
            return None
        if self.state == State.ENGAGED:
            if not c.vehicle_known:
                return self._go(State.DISENGAGED, "lost the vehicle's heartbeat")
            if not ok:
                return self._go(State.DISENGAGED, ", ".join(c.blockers()))
            return None
        # DISENGAGED: the latch clears when the vehicle is *seen* out of the guided mode; not
        # knowing its mode (no heartbeat yet, after a restart) is not seeing it.
        if c.vehicle_known and not c.guided:
            self.latch_cleared = True
        if self.latch_cleared and ok:
            return self._go(State.ENGAGED, "guided mode selected again")
        return None
