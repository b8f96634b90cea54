"""Mutual information at a few arbitrary (off-grid) sensor states, by direct summation.

For greedy control only a handful of candidate states matter, so the ``O(P |T| |Z|)`` sum is
cheaper than a full map and needs no snapping to cell centres. The belief's peak cell is split
off as in the exact maps (``onboard.infomaps.maps``): ``H(z) - H(z | t)`` is a difference of
order-one numbers, which for a belief with all but ``eps`` of its mass on one cell is round-off
once ``eps`` falls below about 1e-13, and the greedy choice would follow the noise.
"""

from __future__ import annotations

import numpy as np
from scipy.special import entr

from onboard.geometry import Grid, bearing_deg
from onboard.infomaps.maps import cross_terms, peak_kl_terms, split_peak
from onboard.sensors import COLOCATED_M, Pose, Sensor


def likelihoods_at(poses: list[Pose], grid: Grid, sensor: Sensor) -> np.ndarray:
    """``P(z | t, x)`` for every pose ``x``, target cell ``t`` and outcome ``z``: (P, n, n, Z)."""
    north, east = grid.centres_ne_m
    pn = np.array([p.north_m for p in poses])[:, None, None]
    pe = np.array([p.east_m for p in poses])[:, None, None]
    beta = bearing_deg(pn, pe, north[None], east[None])  # (P, n, n)
    colocated = np.hypot(north[None] - pn, east[None] - pe) < COLOCATED_M
    if sensor.modality == "bearing":
        lik = sensor.bin_probabilities(beta)  # (P, n, n, Z)
        lik[colocated] = 1.0 / sensor.bins
        return lik
    if sensor.modality == "rssi":  # the strength's bins, P0 over its prior
        return sensor.bin_probabilities(np.hypot(north[None] - pn, east[None] - pe))
    yaw = np.array([p.yaw_deg for p in poses])[:, None, None]
    p1 = sensor.p_one(beta, yaw, colocated)
    return np.stack([1.0 - p1, p1], axis=-1)


def mutual_information_at(
    belief: np.ndarray, poses: list[Pose], grid: Grid, sensor: Sensor
) -> np.ndarray:
    """``I(x) = sum_t b(t) KL(P(z | t, x) || P(z | x))`` in nats at each pose, shape (P,).

    Evaluated as ``b_p KL(P_p || p) + sum_{t != p} b(t) KL(P_t || p)`` with ``p`` the
    outcome distribution and ``P_p`` the peak cell's likelihood (the identity of
    ``onboard.infomaps.maps``), so that it keeps its relative precision for concentrated
    beliefs."""
    lik = likelihoods_at(poses, grid, sensor)
    peak, b_p, rho, eps = split_peak(belief)
    p_peak = np.moveaxis(lik[:, peak[0], peak[1]], -1, 0)  # (Z, P)
    q = np.einsum("ij,pijz->zp", rho, lik)  # the residual's outcome masses
    scaled = b_p * p_peak
    rest = -np.einsum("ij,pij->p", rho, entr(lik).sum(axis=-1)) - cross_terms(q, scaled + q)
    return b_p * peak_kl_terms(scaled, p_peak, q, eps) + rest
