"""KL divergence between a map and an approximation that may have negative lobes."""

from __future__ import annotations

import numpy as np


def clip_renormalise(approx: np.ndarray, rel_floor: float = 1e-6) -> np.ndarray:
    """Clip at ``rel_floor`` times the maximum and renormalise (docs/conventions.md §5)."""
    a = np.real(np.asarray(approx))
    top = a.max()
    if not top > 0:
        raise ValueError("approximation has no positive entry to keep")
    a = np.maximum(a, rel_floor * top)
    return a / a.sum()


def kl_divergence(p: np.ndarray, q: np.ndarray) -> float:
    """``D(P || Q) = sum_{P > 0} P log(P / Q)`` on normalised copies; P the truth."""
    p = np.asarray(p, dtype=float)
    q = np.asarray(q, dtype=float)
    if p.shape != q.shape:
        raise ValueError(f"shapes differ: {p.shape} vs {q.shape}")
    p = p / p.sum()
    q = q / q.sum()
    mask = p > 0
    if np.any(q[mask] <= 0):
        return float("inf")
    return float((p[mask] * np.log(p[mask] / q[mask])).sum())


def clipped_kl(truth: np.ndarray, approx: np.ndarray, rel_floor: float = 1e-6) -> float:
    """KL from the truth to a clipped, renormalised approximation (reconstructions)."""
    return kl_divergence(truth, clip_renormalise(approx, rel_floor))
