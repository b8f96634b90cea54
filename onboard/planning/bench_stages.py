"""``onboard bench`` stages for the ergodic planner: one replan, map coefficients precomputed.

The planner is first flown for 20 steps over the example belief so that the replan sees a
realistic past trajectory and warm start; each timed call restores that state and replans once.
"""

from __future__ import annotations

import copy


class _Precomputed:
    """A map provider that hands back coefficients computed once (the replan alone is timed)."""

    name = "precomputed"

    def __init__(self, inner, belief):
        self.grid, self.sensor, self.metric, self.basis = (
            inner.grid,
            inner.sensor,
            inner.metric,
            inner.basis,
        )
        self._coef = inner.coefficients(belief)

    def map(self, belief):
        raise NotImplementedError("only coefficients are precomputed")

    def coefficients(self, belief):
        return self._coef


def planning_stages(config):
    """``plan.ergodic.r2`` (bearing, K = 5) and ``plan.ergodic.se2`` (FOV, K = 17)."""
    import numpy as np

    from onboard.examples import example_belief
    from onboard.mappers import ExactMapper, basis_for
    from onboard.planning import make_planner
    from onboard.sensors import Pose
    from onboard.simulate import simulate_search

    grid = config.grid_geometry

    def setup_for(modality):
        def setup():
            sensor = config.sensor_for(modality)
            basis = basis_for(grid, sensor, config.fourier.r2_order, config.fourier.se2_order)
            belief = example_belief(grid)
            maps = _Precomputed(ExactMapper(grid, sensor, "mutual", basis), belief)
            planner = make_planner("ergodic", grid, sensor, maps)
            start = Pose(0.3 * grid.size_m, 0.4 * grid.size_m, 45.0)
            target = (0.6 * grid.size_m, 0.7 * grid.size_m)
            res = simulate_search(
                grid,
                sensor,
                planner,
                target,
                start,
                20,
                np.random.default_rng(3),
                replan_every=planner.replan_every,
            )
            return planner, belief, res.poses[-1]

        return setup

    def replan(inputs):
        planner, belief, pose = inputs
        p = copy.copy(planner)
        p._past = list(planner._past)
        return p.plan(belief, pose)

    return {
        "plan.ergodic.r2": (setup_for("bearing"), replan),
        "plan.ergodic.se2": (setup_for("fov"), replan),
    }
