"""The newest plan: asked for every ``planner.replan_s`` of vehicle time from the newest belief,
inline or beside the loop (a Future), and read off at the time of each target."""

from __future__ import annotations

import dataclasses
import logging
import time
from collections import Counter, OrderedDict
from collections.abc import Callable

import numpy as np

from onboard.config import Config
from onboard.planning.base import Planner, Waypoint
from onboard.sensors import Pose
from onboard.window import WindowedFilter

log = logging.getLogger("onboard.service")

# How far ahead of "now" along the plan the streamed target sits (s): a carrot for the
# autopilot's position controller, one waypoint spacing.
TARGET_LEAD_S = 1.0
# Plans that failed in a row before the planner counts as failing (it disengages).
FAILING_AFTER = 3


def timed_plan(planner: Planner, belief: np.ndarray, pose: Pose) -> tuple[list[Waypoint], float]:
    """``planner.plan`` and its duration in ms."""
    t0 = time.perf_counter()
    plan = list(planner.plan(belief, pose))
    return plan, (time.perf_counter() - t0) * 1e3


def planner_on(config: Config, size_m: float) -> Planner:
    """The configured planner over the configured maps, on a grid of side ``size_m`` (a window
    of the field; docs/area.md). Network maps that cannot load give exact ones."""
    from onboard.mappers import mapper_for
    from onboard.planning import DEFAULT_PLANNER, make_planner

    cfg = dataclasses.replace(config, field=dataclasses.replace(config.field, size_m=size_m),
                              area=dataclasses.replace(config.area, follow=False))
    name = config.planner.name
    if name == "default":
        name = DEFAULT_PLANNER[config.sensor.modality]
    return make_planner(name, cfg.grid_geometry, cfg.sensor_for(), mapper_for(cfg, fallback=True))


# Window planners kept at once (a FOV planner with its maps and bases holds about 30 MB); the
# least recently used goes first. A window side met again is built again (about 2 s for FOV,
# in the planning worker, while the last plan keeps flying).
PLANNERS_KEPT = 3


class PlannerCache:
    """``planner_on(config, side)`` for the sides a search meets, the ``PLANNERS_KEPT`` most
    recently used kept; ``first`` (optional) is the field's own planner."""

    def __init__(self, config: Config, first: Planner | None = None):
        self.config = config
        self._kept: OrderedDict[float, Planner] = OrderedDict()
        if first is not None:
            self._kept[config.field.size_m] = first

    def __call__(self, size_m: float) -> Planner:
        planner = self._kept.pop(size_m, None)
        if planner is None:
            planner = planner_on(self.config, size_m)
        self._kept[size_m] = planner
        while len(self._kept) > PLANNERS_KEPT:
            self._kept.popitem(last=False)
        return planner


class Plans:
    """``planner`` plans inline; ``submit(belief, pose, size_m)`` returns a Future of
    ``(waypoints, ms)`` from a worker instead (targets keep streaming and readings keep flowing
    while it thinks); with neither there is never a plan (a replay).

    Plans are made in the belief's window (its grid's frame and side; an inline planner for
    another side than the field's is built once by ``planner_on``) and kept in the field's
    frame."""

    def __init__(self, config: Config, planner: Planner | None,
                 submit: Callable[[np.ndarray, Pose, float], object] | None, rejects: Counter):
        self.config = config
        self.planner = planner
        self._planners = PlannerCache(config, planner) if planner is not None else None
        self.submit = submit
        self.rejects = rejects
        self.plan: list[Waypoint] = []
        self.plan_ms: int | None = None  # vehicle time the plan's clock starts at
        self.times_ms: list[float] = []
        self._future = None
        self._asked_ms = 0
        self._asked_window = None
        self.errors_in_a_row = 0

    @property
    def failing(self) -> bool:
        return self.errors_in_a_row >= FAILING_AFTER

    def reset(self) -> None:
        """A new engagement: no plan until one is made from now."""
        self.plan, self.plan_ms = [], None
        self.errors_in_a_row = 0

    def update(self, now: int, belief: WindowedFilter, pose: Pose) -> None:
        """Collect a finished plan; ask for the next one when due. The plan's clock starts
        when it was asked for."""
        if self.planner is None and self.submit is None:
            return
        if self._future is not None:
            if not self._future.done():
                return
            future, self._future = self._future, None
            try:
                plan, took_ms = future.result()
                self.plan = [self._asked_window.moved_from_grid(w) for w in plan]
                self.times_ms.append(took_ms)
                self.plan_ms = self._asked_ms
                self.errors_in_a_row = 0
            except Exception:
                self._failed()
        due = self.plan_ms is None or now - self.plan_ms >= self.config.planner.replan_s * 1000
        if not due or self._future is not None:
            return
        self._asked_ms, window = now, belief.window
        self._asked_window = window
        if self.submit is None:
            try:
                planner = self._planners(window.size_m)
                plan, took_ms = timed_plan(planner, belief.open_belief(), window.to_grid(pose))
            except Exception:
                self._failed()
                return
            self.plan = [window.moved_from_grid(w) for w in plan]
            self.times_ms.append(took_ms)
            self.plan_ms = now
            self.errors_in_a_row = 0
            return
        try:
            self._future = self.submit(belief.open_belief(), window.to_grid(pose), window.size_m)
        except Exception as e:  # a dead planning worker: keep flying the last plan
            self.rejects["planner.unavailable"] += 1
            if self.rejects["planner.unavailable"] == 1:
                log.error("planning unavailable (%s); holding the last plan", e)

    def _failed(self) -> None:
        self.rejects["planner.error"] += 1
        self.errors_in_a_row += 1
        if self.errors_in_a_row in (1, FAILING_AFTER):
            log.exception("planner failed (%d in a row); keeping the previous plan",
                          self.errors_in_a_row)  # fmt: skip

    def waypoint_at(self, now: int) -> Waypoint | None:
        """The plan's waypoint ``TARGET_LEAD_S`` ahead of vehicle time ``now``; None without
        a plan."""
        if not self.plan:
            return None
        elapsed_s = (now - self.plan_ms) / 1000.0
        return next((w for w in self.plan if w.t_s >= elapsed_s + TARGET_LEAD_S), self.plan[-1])

