"""Offline search simulator (no MAVLink): planner in the loop, sampled measurements, filter.

One step of ``dt_s`` seconds: the vehicle moves toward the current waypoint within its speed
and yaw-rate limits (and stays inside the field), measures from its true pose (with the sensor
model, or with ``measure`` when the world differs from the model), and the belief is updated.
The planner is called every ``replan_every`` steps (and whenever its waypoints run out);
waypoints are consumed one per step, so planners space them ``dt_s`` apart.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from onboard.belief import Estimate, HistogramFilter
from onboard.geometry import Grid, wrap_deg
from onboard.planning.base import Planner, Waypoint
from onboard.sensors import Pose, Sensor
from onboard.window import Window, WindowedFilter, Zoom


@dataclass(frozen=True)
class Kinematics:
    """Single-integrator vehicle limits for the offline simulation."""

    dt_s: float = 1.0
    speed_mps: float = 5.0
    yaw_rate_dps: float = 45.0


@dataclass
class SearchResult:
    """Poses, readings and estimates of each step, in the search area's frame; ``windows``: where
    the belief's grid lay at each step (the field itself unless it follows the belief)."""

    target_ne_m: tuple[float, float]
    poses: list[Pose] = field(default_factory=list)
    measurements: list = field(default_factory=list)
    estimates: list[Estimate] = field(default_factory=list)
    beliefs: list[np.ndarray] = field(default_factory=list)
    plan_ms: list[float] = field(default_factory=list)
    windows: list[Window] = field(default_factory=list)
    final_belief: np.ndarray | None = None  # the cells of the last window

    def errors_m(self) -> np.ndarray:
        t = self.target_ne_m
        return np.array(
            [math.hypot(e.mean_north_m - t[0], e.mean_east_m - t[1]) for e in self.estimates]
        )


class GaussMarkov:
    """A first-order Gauss-Markov process, one per axis (a GNSS receiver's slowly wandering
    error): each ``step(dt)`` is ``x <- a x + sigma sqrt(1 - a^2) w`` with
    ``a = exp(-dt / tau_s)`` and ``w`` standard normal, from ``x`` drawn from the stationary law
    N(0, sigma^2), so the spread stays ``sigma`` and the correlation over ``dt`` is ``a``."""

    def __init__(self, sigma: float, tau_s: float, rng: np.random.Generator, axes: int = 2):
        self.sigma, self.tau_s, self._rng = sigma, tau_s, rng
        self.value = rng.normal(0.0, sigma, axes)

    def step(self, dt_s: float) -> np.ndarray:
        a = math.exp(-dt_s / self.tau_s)
        self.value = a * self.value + self.sigma * math.sqrt(1.0 - a * a) * self._rng.normal(
            0.0, 1.0, self.value.shape)
        return self.value


def move_toward(pose: Pose, wp: Waypoint, grid: Grid | Window, kin: Kinematics) -> Pose:
    """One step toward a waypoint within the speed and yaw-rate limits, clipped to the field
    (a ``Grid``, from the origin) or to a ``Window`` of the search area."""
    dn, de = wp.north_m - pose.north_m, wp.east_m - pose.east_m
    dist = math.hypot(dn, de)
    reach = kin.speed_mps * kin.dt_s
    if dist > reach:
        dn, de = dn * reach / dist, de * reach / dist
    dyaw = float(wrap_deg(wp.yaw_deg - pose.yaw_deg))
    max_turn = kin.yaw_rate_dps * kin.dt_s
    dyaw = max(-max_turn, min(max_turn, dyaw))
    lo_n, lo_e = (grid.north_m, grid.east_m) if isinstance(grid, Window) else (0.0, 0.0)
    n = min(max(pose.north_m + dn, lo_n), lo_n + grid.size_m)
    e = min(max(pose.east_m + de, lo_e), lo_e + grid.size_m)
    return Pose(n, e, float(np.mod(pose.yaw_deg + dyaw, 360.0)))


def random_start(grid: Grid, rng: np.random.Generator) -> Pose:
    """Uniform position in the field and one of the grid's headings."""
    n, e = rng.uniform(0.0, grid.size_m, 2)
    return Pose(float(n), float(e), float(grid.headings_deg[rng.integers(grid.headings)]))


def simulate_search(
    grid: Grid,
    sensor: Sensor,
    planner: Planner,
    target_ne_m: tuple[float, float],
    start: Pose,
    steps: int,
    rng: np.random.Generator,
    *,
    kinematics: Kinematics = Kinematics(),
    replan_every: int = 1,
    filter_config=None,
    measure: Callable[[Pose, np.random.Generator], object] | None = None,
    record_beliefs: bool = False,
    on_step: Callable[[int, HistogramFilter, Pose], None] | None = None,
) -> SearchResult:
    """Fly ``steps`` measurement steps; ``on_step(k, filter, pose)`` sees each updated belief.

    ``filter_config``: a ``FilterConfig`` (default: the paper's field-only filter);
    ``measure(pose, rng)``: the reading the world gives (default: ``sensor.sample`` toward
    ``target_ne_m``).
    """
    belief = WindowedFilter(_filter(grid, sensor, filter_config), None)
    return _fly(belief, belief.window, lambda _: planner, True, sensor, target_ne_m, start, steps,
                rng, kinematics, replan_every, measure, record_beliefs, on_step)


def _filter(grid: Grid, sensor: Sensor, filter_config) -> HistogramFilter:
    if filter_config is None:
        return HistogramFilter(grid, sensor)
    return HistogramFilter.from_config(filter_config, grid, sensor)


def simulate_area_search(
    zoom: Zoom,
    grid_n: int,
    sensor: Sensor,
    planner_for: Callable[[Grid], Planner],
    target_ne_m: tuple[float, float],
    start: Pose,
    steps: int,
    rng: np.random.Generator,
    *,
    kinematics: Kinematics = Kinematics(),
    replan_every: int = 1,
    filter_config=None,
    measure: Callable[[Pose, np.random.Generator], object] | None = None,
    headings: int = 36,
    follow: bool = True,
) -> SearchResult:
    """``simulate_search`` over ``zoom.area`` with a grid of ``grid_n`` cells that follows the
    belief (``WindowedFilter``). ``planner_for(grid)`` gives the planner of a window's grid
    (the caller caches them by side); it plans in the window's frame, the vehicle flies in the
    area's, clipped to the area (the geofence), and replans at once when the window moves.
    ``follow=False``: the planner keeps the area's grid and frame (a lawnmower over the area)
    while the belief still follows."""
    grid = Grid(size_m=zoom.area.size_m, n=grid_n, headings=headings)
    belief = WindowedFilter(_filter(grid, sensor, filter_config), zoom)
    return _fly(belief, zoom.area, planner_for, follow, sensor, target_ne_m, start, steps, rng,
                kinematics, replan_every, measure, False, None)


def _fly(belief: WindowedFilter, area: Window, planner_for, follow: bool, sensor: Sensor,
         target_ne_m, start: Pose, steps: int, rng, kinematics: Kinematics, replan_every: int,
         measure, record_beliefs: bool, on_step) -> SearchResult:
    """The loop of both simulations: plan (in the window's frame, or the area's when not
    ``follow``), move within the area, measure, update."""
    area_grid = belief.grid
    result = SearchResult(target_ne_m=(float(target_ne_m[0]), float(target_ne_m[1])))
    pose, queue, since_plan = start, [], replan_every
    for k in range(steps):
        window = belief.window if follow else area
        if since_plan >= replan_every or not queue:
            t0 = time.perf_counter()
            planner = planner_for(belief.grid if follow else area_grid)
            planned = planner.plan(belief.open_belief(), window.to_grid(pose))
            result.plan_ms.append((time.perf_counter() - t0) * 1e3)
            queue = [window.moved_from_grid(w) for w in planned]
            since_plan = 0
        pose = move_toward(pose, queue.pop(0), area, kinematics)
        since_plan += 1
        z = sensor.sample(pose, result.target_ne_m, rng) if measure is None else measure(pose, rng)
        if belief.update(z, pose) and follow:
            queue = []  # a new window: new maps, plan again
        result.poses.append(pose)
        result.measurements.append(z)
        result.estimates.append(belief.estimate())
        result.windows.append(belief.window)
        if record_beliefs:
            result.beliefs.append(belief.belief)
        if on_step is not None:
            on_step(k, belief.filter, pose)
    result.final_belief = belief.belief
    return result
