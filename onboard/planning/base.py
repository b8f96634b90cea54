"""The planner interface shared by every planner and by the simulators that fly them."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from onboard.sensors import Pose


@dataclass(frozen=True)
class Waypoint:
    """A target pose ``t_s`` seconds after the plan was made (metres, degrees, NED)."""

    north_m: float
    east_m: float
    yaw_deg: float
    t_s: float


class Planner(Protocol):
    """``plan`` returns waypoints in time order; ``t_s`` of the first is one step ahead.
    ``belief``: the field's cells (n, n), or an ``onboard.belief.OpenBelief`` with the outside
    and absent hypotheses beside them (the map providers use them; ``field_cells`` gives the
    cells of either)."""

    name: str

    def plan(self, belief: np.ndarray, pose: Pose) -> list[Waypoint]: ...
