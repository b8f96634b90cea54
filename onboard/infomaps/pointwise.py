"""Mutual information at a few arbitrary (off-grid) sensor states, by direct summation.

For greedy control only a handful of candidate states matter, so the ``O(P |T| |Z|)`` sum is
cheaper than a full map and needs no snapping to cell centres.
"""

from __future__ import annotations

import numpy as np
from scipy.special import entr

from onboard.geometry import Grid, bearing_deg
from onboard.sensors import COLOCATED_M, Pose, Sensor


def mutual_information_at(
    belief: np.ndarray, poses: list[Pose], grid: Grid, sensor: Sensor
) -> np.ndarray:
    """``I(x) = H(z) - H(z | t)`` in nats at each pose, shape (P,)."""
    north, east = grid.centres_ne_m
    pn = np.array([p.north_m for p in poses])[:, None, None]
    pe = np.array([p.east_m for p in poses])[:, None, None]
    beta = bearing_deg(pn, pe, north[None], east[None])  # (P, n, n)
    colocated = np.hypot(north[None] - pn, east[None] - pe) < COLOCATED_M
    if sensor.modality == "bearing":
        lik = sensor.bin_probabilities(beta)  # (P, n, n, Z)
        lik[colocated] = 1.0 / sensor.bins
    else:
        yaw = np.array([p.yaw_deg for p in poses])[:, None, None]
        p1 = sensor.p_one(beta, yaw, colocated)
        lik = np.stack([1.0 - p1, p1], axis=-1)
    p_z = np.einsum("ij,pijz->pz", belief, lik)
    h_z = entr(p_z).sum(axis=-1)
    h_z_given_t = np.einsum("ij,pij->p", belief, entr(lik).sum(axis=-1))
    return h_z - h_z_given_t
