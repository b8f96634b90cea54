"""Coefficient arrays <-> flat real vectors (what a coefficient network predicts); numpy only.

- bearing: the cosine array ``(K+1, K+1)`` flattened.
- fov: the ``q >= 0`` half of the SE(2) array, ``coef[K:]`` of shape ``(K+1, 2K+1, K)``, as
  real then imaginary parts; the ``q < 0`` half follows from ``phi_{-q,-l,s} = conj(phi_{q,l,s})``.
  With ``q_step = 2`` only the even ``q`` rows: when every map is periodic in heading with
  period 180 degrees (the default FOV sensor: its aft antenna at heading ``h + 180`` is the
  forward one at ``h`` with ``z`` flipped, and MI does not see the flip) the odd rows are zero,
  and the network predicts half as many numbers.
"""

from __future__ import annotations

import numpy as np

from onboard.fourier import clip_renormalise, kl_divergence


def half_coefficients(coef: np.ndarray, order: int) -> np.ndarray:
    """The ``q >= 0`` half ``coef[K:]`` of SE(2) coefficients, shape (K+1, 2K+1, K)."""
    return coef[order:]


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


def odd_q_negligible(coefs: np.ndarray, tol: float = 1e-5) -> bool:
    """True when the odd-``q`` rows of SE(2) halves ``(N, K+1, 2K+1, K)`` are zero to ``tol``
    of the largest coefficient (float32 storage leaves about 1e-8)."""
    c = np.asarray(coefs)
    return float(np.abs(c[:, 1::2]).max()) <= tol * float(np.abs(c).max())


def vector_size(modality: str, order: int, q_step: int = 1) -> int:
    K = order
    if modality == "bearing":
        return (K + 1) ** 2
    return 2 * len(q_rows(K, q_step)) * (2 * K + 1) * K


def to_vectors(coefs: np.ndarray, modality: str, q_step: int = 1) -> np.ndarray:
    """Stored coefficients ``(N, ...)`` (cosine arrays, or SE(2) halves) -> ``(N, D)`` float32."""
    c = np.asarray(coefs)
    if modality == "bearing":
        return c.reshape(len(c), -1).astype(np.float32)
    if q_step != 1:
        c = c[:, :: q_step]
    flat = c.reshape(len(c), -1)
    return np.concatenate([flat.real, flat.imag], axis=1).astype(np.float32, copy=False)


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


def reconstruction_kl(basis, coef_true: np.ndarray, coef_approx: np.ndarray) -> float:
    """``D(phi~ || phi~_nn)`` between reconstructions, both clipped at 1e-6 of their maximum
    and renormalised (SPEC.md 5): the paper's coefficient error."""
    truth = clip_renormalise(basis.reconstruct(coef_true))
    return kl_divergence(truth, clip_renormalise(basis.reconstruct(coef_approx)))
