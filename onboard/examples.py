"""A built-in belief, so that ``onboard map`` has something to show on a fresh install."""

from __future__ import annotations

import numpy as np

from onboard.belief import HistogramFilter
from onboard.geometry import Grid
from onboard.sensors import BearingSensor, Pose

EXAMPLE_TARGET_NE_M = (140.0, 60.0)


def example_belief(grid: Grid, seed: int = 7) -> np.ndarray:
    """The belief after six bearing readings from the south-west corner of the field.

    Deterministic: the readings are drawn from a fixed seed, so the example is the same on
    every machine.
    """
    rng = np.random.default_rng(seed)
    sensor = BearingSensor()
    f = HistogramFilter(grid, sensor)
    s = grid.size_m
    target = (EXAMPLE_TARGET_NE_M[0] * s / 200.0, EXAMPLE_TARGET_NE_M[1] * s / 200.0)
    for k in range(6):
        pose = Pose(0.1 * s + 0.05 * s * k, 0.1 * s + 0.02 * s * k)
        f.update(sensor.sample(pose, target, rng), pose)
    return f.belief
