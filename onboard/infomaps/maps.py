"""Exact information maps (SPEC.md section 4): mutual information and Fisher information.

All maps are computed at every sensor state from the current belief with offset kernels
(``OffsetCorrelator``), in ``O(C n^2 log n)`` instead of the ``O(|X| |T| |Z|)`` triple loop.

- Bearing MI, shape (n, n), nats: ``I(x) = H(z) - H(z | t)`` over the sensor's bins.
- FOV MI, shape (n, n, H), nats, indexed ``[i, j, k]`` with heading ``k``.
- Bearing Fisher, shape (n, n): ``det(sum_t b(t) g g^T / sigma^2)`` with
  ``g = [t_e - x_e, x_n - t_n] / r^2`` (metres, sigma in radians); units 1 / (m^4 rad^4).
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from scipy.special import entr

from onboard.geometry import Grid
from onboard.infomaps.correlate import OffsetCorrelator
from onboard.sensors import BearingSensor, FovSensor, Sensor

Metric = Literal["mutual", "fisher"]


def _entropy_terms(p: np.ndarray) -> np.ndarray:
    """``-p log p`` elementwise, with FFT round-off below zero clipped away."""
    return entr(np.clip(p, 0.0, 1.0))


def binary_entropy(p) -> np.ndarray:
    """``h(p) = -p log p - (1-p) log(1-p)`` in nats."""
    p = np.asarray(p, dtype=float)
    return _entropy_terms(p) + _entropy_terms(1.0 - p)


def as_distribution(info_map: np.ndarray) -> np.ndarray:
    """The map divided by its sum (the paper's phi). Round-off negatives are clipped to zero.

    A map that is zero everywhere (a belief already concentrated on one cell carries no
    expected information anywhere) becomes uniform.
    """
    m = np.clip(info_map, 0.0, None)
    total = m.sum()
    if not total > 0:
        return np.full(m.shape, 1.0 / m.size)
    return m / total


class BearingMutualInformation:
    """Bearing MI map: 36 bin-probability correlations plus one conditional-entropy channel."""

    def __init__(self, grid: Grid, sensor: BearingSensor):
        kernels = sensor.offset_kernels(grid)
        # H(z | t) at offset o: sum_m -P(m | o) log P(m | o); it rides along as one more channel.
        cond = _entropy_terms(kernels).sum(axis=0, keepdims=True)
        self._corr = OffsetCorrelator(np.concatenate([kernels, cond]))
        self.shape = (grid.n, grid.n)

    def __call__(self, belief: np.ndarray) -> np.ndarray:
        c = self._corr(belief)
        p_z = c[:-1]  # P(z = m | x) = sum_t b(t) P(m | x, t)
        return _entropy_terms(p_z).sum(axis=0) - c[-1]


class FovMutualInformation:
    """FOV MI map from sector sums: the likelihood takes only three values.

    With ``S_f`` and ``S_b`` the belief mass in the front and back sectors of heading k,
    ``P(z=1) = p_s + (p_f - p_s) S_f + (p_b - p_s) S_b`` and
    ``H(z|t) = h(p_s) + (h(p_f) - h(p_s)) S_f + (h(p_b) - h(p_s)) S_b``: no convolution of
    its own for the conditional entropy. With symmetric limits (back = 180 - front) the back
    sector of heading k is the front sector of heading k + H/2, so only H correlations run.
    """

    def __init__(self, grid: Grid, sensor: FovSensor):
        front, back = sensor.sector_kernels(grid)
        self._symmetric = sensor.symmetric
        self._half = grid.headings // 2
        self._corr = OffsetCorrelator(front if self._symmetric else np.concatenate([front, back]))
        self._h = grid.headings
        self._sensor = sensor
        hf, hs, hb = binary_entropy([sensor.p_front, sensor.p_side, sensor.p_back])
        self._h_terms = (float(hf), float(hs), float(hb))
        self.shape = (grid.n, grid.n, grid.headings)

    def __call__(self, belief: np.ndarray) -> np.ndarray:
        c = self._corr(belief)
        if self._symmetric:
            s_front, s_back = c, np.roll(c, -self._half, axis=0)
        else:
            s_front, s_back = c[: self._h], c[self._h :]
        s = self._sensor
        p1 = s.p_side + (s.p_front - s.p_side) * s_front + (s.p_back - s.p_side) * s_back
        hf, hs, hb = self._h_terms
        h_cond = hs + (hf - hs) * s_front + (hb - hs) * s_back
        return np.moveaxis(binary_entropy(p1) - h_cond, 0, -1)


class BearingFisherInformation:
    """Determinant of the belief-averaged Fisher matrix: three correlations."""

    def __init__(self, grid: Grid, sensor: BearingSensor):
        di, dj = grid.offsets_cells
        dn = di * grid.cell_m
        de = dj * grid.cell_m
        r2 = dn**2 + de**2
        with np.errstate(divide="ignore", invalid="ignore"):
            inv_r4 = np.where(r2 > 0, 1.0 / r2**2, 0.0)  # co-located: no contribution
        # g g^T with g = [de, -dn] / r^2
        kernels = np.stack([de * de * inv_r4, -de * dn * inv_r4, dn * dn * inv_r4])
        self._corr = OffsetCorrelator(kernels / sensor.sigma_rad**2)
        self.shape = (grid.n, grid.n)

    def __call__(self, belief: np.ndarray) -> np.ndarray:
        a, b, c = self._corr(belief)
        return a * c - b * b


class ExactMaps:
    """Exact map computer for one grid and sensor; kernels are built once."""

    def __init__(self, grid: Grid, sensor: Sensor):
        self.grid = grid
        self.sensor = sensor
        self._impl = {}

    def supports(self, metric: str) -> bool:
        return metric == "mutual" or (metric == "fisher" and self.sensor.modality == "bearing")

    def _get(self, metric: str):
        if metric not in self._impl:
            if not self.supports(metric):
                raise ValueError(
                    f"metric {metric!r} is not defined for the {self.sensor.modality} sensor "
                    "(Fisher information needs the bearing sensor)"
                )
            if metric == "fisher":
                self._impl[metric] = BearingFisherInformation(self.grid, self.sensor)
            elif self.sensor.modality == "bearing":
                self._impl[metric] = BearingMutualInformation(self.grid, self.sensor)
            else:
                self._impl[metric] = FovMutualInformation(self.grid, self.sensor)
        return self._impl[metric]

    def raw(self, belief: np.ndarray, metric: Metric) -> np.ndarray:
        """The map in its own units (nats for MI)."""
        return self._get(metric)(belief)

    def distribution(self, belief: np.ndarray, metric: Metric) -> np.ndarray:
        """The map as a distribution over sensor states (sums to 1)."""
        return as_distribution(self.raw(belief, metric))
