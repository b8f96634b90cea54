"""Histogram (grid) Bayes filter over emitter positions, in log space (docs/conventions.md §3).

``b(t) <- b(t) P(z | x, t)``, normalised. The belief is kept as log-probabilities so that no cell
underflows to zero; each update's likelihood is additionally floored at ``floor`` times its
largest value, so one wild reading (a reflection, a glitch) cannot lock a cell at zero. With the
default floor of 1e-6 a bearing reading only starts to be treated as an outlier beyond 5.3 sigma;
FOV likelihoods (ratio 9 at most) are never floored.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from onboard.geometry import Grid
from onboard.sensors import Pose, Sensor


@dataclass(frozen=True)
class Estimate:
    """Summary of a belief. Metres in the local NED frame; entropy in nats."""

    mean_north_m: float
    mean_east_m: float
    map_cell: tuple[int, int]
    map_north_m: float
    map_east_m: float
    radius90_m: float
    entropy_nats: float


def validate_belief(belief: np.ndarray, n: int | None = None) -> np.ndarray:
    """Return ``belief`` as float64 normalised to sum 1; raise ValueError naming the defect."""
    b = np.asarray(belief)
    if b.ndim != 2 or b.shape[0] != b.shape[1]:
        raise ValueError(f"belief must be a square 2-D array, got shape {b.shape}")
    if n is not None and b.shape[0] != n:
        raise ValueError(f"belief must have shape ({n}, {n}) for this grid, got {b.shape}")
    if not np.issubdtype(b.dtype, np.number) or np.iscomplexobj(b):
        raise ValueError(f"belief must be real numbers, got dtype {b.dtype}")
    b = b.astype(np.float64)
    if not np.all(np.isfinite(b)):
        raise ValueError("belief contains NaN or infinite values")
    if np.any(b < 0):
        raise ValueError(f"belief has negative entries (min {b.min():.3g})")
    total = b.sum()
    if not total > 0:
        raise ValueError("belief sums to zero")
    return b / total


def entropy_nats(belief: np.ndarray) -> float:
    """Shannon entropy ``-sum b log b`` in nats (0 log 0 = 0)."""
    p = belief[belief > 0]
    return float(-(p * np.log(p)).sum())


def estimate(belief: np.ndarray, grid: Grid) -> Estimate:
    """Mean, most likely cell, entropy and the radius around the mean holding 90 % of the mass.

    The radius is the smallest cell-centre distance from the mean at which the cumulative mass
    of the cells within reaches 0.9 (a cell counts whole; resolution is one cell).
    """
    north, east = grid.centres_ne_m
    mn = float((belief * north).sum())
    me = float((belief * east).sum())
    i, j = np.unravel_index(int(np.argmax(belief)), belief.shape)
    dist = np.hypot(north - mn, east - me).ravel()
    order = np.argsort(dist, kind="stable")
    cum = np.cumsum(belief.ravel()[order])
    k = min(int(np.searchsorted(cum, 0.9 - 1e-12)), dist.size - 1)
    return Estimate(
        mean_north_m=mn,
        mean_east_m=me,
        map_cell=(int(i), int(j)),
        map_north_m=float(north[i, j]),
        map_east_m=float(east[i, j]),
        radius90_m=float(dist[order[k]]),
        entropy_nats=entropy_nats(belief),
    )


def log_normalise(log_b: np.ndarray) -> np.ndarray:
    """Shift log-probabilities so that they log-sum-exp to zero."""
    m = log_b.max()
    return log_b - (m + math.log(np.exp(log_b - m).sum()))


class HistogramFilter:
    """Grid Bayes filter for one sensor. Holds ``log_belief`` (n, n), log-sum-exp = 0."""

    def __init__(
        self,
        grid: Grid,
        sensor: Sensor,
        floor: float = 1e-6,
        diffusion: float = 0.0,
    ):
        if not 0.0 <= floor < 1.0:
            raise ValueError(f"filter floor must be in [0, 1), got {floor!r}")
        if not 0.0 <= diffusion < 1.0:
            raise ValueError(f"filter diffusion must be in [0, 1), got {diffusion!r}")
        self.grid = grid
        self.sensor = sensor
        self._log_floor = math.log(floor) if floor > 0 else -math.inf
        self.diffusion = diffusion
        self.updates = 0
        self.reset()

    def reset(self) -> None:
        """Uniform prior."""
        n = self.grid.n
        self.log_belief = np.full((n, n), -math.log(n * n))
        self.updates = 0

    @property
    def belief(self) -> np.ndarray:
        """The belief as probabilities, shape (n, n), sums to 1."""
        b = np.exp(self.log_belief)
        return b / b.sum()

    def set_belief(self, belief: np.ndarray) -> None:
        b = validate_belief(belief, self.grid.n)
        with np.errstate(divide="ignore"):
            log_b = np.log(b)
        # A restored belief must stay revisable: lift exact zeros to a tiny mass.
        self.log_belief = log_normalise(np.maximum(log_b, log_b.max() - 700.0))

    def update(self, z, pose: Pose) -> None:
        """Bayes update with measurement ``z`` taken at ``pose``; invalid ``z`` raises ValueError.

        ``log b += max(log P(z | pose, t), max_t log P + log floor)``, then normalise; optionally
        mix a fraction ``diffusion`` of uniform mass back in (for a slowly moving target).
        """
        if not (math.isfinite(pose.north_m) and math.isfinite(pose.east_m)):
            raise ValueError(f"pose must be finite, got {pose}")
        if self.sensor.modality == "fov" and not math.isfinite(pose.yaw_deg):
            raise ValueError(f"pose yaw must be finite for the fov sensor, got {pose}")
        log_lik = self.sensor.log_likelihood(z, pose, self.grid)
        log_lik = np.maximum(log_lik, log_lik.max() + self._log_floor)
        log_b = log_normalise(self.log_belief + log_lik)
        if self.diffusion > 0.0:
            n2 = self.grid.n**2
            log_b = np.logaddexp(log_b + math.log1p(-self.diffusion), math.log(self.diffusion / n2))
        # Keep the dynamic range finite: a cell 700 nats below the best is as good as gone but
        # can still come back.
        self.log_belief = np.maximum(log_b, log_b.max() - 700.0)
        self.updates += 1

    def estimate(self) -> Estimate:
        return estimate(self.belief, self.grid)
