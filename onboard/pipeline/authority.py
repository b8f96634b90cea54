"""When the service may command: the engagement state machine fed from the vehicle's state, and
what the operator is told about it (transitions, why it does not engage, a lost heartbeat)."""

from __future__ import annotations

import logging
from collections.abc import Callable

from onboard.config import Config
from onboard.engagement import Conditions, Engagement, State, Transition
from onboard.mavlink.codec import mavlink
from onboard.pipeline.output import packed
from onboard.vehicle import VehicleTracker

log = logging.getLogger("onboard.service")

Say = Callable[[str, int], None]  # a STATUSTEXT to the ground station: text, severity


class Authority:
    """``engagement`` and the ``epoch`` that every transition bumps: a target made under an
    earlier epoch is not sent (``still_valid``)."""

    def __init__(self, config: Config, vehicle: VehicleTracker, say: Say,
                 planner_ok: Callable[[], bool] = lambda: True):
        self.config = config
        self.vehicle = vehicle
        self._say = say
        self._planner_ok = planner_ok
        self.engagement = Engagement()
        self.ever_engaged = False
        self.epoch = 0
        self._heartbeat_known = False
        self._blockers_said: tuple[str, ...] = ()
        self._last_reason = ""
        self._next_reminder_ms: int | None = None
        self.paused = False  # by the operator's command, until the start command

    def pause(self) -> None:
        """The operator pauses the search: the service stops commanding (disengages) and does
        not engage until ``start``."""
        self.paused = True

    def start(self) -> None:
        """The operator starts (or resumes) the search: the command is the operator's consent,
        so a disengaged service needs no re-selection of the guided mode to engage again."""
        self.paused = False
        if self.engagement.state == State.DISENGAGED:
            self.engagement.latch_cleared = True

    def conditions(self, local_s: float) -> Conditions:
        st = self.vehicle.status
        hb = st.heartbeat
        safety = self.config.safety
        known = hb is not None and self.vehicle.heartbeat_age_ms(local_s) <= (
            safety.heartbeat_timeout_s * 1000
        )
        return Conditions(
            vehicle_known=known,
            armed=bool(hb and hb.armed),
            airborne=self.vehicle.airborne,
            guided=bool(hb and hb.guided),
            position_fresh=self.vehicle.position_age_ms(local_s)
            <= safety.stale_position_s * 1000,
            health=self.vehicle.health_problems(local_s, safety.health_timeout_s * 1000),
            plausible=self._near_the_field(),
            planner_ok=self._planner_ok(),
            paused=self.paused,
        )

    def _near_the_field(self) -> bool:
        """Within a field's size (at least 1 km) of the field: anything farther is a glitch or
        a spoof to be flown out of by the pilot, not a place to steer the search from."""
        pose = self.vehicle.latest_pose()
        if pose is None:
            return True
        size = self.config.field.size_m
        slack = max(size, 1000.0)
        return -slack <= pose.north_m <= size + slack and -slack <= pose.east_m <= size + slack

    def update(self, local_s: float) -> Transition | None:
        """Advance on the conditions now; says what changed."""
        c = self.conditions(local_s)
        self._watch_heartbeat(c.vehicle_known)
        transition = self.engagement.update(c)
        if transition is not None:
            self.epoch += 1
            log.info("engagement %s -> %s: %s", transition.old.value, transition.new.value,
                     transition.reason)  # fmt: skip
            self._say(f"emitter search {transition.new.value}: {transition.reason}",
                      mavlink.MAV_SEVERITY_INFO)  # fmt: skip
            if transition.new == State.ENGAGED:
                self.ever_engaged = True
            self._last_reason = transition.reason
            self._next_reminder_ms = None
        self._explain_blockers(c)
        self._remind(local_s)
        return transition

    def _remind(self, local_s: float) -> None:
        """While disengaged, repeat it every ``rates.statustext_period_s`` of vehicle time: a
        STATUSTEXT lost on a link that was down when it was sent is sent again."""
        now = self.vehicle.clock.now_ms(local_s)
        if self.engagement.state != State.DISENGAGED or now is None:
            return
        period_ms = int(self.config.rates.statustext_period_s * 1000)
        if self._next_reminder_ms is None:
            self._next_reminder_ms = now + period_ms
        elif now >= self._next_reminder_ms:
            self._next_reminder_ms = now + period_ms
            self._say(f"emitter search disengaged ({self._last_reason}): select GUIDED again",
                      mavlink.MAV_SEVERITY_INFO)  # fmt: skip

    def still_valid(self) -> Callable[[], bool]:
        """True while the current engagement state lasts (asked from the link's thread)."""
        epoch = self.epoch
        return lambda: self.epoch == epoch

    def _watch_heartbeat(self, known: bool) -> None:
        """Say when the autopilot's heartbeat stops or returns, whatever the engagement state."""
        if known == self._heartbeat_known:
            return
        self._heartbeat_known = known
        if not known:
            log.warning("autopilot heartbeat lost (none for %.1f s)",
                        self.config.safety.heartbeat_timeout_s)  # fmt: skip
            self._say("emitter search: autopilot heartbeat lost", mavlink.MAV_SEVERITY_WARNING)
        else:
            log.info("autopilot heartbeat received (system %s)", self.vehicle.system_id)

    def _explain_blockers(self, c: Conditions) -> None:
        """While the pilot has selected the guided mode but the service does not engage, say
        why, once per change of reasons."""
        blockers = () if self.engagement.commanding or not c.guided else tuple(c.blockers())
        if blockers == self._blockers_said:
            return
        self._blockers_said = blockers
        if blockers:
            log.warning("guided mode selected, not engaging: %s", ", ".join(blockers))
            for text in packed("not engaging:", blockers):
                self._say(text, mavlink.MAV_SEVERITY_WARNING)
