"""Planners: belief and vehicle pose in, a short sequence of waypoints with yaw out."""

from onboard.planning.base import Planner, Waypoint
from onboard.planning.greedy import GreedyPlanner, step_actions

__all__ = ["GreedyPlanner", "Planner", "Waypoint", "step_actions"]
