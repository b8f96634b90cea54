"""Planners: belief and vehicle pose in, a short sequence of waypoints with yaw out.

``make_planner(name, grid, sensor, mapper, **kw)`` builds one by name for the service and the
benchmark; ``DEFAULT_PLANNER`` names the best measured planner per modality
(``onboard evaluate-search``). Each planner carries ``replan_every``, the number of 1 s steps
between replans it was measured with.
"""

from onboard.planning.base import Planner, Waypoint
from onboard.planning.ergodic import ErgodicPlanner
from onboard.planning.greedy import GreedyPlanner, step_actions
from onboard.planning.lawnmower import LawnmowerPlanner

PLANNERS = {
    "ergodic": ErgodicPlanner,
    "greedy": GreedyPlanner,
    "lawnmower": LawnmowerPlanner,
}

# Best measured median time to a 10 m 90 % radius, `onboard evaluate-search --searches 50
# --seed 0` (150 s budget; reports/search/search.md): bearing ergodic 20 s with exact and 19.5 s
# with (D4-averaged) network maps, vs greedy 21 s and lawnmower 46.5 s; FOV ergodic 46 s with
# exact maps, 45 s with network maps, vs greedy 53 s and lawnmower 150 s (never). RSSI (exact
# maps only, --searches 20): ergodic 48.5 s, greedy 46.5 s at nine times the planning time,
# lawnmower 101.5 s (docs/belief.md, "Received strength").
DEFAULT_PLANNER = {"bearing": "ergodic", "fov": "ergodic", "rssi": "ergodic"}


def make_planner(name: str, grid, sensor, mapper=None, **kw) -> Planner:
    """A planner by name; ``mapper`` (a MapProvider) is required by the ergodic planner."""
    if name not in PLANNERS:
        raise ValueError(f"unknown planner {name!r}; expected one of {sorted(PLANNERS)}")
    if name == "ergodic":
        if mapper is None:
            raise ValueError("the ergodic planner needs a map provider")
        return ErgodicPlanner(grid, sensor, mapper, **kw)
    if name == "greedy":
        return GreedyPlanner(grid, sensor, **kw)
    return LawnmowerPlanner(grid, sensor, **kw)


__all__ = [
    "DEFAULT_PLANNER",
    "PLANNERS",
    "ErgodicPlanner",
    "GreedyPlanner",
    "LawnmowerPlanner",
    "Planner",
    "Waypoint",
    "make_planner",
    "step_actions",
]
