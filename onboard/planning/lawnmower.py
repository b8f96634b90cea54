"""Lawnmower (boustrophedon) sweep: what a user would fly without this project.

Lanes run north-south, ``spacing_m`` apart, the outer ones ``spacing_m / 2`` from the edges.
The default, a quarter of the field (4 lanes, 50 m apart on a 200 m field), makes the sweep
4 lanes of 150 m plus 3 crossings of 50 m = 750 m on the default field, exactly the 150 s search
budget at 5 m/s: both
sensors measure bearings to any range, so the lanes only need to view the field from several
sides within the budget. The vehicle first flies straight to the lane end nearest its start,
then sweeps, then flies the sweep back in reverse, and so on. Waypoints are ``speed * step_s``
apart along the path with the yaw along track (the FOV sensor's forward antenna looks ahead).
"""

from __future__ import annotations

import math

import numpy as np

from onboard.geometry import Grid
from onboard.planning.base import Waypoint
from onboard.sensors import Pose


def sweep_corners(grid: Grid, spacing_m: float) -> np.ndarray:
    """Turning points (north, east) of the boustrophedon, starting at the south-west lane end."""
    if not 0.0 < spacing_m <= grid.size_m:
        raise ValueError(f"lawnmower spacing_m must be in (0, {grid.size_m}], got {spacing_m!r}")
    lanes = max(1, int(round(grid.size_m / spacing_m)))
    east = (np.arange(lanes) + 0.5) * grid.size_m / lanes
    lo, hi = 0.5 * grid.size_m / lanes, grid.size_m - 0.5 * grid.size_m / lanes
    pts = []
    for k, e in enumerate(east):
        ends = (lo, hi) if k % 2 == 0 else (hi, lo)
        pts.extend([(ends[0], e), (ends[1], e)])
    return np.array(pts)


def resample(polyline: np.ndarray, step_m: float) -> np.ndarray:
    """Points every ``step_m`` of arc length along a polyline (P, 2), excluding its start."""
    seg = np.diff(polyline, axis=0)
    length = np.hypot(seg[:, 0], seg[:, 1])
    cum = np.concatenate([[0.0], np.cumsum(length)])
    s = np.arange(step_m, cum[-1] + 1e-9, step_m)
    if s.size == 0 or s[-1] < cum[-1] - 1e-9:
        s = np.append(s, cum[-1])
    north = np.interp(s, cum, polyline[:, 0])
    east = np.interp(s, cum, polyline[:, 1])
    return np.column_stack([north, east])


class LawnmowerPlanner:
    """Boustrophedon sweep with the yaw along track; ignores the belief."""

    name = "lawnmower"
    replan_every = 10

    def __init__(
        self,
        grid: Grid,
        sensor=None,
        mapper=None,
        *,
        spacing_m: float | None = None,
        speed_mps: float = 5.0,
        step_s: float = 1.0,
        horizon: int = 20,
    ):
        self.grid = grid
        self.spacing_m = float(spacing_m) if spacing_m is not None else grid.size_m / 4.0
        self.step_m = float(speed_mps) * float(step_s)
        self.step_s = float(step_s)
        self.horizon = int(horizon)
        self.corners = sweep_corners(grid, self.spacing_m)
        self.reset()

    def reset(self) -> None:
        self._path: np.ndarray | None = None  # (M, 3): north, east, yaw_deg
        self._cursor = -1

    def _build(self, pose: Pose) -> None:
        corners = self.corners
        # Enter the sweep at whichever of its two ends is nearer, flying it forwards or backwards.
        start = np.array([pose.north_m, pose.east_m])
        if np.hypot(*(corners[-1] - start)) < np.hypot(*(corners[0] - start)):
            corners = corners[::-1]
        loop = np.vstack([corners, corners[::-1][1:]])  # there and back
        self._loop = resample(loop, self.step_m)
        self._path = (
            resample(np.vstack([start, corners[0]]), self.step_m)
            if np.hypot(*(corners[0] - start)) > 1e-9
            else np.empty((0, 2))
        )
        self._path = np.vstack([self._path, self._loop])
        self._cursor = -1
        self._planned = False

    def _extend(self, upto: int) -> None:
        while len(self._path) <= upto:
            self._path = np.vstack([self._path, self._loop[1:]])

    def _yaw_deg(self, i: int, pose: Pose) -> float:
        prev = self._path[i - 1] if i > 0 else np.array([pose.north_m, pose.east_m])
        d = self._path[i] - prev
        if math.hypot(d[0], d[1]) < 1e-9:
            return pose.yaw_deg
        return float(np.mod(math.degrees(math.atan2(d[1], d[0])), 360.0))

    def plan(self, belief: np.ndarray, pose: Pose) -> list[Waypoint]:
        if self._path is None:
            self._build(pose)
        # Waypoints flown since the last plan: the nearest path point a little ahead of the cursor.
        lo = max(self._cursor, 0)
        self._extend(lo + self.horizon + 1)
        window = self._path[lo : lo + self.horizon + 1]
        d = np.hypot(window[:, 0] - pose.north_m, window[:, 1] - pose.east_m)
        if self._planned and d.min() <= 0.5 * self.step_m:
            self._cursor = lo + int(np.argmin(d))
        self._planned = True
        first = self._cursor + 1
        self._extend(first + self.horizon)
        return [
            Waypoint(
                float(self._path[i, 0]),
                float(self._path[i, 1]),
                self._yaw_deg(i, pose),
                (i - first + 1) * self.step_s,
            )
            for i in range(first, first + self.horizon)
        ]
