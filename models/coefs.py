"""Coefficient arrays <-> flat real vectors (what a coefficient network predicts); numpy only.

- bearing: the cosine array ``(K+1, K+1)`` flattened.
- fov: the ``q >= 0`` half of the SE(2) array, ``coef[K:]`` of shape ``(K+1, 2K+1, K)``, as
  real then imaginary parts; the ``q < 0`` half follows from ``phi_{-q,-l,s} = conj(phi_{q,l,s})``.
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


def vector_size(modality: str, order: int) -> int:
    K = order
    return (K + 1) ** 2 if modality == "bearing" else 2 * (K + 1) * (2 * K + 1) * K


def to_vectors(coefs: np.ndarray, modality: str) -> np.ndarray:
    """Stored coefficients ``(N, ...)`` (cosine arrays, or SE(2) halves) -> ``(N, D)`` float32."""
    c = np.asarray(coefs)
    if modality == "bearing":
        return c.reshape(len(c), -1).astype(np.float32)
    flat = c.reshape(len(c), -1)
    return np.concatenate([flat.real, flat.imag], axis=1).astype(np.float32, copy=False)


def from_vector(y: np.ndarray, modality: str, order: int) -> np.ndarray:
    """One flat vector -> the basis' coefficient array (float64 or complex128)."""
    K = order
    y = np.asarray(y, dtype=np.float64)
    if modality == "bearing":
        return y.reshape(K + 1, K + 1)
    half = y.reshape(2, K + 1, 2 * K + 1, K)
    return full_coefficients(half[0] + 1j * half[1], K)


def reconstruction_kl(basis, coef_true: np.ndarray, coef_approx: np.ndarray) -> float:
    """``D(phi~ || phi~_nn)`` between reconstructions, both clipped at 1e-6 of their maximum
    and renormalised (SPEC.md 5): the paper's coefficient error."""
    truth = clip_renormalise(basis.reconstruct(coef_true))
    return kl_divergence(truth, clip_renormalise(basis.reconstruct(coef_approx)))
