"""Simple non-informative controllers for data diversity and the robustness evaluation.

Both implement the planner protocol (``plan(belief, pose) -> list[Waypoint]``) with the
action set of docs/conventions.md §6 (steps of ``step_m`` in 8 directions, FOV heading
changes of -20/0/+20 deg), and hold per-search state, so make one instance per search.
"""

from __future__ import annotations

import math

import numpy as np

from onboard.geometry import Grid
from onboard.planning.base import Waypoint
from onboard.planning.greedy import step_actions
from onboard.sensors import Pose, Sensor


class RandomWalk:
    """A persistent random walk: keep the last direction with probability ``persistence``."""

    name = "random"

    def __init__(
        self,
        grid: Grid,
        sensor: Sensor,
        rng: np.random.Generator,
        step_m: float = 5.0,
        step_s: float = 1.0,
        persistence: float = 0.7,
    ):
        self.grid, self.sensor, self.rng = grid, sensor, rng
        self.step_m, self.step_s, self.persistence = step_m, step_s, persistence
        self._last: int | None = None

    def plan(self, belief: np.ndarray, pose: Pose) -> list[Waypoint]:
        candidates = step_actions(pose, self.grid, self.sensor, self.step_m)
        if not candidates:
            return [Waypoint(pose.north_m, pose.east_m, pose.yaw_deg, self.step_s)]
        k = int(self.rng.integers(len(candidates)))
        if self._last is not None and self._last < len(candidates):
            if self.rng.random() < self.persistence:
                k = self._last
        self._last = k
        c = candidates[k]
        return [Waypoint(c.north_m, c.east_m, c.yaw_deg, self.step_s)]


class Lawnmower:
    """Boustrophedon lanes ``spacing_m`` apart along north (or east), flown at ``step_m`` a step.

    The pattern starts at the lane end nearest the start pose; the FOV nose points along the
    direction of travel (turning at most 20 degrees a step, as the action set allows).
    """

    name = "lawnmower"

    def __init__(
        self,
        grid: Grid,
        sensor: Sensor,
        spacing_m: float = 30.0,
        along_north: bool = True,
        step_m: float = 5.0,
        step_s: float = 1.0,
    ):
        if spacing_m <= 0:
            raise ValueError(f"lawnmower spacing_m must be positive, got {spacing_m!r}")
        self.grid, self.sensor = grid, sensor
        self.spacing_m, self.along_north = spacing_m, along_north
        self.step_m, self.step_s = step_m, step_s
        self._path: np.ndarray | None = None
        self._i = 0

    def _build(self, pose: Pose) -> np.ndarray:
        L = self.grid.size_m
        lanes = np.arange(self.spacing_m / 2, L, self.spacing_m)
        across0 = pose.east_m if self.along_north else pose.north_m
        along0 = pose.north_m if self.along_north else pose.east_m
        if abs(lanes[-1] - across0) < abs(lanes[0] - across0):
            lanes = lanes[::-1]
        ends = [(0.0, L) if along0 < L / 2 else (L, 0.0)]
        corners = []
        for k, c in enumerate(lanes):
            a, b = ends[0] if k % 2 == 0 else ends[0][::-1]
            corners += [(a, c), (b, c)]
        pts = [(along0, across0)] + corners
        out = []
        for (a0, c0), (a1, c1) in zip(pts[:-1], pts[1:], strict=True):
            d = math.hypot(a1 - a0, c1 - c0)
            k = max(1, int(math.ceil(d / self.step_m)))
            t = np.arange(1, k + 1) / k
            out.append(np.stack([a0 + t * (a1 - a0), c0 + t * (c1 - c0)], axis=1))
        path = np.concatenate(out)
        return path if self.along_north else path[:, ::-1]

    def plan(self, belief: np.ndarray, pose: Pose) -> list[Waypoint]:
        if self._path is None or self._i >= len(self._path):
            self._path, self._i = self._build(pose), 0
        n, e = self._path[self._i]
        self._i += 1
        yaw = pose.yaw_deg
        if self.sensor.modality == "fov" and math.hypot(n - pose.north_m, e - pose.east_m) > 1e-9:
            want = math.degrees(math.atan2(e - pose.east_m, n - pose.north_m))
            turn = float(np.clip((want - yaw + 180.0) % 360.0 - 180.0, -20.0, 20.0))
            yaw = float(np.mod(yaw + turn, 360.0))
        return [Waypoint(float(n), float(e), yaw, self.step_s)]


def lawnmower_for(grid: Grid, sensor: Sensor, rng: np.random.Generator):
    """A lawnmower with a random lane spacing (20-50 m) and orientation (training data)."""
    spacing = float(rng.uniform(20.0, 50.0))
    along_north = bool(rng.random() < 0.5)
    return Lawnmower(grid, sensor, spacing_m=spacing, along_north=along_north)


def onboard_lawnmower(grid: Grid, sensor: Sensor):
    """The service's own lawnmower planner if it is importable, else None."""
    try:
        from onboard.planning.lawnmower import LawnmowerPlanner
    except ImportError:
        return None
    try:
        return LawnmowerPlanner(grid, sensor)
    except TypeError:
        return None
