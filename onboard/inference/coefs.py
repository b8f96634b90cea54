"""Flat network outputs -> the bases' coefficient arrays (numpy).

- bearing: the cosine array ``(K+1, K+1)`` flattened.
- fov: the ``q >= 0`` half of the SE(2) array, ``coef[K:]`` of shape ``(K+1, 2K+1, K)``, as
  real then imaginary parts; the ``q < 0`` half follows from ``phi_{-q,-l,s} = conj(phi_{q,l,s})``.
  With ``q_step = 2`` only the even ``q`` rows (the odd ones are zero when every map is periodic
  in heading with period 180 degrees, as the default FOV sensor's are).
"""

from __future__ import annotations

import numpy as np


def full_coefficients(half: np.ndarray, order: int) -> np.ndarray:
    """Rebuild ``(2K+1, 2K+1, K)`` coefficients from the ``q >= 0`` half by conjugate symmetry.

    The ``q = 0`` row must satisfy ``phi_{0,-l,s} = conj(phi_{0,l,s})``; a prediction need not, so
    that row is replaced by its symmetric part, which keeps reconstructions real.
    """
    K = order
    full = np.empty((2 * K + 1,) + half.shape[1:], dtype=np.complex128)
    full[K:] = half
    full[K] = 0.5 * (half[0] + np.conj(half[0][::-1]))
    full[:K] = np.conj(full[K + 1 :][::-1, ::-1])
    return full


def q_rows(order: int, q_step: int = 1) -> np.ndarray:
    """The ``q`` of the SE(2) rows a vector holds: ``0, q_step, 2 q_step, ... <= K``."""
    if q_step not in (1, 2):
        raise ValueError(f"q_step must be 1 or 2, got {q_step!r}")
    return np.arange(0, order + 1, q_step)


def from_vector(y: np.ndarray, modality: str, order: int, q_step: int = 1) -> np.ndarray:
    """One flat vector -> the basis' coefficient array (float64 or complex128)."""
    K = order
    y = np.asarray(y, dtype=np.float64)
    if modality == "bearing":
        return y.reshape(K + 1, K + 1)
    rows = q_rows(K, q_step)
    part = y.reshape(2, len(rows), 2 * K + 1, K)
    half = np.zeros((K + 1, 2 * K + 1, K), dtype=np.complex128)
    half[rows] = part[0] + 1j * part[1]
    return full_coefficients(half, K)
