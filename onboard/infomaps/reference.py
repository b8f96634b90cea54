"""Brute-force references written straight from the equations of docs/conventions.md.

Slow on purpose: the tests check the fast maps against these loops, and ``onboard bench`` times
them once as ``reference_ms``.
"""

from __future__ import annotations

import math

import numpy as np

from onboard.geometry import Grid, bearing_deg
from onboard.sensors import BearingSensor, FovSensor, RssiSensor


def _cells(grid: Grid):
    c = grid.centres_m
    return [(i, j, c[i], c[j]) for i in range(grid.n) for j in range(grid.n)]


def bearing_mi(belief, grid: Grid, sensor: BearingSensor, scalar: bool = False):
    """I(x) = H(z) - H(z|t) with P(z|x,t) the bin masses; loops over sensor (and target) cells."""
    n = grid.n
    out = np.zeros((n, n))
    north, east = grid.centres_ne_m
    for i, j, xn, xe in _cells(grid):
        if scalar:
            pz = np.zeros(sensor.bins)
            hzt = 0.0
            for a, b, tn, te in _cells(grid):
                if a == i and b == j:
                    p = np.full(sensor.bins, 1.0 / sensor.bins)
                else:
                    p = sensor.bin_probabilities(bearing_deg(xn, xe, tn, te))
                pz += belief[a, b] * p
                hzt -= belief[a, b] * sum(q * math.log(q) for q in p if q > 0)
        else:
            beta = bearing_deg(xn, xe, north, east)
            p = sensor.bin_probabilities(beta)
            p[i, j] = 1.0 / sensor.bins
            pz = (belief[..., None] * p).sum(axis=(0, 1))
            with np.errstate(divide="ignore", invalid="ignore"):
                plogp = np.where(p > 0, p * np.log(p), 0.0)
            hzt = -(belief * plogp.sum(axis=-1)).sum()
        hz = -sum(q * math.log(q) for q in pz if q > 0)
        out[i, j] = hz - hzt
    return out


def fov_mi(belief, grid: Grid, sensor: FovSensor):
    """I(x, k) over z in {0, 1}; loops over sensor cells and headings."""
    n, h = grid.n, grid.headings
    out = np.zeros((n, n, h))
    north, east = grid.centres_ne_m

    def hb(p):
        return -sum(q * math.log(q) for q in (p, 1.0 - p) if q > 0)

    for i, j, xn, xe in _cells(grid):
        beta = bearing_deg(xn, xe, north, east)
        for k, heading in enumerate(grid.headings_deg):
            p1 = sensor.p_one(beta, heading)
            p1[i, j] = sensor.p_side
            pz1 = float((belief * p1).sum())
            h_p1 = -(p1 * np.log(p1) + (1.0 - p1) * np.log(1.0 - p1))
            hzt = float((belief * h_p1).sum())
            out[i, j, k] = hb(pz1) - hzt
    return out


def bearing_fisher(belief, grid: Grid, sensor: BearingSensor):
    """det(sum_t b(t) g g^T / sigma^2), g = [t_e - x_e, x_n - t_n] / r^2; scalar loops."""
    n = grid.n
    out = np.zeros((n, n))
    cells = _cells(grid)
    s2 = sensor.sigma_rad**2
    for i, j, xn, xe in cells:
        m = np.zeros((2, 2))
        for a, b, tn, te in cells:
            r2 = (tn - xn) ** 2 + (te - xe) ** 2
            if r2 == 0:
                continue
            g = np.array([te - xe, xn - tn]) / r2
            m += belief[a, b] * np.outer(g, g) / s2
        out[i, j] = np.linalg.det(m)
    return out


def rssi_outcome(sensor: RssiSensor, distance_m: float) -> list[float]:
    """``P(m | d) = sum_k pi_k P(m | d, P0_k)``, ``pi_k = 1 / K``: for each level the Gaussian
    mass of every bin of the range around ``mu = P0_k - 10 n log10(max(d, d_min))``, divided
    by the level's mass over the whole range; scalar loops, ``Phi`` from ``math.erfc``."""

    def mass(lo, hi):  # Phi(hi) - Phi(lo), in the tail where erfc keeps its digits
        if lo > 0:
            return 0.5 * (math.erfc(lo / math.sqrt(2)) - math.erfc(hi / math.sqrt(2)))
        return 0.5 * (math.erfc(-hi / math.sqrt(2)) - math.erfc(-lo / math.sqrt(2)))

    s, w = sensor.sigma_db, (sensor.z_max_dbm - sensor.z_min_dbm) / sensor.bins
    levels = [float(p0) for p0 in sensor.p0s_dbm]
    loss = 10 * sensor.path_loss_exponent * math.log10(max(distance_m, sensor.d_min_m))
    out = [0.0] * sensor.bins
    for p0 in levels:
        mu = p0 - loss
        row = [mass((sensor.z_min_dbm + m * w - mu) / s, (sensor.z_min_dbm + (m + 1) * w - mu) / s)
               for m in range(sensor.bins)]
        total = sum(row)
        for m in range(sensor.bins):
            out[m] += row[m] / total / len(levels)
    return out


def rssi_mi(belief, grid: Grid, sensor: RssiSensor):
    """``I(s) = H(Z | s) - sum_x b(x) H(Z | x, s)`` with ``P(m | x, s) = rssi_outcome(d(x, s))``;
    loops over sensor cells, target cells and bins (outcomes kept per distance, which is all
    they depend on)."""
    n = grid.n
    out = np.zeros((n, n))
    outcomes: dict[float, list[float]] = {}
    for i, j, xn, xe in _cells(grid):
        pz = [0.0] * sensor.bins
        hzt = 0.0
        for a, b, tn, te in _cells(grid):
            d = math.hypot(tn - xn, te - xe)
            if d not in outcomes:
                outcomes[d] = rssi_outcome(sensor, d)
            p = outcomes[d]
            for m in range(sensor.bins):
                pz[m] += belief[a, b] * p[m]
            hzt -= belief[a, b] * sum(q * math.log(q) for q in p if q > 0)
        hz = -sum(q * math.log(q) for q in pz if q > 0)
        out[i, j] = hz - hzt
    return out
