"""Exact information maps (docs/conventions.md §4): mutual information and Fisher information.

All maps are computed at every sensor state from the current belief with offset kernels
(``OffsetCorrelator``), in ``O(C n^2 log n)`` instead of the ``O(|X| |T| |Z|)`` triple loop.

- Bearing MI, shape (n, n), nats: ``I(x) = H(z) - H(z | t)`` over the sensor's bins.
- FOV MI, shape (n, n, H), nats, indexed ``[i, j, k]`` with heading ``k``.
- RSSI MI, shape (n, n), nats: as bearing over the received-strength bins, the unknown
  transmit power marginalised over its prior (``RssiMutualInformation``).
- Bearing Fisher, shape (n, n): ``det(sum_t b(t) g g^T / sigma^2)`` with
  ``g = [t_e - x_e, x_n - t_n] / r^2`` (metres, sigma in radians); units 1 / (m^4 rad^4).

**Concentrated beliefs.** A belief on one cell carries no information anywhere (one target
cell gives a rank-one Fisher matrix and zero MI), so once nearly all the mass is on one cell,
``b(p) = 1 - eps``, every map is of order ``eps`` and its shape is set by the residual mass,
often 1e-12 to 1e-20 of the peak after a few dozen readings. Written as ``H(z) - H(z | t)`` or
``a c - b^2`` from correlations of the whole belief, the map would be the difference of order-one
numbers and, below ``eps`` ~ 1e-13, FFT round-off. So each map splits the peak cell off
(``split_peak``): the correlations run on the residual ``rho = b - b(p) delta_p``, the peak's
own likelihood is read straight from the kernels, and the two are combined without cancelling
order-one terms: Fisher by ``det(b_p u u^T + R) = det(R) + b_p u^T adj(R) u``, MI by
``I = b_p KL(P_p || p) + sum_{t != p} b(t) KL(P_t || p)`` with the first term's logarithm taken
as ``log1p`` of a small number. The identities are exact; only the rounding changes.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from scipy.special import entr, xlogy

from onboard.geometry import Grid
from onboard.infomaps.correlate import OffsetCorrelator
from onboard.sensors import BearingSensor, FovSensor, RssiSensor, Sensor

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


def split_peak(belief: np.ndarray):
    """``(peak index, b_p, rho, eps)``: the belief's largest cell, its mass, the belief with it
    set to zero, and that residual's mass.

    The belief is taken to sum to one, so ``b_p = 1 - eps``: the stored peak is 1.0 exactly
    for ``eps`` below 1.1e-16, and for ``eps`` up to about 1e-13 its deficit ``1 - b(p)`` is
    known only to the rounding of the belief's sum (about 1e-16), whereas ``eps``, a sum of
    small numbers, keeps its relative precision; the MI terms read the deficit from it
    (``peak_kl_terms``). A float32 belief (as the networks see) rounds its peak to 1.0 below
    ``eps`` = 6e-8, and this reads it the same way."""
    peak = np.unravel_index(int(np.argmax(belief)), belief.shape)
    rho = np.array(belief, dtype=np.float64)
    rho[peak] = 0.0
    eps = float(rho.sum())
    return peak, 1.0 - eps, rho, eps


def _at_peak(kernels: np.ndarray, peak) -> np.ndarray:
    """Kernel values at the offset ``peak - x`` for every sensor cell ``x``: ``(C, n, n)``
    (kernel layout of ``Grid.offsets_cells``: offset ``o`` at index ``o + n - 1``)."""
    n = (kernels.shape[-1] + 1) // 2
    a, b = peak
    return kernels[:, a : a + n, b : b + n][:, ::-1, ::-1]


def peak_kl_terms(scaled_peak: np.ndarray, p_peak: np.ndarray, q: np.ndarray, eps: float):
    """``KL(P_p || p)`` over the outcome axis 0, with ``p = b_p P_p + q``, ``b_p = 1 - eps``,
    ``q`` the residual's outcome masses and ``scaled_peak = b_p P_p``:
    ``-log(1 - eps) - sum P_p log1p(q / (b_p P_p))`` (each ``P_p`` sums to one over outcomes).
    Both logarithms are taken as ``log1p`` of small numbers, so the order-``eps`` parts cancel
    to the true order ``eps^2``. (``-log(b_p)`` would not do: below ``eps`` = 1.1e-16, ``b_p`` is
    1.0 and the map would come out ``eps`` too low everywhere.)"""
    ratio = np.divide(q, scaled_peak, out=np.zeros_like(q), where=p_peak > 0)
    return -np.log1p(-eps) - (p_peak * np.log1p(ratio)).sum(axis=0)


def cross_terms(q: np.ndarray, p: np.ndarray) -> np.ndarray:
    """``sum_z q log p`` over axis 0, zero where ``q`` is (``p >= q`` there)."""
    return xlogy(q, p).sum(axis=0)


class KernelMutualInformation:
    """MI map over sensor cells of a sensor whose outcome probabilities ``P(m | offset)``
    (``kernels``, (M, 2n-1, 2n-1)) depend on the target-minus-sensor offset alone: M
    bin-probability correlations plus one conditional-entropy channel."""

    def __init__(self, kernels: np.ndarray):
        # H(z | t) at offset o: sum_m -P(m | o) log P(m | o); it rides along as one more channel.
        cond = _entropy_terms(kernels).sum(axis=0, keepdims=True)
        self._kernels = np.concatenate([kernels, cond])
        self._corr = OffsetCorrelator(self._kernels)
        self.shape = (self._corr.n, self._corr.n)

    def __call__(self, belief: np.ndarray) -> np.ndarray:
        # I(x) = b_p KL(P_p || p) + sum_{t != p} b(t) KL(P_t || p), the second sum being
        # -(rho * H)(x) - sum_m q_m log p_m with q_m = (rho * P_m)(x) and p = b_p P_p + q.
        peak, b_p, rho, eps = split_peak(belief)
        c = self._corr(rho)
        q = np.clip(c[:-1], 0.0, None)
        p_peak = _at_peak(self._kernels[:-1], peak)
        scaled = b_p * p_peak
        rest = -c[-1] - cross_terms(q, scaled + q)
        return b_p * peak_kl_terms(scaled, p_peak, q, eps) + rest


class BearingMutualInformation(KernelMutualInformation):
    """Bearing MI map: 36 bin-probability correlations plus one conditional-entropy channel."""

    def __init__(self, grid: Grid, sensor: BearingSensor):
        super().__init__(sensor.offset_kernels(grid))


class RssiMutualInformation(KernelMutualInformation):
    """RSSI MI map, shape (n, n), nats: between the bin ``m`` of the next reading from sensor
    cell ``s`` and the emitter's cell ``x``, with the transmit power ``P0`` marginalised over
    its prior levels ``P0_k`` (uniform, ``pi_k = 1 / K``):

        P(m | x, s) = sum_k pi_k P(m | d(x, s), P0_k),   d = c |x - s|  (``d_min_m`` at 0),
        I(s) = H(Z | s) - sum_x b(x) H(Z | x, s),
        H(Z | s) = -sum_m p_m log p_m,  p_m = sum_x b(x) P(m | x, s),
        H(Z | x, s) = -sum_m P(m | x, s) log P(m | x, s),

    ``P(m | d, P0)`` the Gaussian mass of bin ``m`` renormalised over the range
    (``RssiSensor.bin_probabilities``). Both sums over ``x`` are correlations of the belief with
    kernels over offsets, computed as for bearing (the peak cell split off).

    What it assumes: ``P0`` at its prior spread (every level equally likely) and the
    sensor's configured noise, whatever the readings so far say of them. The filter learns
    ``P0`` and the noise from the readings; the map is given the belief over cells only, so it
    values a reading as if its power were still unknown (with ``p0_dbm`` set, the one known
    level). It is the information of one reading about the cell, not about the pair (cell,
    ``P0``).
    """

    def __init__(self, grid: Grid, sensor: RssiSensor):
        super().__init__(sensor.offset_kernels(grid))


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
        self._front, self._back = front, back
        self._symmetric = sensor.symmetric
        self._half = grid.headings // 2
        self._corr = OffsetCorrelator(front if self._symmetric else np.concatenate([front, back]))
        self._h = grid.headings
        self._sensor = sensor
        hf, hs, hb = binary_entropy([sensor.p_front, sensor.p_side, sensor.p_back])
        self._h_terms = (float(hf), float(hs), float(hb))
        self.shape = (grid.n, grid.n, grid.headings)

    def __call__(self, belief: np.ndarray) -> np.ndarray:
        # As the bearing map, over z in {0, 1}: the residual's sector sums give its outcome
        # masses q_1 = p_s eps + (p_f - p_s) S_f + (p_b - p_s) S_b, q_0 = eps - q_1, and its
        # conditional entropy h_s eps + (h_f - h_s) S_f + (h_b - h_s) S_b.
        peak, b_p, rho, eps = split_peak(belief)
        c = self._corr(rho)
        if self._symmetric:
            s_front, s_back = c, np.roll(c, -self._half, axis=0)
        else:
            s_front, s_back = c[: self._h], c[self._h :]
        s = self._sensor
        q1 = np.clip(s.p_side * eps + (s.p_front - s.p_side) * s_front
                     + (s.p_back - s.p_side) * s_back, 0.0, eps)
        q = np.stack([eps - q1, q1])
        hf, hs, hb = self._h_terms
        h_rest = hs * eps + (hf - hs) * s_front + (hb - hs) * s_back
        front = _at_peak(self._front, peak)
        back = _at_peak(self._back, peak)
        p1_peak = s.p_side + (s.p_front - s.p_side) * front + (s.p_back - s.p_side) * back
        p_peak = np.stack([1.0 - p1_peak, p1_peak])
        scaled = b_p * p_peak
        rest = -h_rest - cross_terms(q, scaled + q)
        info = b_p * peak_kl_terms(scaled, p_peak, q, eps) + rest
        return np.moveaxis(info, 0, -1)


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
        self._kernels = kernels / sensor.sigma_rad**2
        self._corr = OffsetCorrelator(self._kernels)
        self.shape = (grid.n, grid.n)

    def __call__(self, belief: np.ndarray) -> np.ndarray:
        # M = b_p u u^T + R, R from the residual: det M = det R + b_p u^T adj(R) u, with
        # (u1^2, u1 u2, u2^2) the kernels at the peak's offset.
        peak, b_p, rho, _ = split_peak(belief)
        a, b, c = self._corr(rho)
        ka, kb, kc = _at_peak(self._kernels, peak)
        return (a * c - b * b) + b_p * (ka * c - 2.0 * kb * b + kc * a)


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
            elif self.sensor.modality == "rssi":
                self._impl[metric] = RssiMutualInformation(self.grid, self.sensor)
            else:
                self._impl[metric] = FovMutualInformation(self.grid, self.sensor)
        return self._impl[metric]

    def raw(self, belief: np.ndarray, metric: Metric) -> np.ndarray:
        """The map in its own units (nats for MI)."""
        return self._get(metric)(belief)

    def distribution(self, belief: np.ndarray, metric: Metric) -> np.ndarray:
        """The map as a distribution over sensor states (sums to 1)."""
        return as_distribution(self.raw(belief, metric))
