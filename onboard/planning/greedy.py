"""Greedy one-step mutual-information controller (the paper's data-collection controller).

Actions (docs/conventions.md §6, Dressel's defaults): a step of ``step_m`` in one of 8
directions and, for the FOV sensor, a heading change of -20, 0 or +20 degrees; actions that
leave the field are not allowed. The controller picks the action whose next state has the
largest MI, computed exactly at that (off-grid) state.
"""

from __future__ import annotations

import numpy as np

from onboard.belief import field_cells
from onboard.geometry import Grid
from onboard.infomaps.pointwise import mutual_information_at
from onboard.planning.base import Waypoint
from onboard.sensors import Pose, Sensor

DIRECTIONS_DEG = tuple(range(0, 360, 45))
HEADING_CHANGES_DEG = (-20.0, 0.0, 20.0)


def step_actions(
    pose: Pose, grid: Grid, sensor: Sensor, step_m: float = 5.0
) -> list[Pose]:
    """Poses reachable in one step that stay inside the field."""
    turns = HEADING_CHANGES_DEG if sensor.modality == "fov" else (0.0,)
    out = []
    for d in DIRECTIONS_DEG:
        n = pose.north_m + step_m * np.cos(np.radians(d))
        e = pose.east_m + step_m * np.sin(np.radians(d))
        if not grid.contains(n, e):
            continue
        for turn in turns:
            out.append(Pose(float(n), float(e), float(np.mod(pose.yaw_deg + turn, 360.0))))
    return out


class GreedyPlanner:
    """One waypoint: the reachable next state of largest mutual information."""

    name = "greedy"
    replan_every = 1

    def __init__(self, grid: Grid, sensor: Sensor, step_m: float = 5.0, step_s: float = 1.0):
        self.grid = grid
        self.sensor = sensor
        self.step_m = step_m
        self.step_s = step_s

    def plan(self, belief: np.ndarray, pose: Pose) -> list[Waypoint]:
        candidates = step_actions(pose, self.grid, self.sensor, self.step_m)
        if not candidates:  # only if the step is larger than the field
            return [Waypoint(pose.north_m, pose.east_m, pose.yaw_deg, self.step_s)]
        mi = mutual_information_at(field_cells(belief), candidates, self.grid, self.sensor)
        best = candidates[int(np.argmax(mi))]
        return [Waypoint(best.north_m, best.east_m, best.yaw_deg, self.step_s)]
