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
from onboard.inference.coefs import from_vector, full_coefficients, q_rows  # noqa: F401


def half_coefficients(coef: np.ndarray, order: int) -> np.ndarray:
    """The ``q >= 0`` half ``coef[K:]`` of SE(2) coefficients, shape (K+1, 2K+1, K)."""
    return coef[order:]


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


def reconstruction_kl(basis, coef_true: np.ndarray, coef_approx: np.ndarray) -> float:
    """``D(phi~ || phi~_nn)`` between reconstructions, both clipped at 1e-6 of their maximum
    and renormalised (docs/conventions.md §5): the paper's coefficient error."""
    truth = clip_renormalise(basis.reconstruct(coef_true))
    return kl_divergence(truth, clip_renormalise(basis.reconstruct(coef_approx)))


def symmetric_q0(v: np.ndarray, order: int, q_step: int = 1) -> np.ndarray:
    """Flat SE(2) vectors along axis 0 (``(D, ...)``: a vector, or a layer's weight rows) with
    the ``q = 0`` row replaced by its conjugate-symmetric part, as ``full_coefficients`` does:
    linear, so a network's output layer can carry it."""
    K = order
    Q, L = len(q_rows(K, q_step)), 2 * K + 1
    v = np.array(v, dtype=np.float64)
    part = v.reshape((2, Q, L, K) + v.shape[1:])
    re0, im0 = part[0, 0].copy(), part[1, 0].copy()
    part[0, 0] = 0.5 * (re0 + re0[::-1])
    part[1, 0] = 0.5 * (im0 - im0[::-1])
    return part.reshape(v.shape)


def full_gather(order: int, q_step: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """``(index, sign)`` with ``from_vector(y).view(float64).ravel() == sign * y[index]`` for
    vectors ``y`` whose ``q = 0`` row is conjugate-symmetric (``symmetric_q0``): the full SE(2)
    array, real and imaginary parts interleaved, as one gather. Rows the vector leaves out
    (odd ``q`` for ``q_step = 2``) have sign 0."""
    K = order
    rows = q_rows(K, q_step)
    Q, L = len(rows), 2 * K + 1
    row_of = {int(q): i for i, q in enumerate(rows)}
    index = np.zeros((2 * K + 1, L, K, 2), dtype=np.int64)
    sign = np.zeros((2 * K + 1, L, K, 2))
    flat = np.arange(2 * Q * L * K).reshape(2, Q, L, K)
    for qi, q in enumerate(range(-K, K + 1)):
        if abs(q) not in row_of:
            continue
        r = row_of[abs(q)]
        if q >= 0:
            index[qi, :, :, 0], index[qi, :, :, 1] = flat[0, r], flat[1, r]
            sign[qi, :, :, 0], sign[qi, :, :, 1] = 1.0, 1.0
        else:  # phi_{q,l,s} = conj(phi_{-q,-l,s})
            index[qi, :, :, 0], index[qi, :, :, 1] = flat[0, r, ::-1], flat[1, r, ::-1]
            sign[qi, :, :, 0], sign[qi, :, :, 1] = 1.0, -1.0
    return index.ravel(), sign.ravel()


def symmetric_q0_rows(order: int, q_step: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(keep, rep, sign)`` for vectors whose ``q = 0`` row is conjugate-symmetric
    (``symmetric_q0``): there the ``l < 0`` entries repeat the ``l > 0`` ones (the imaginary
    parts negated) and the imaginary part at ``l = 0`` is zero, so such a vector ``y`` is
    ``sign * y[keep][rep]``, with ``keep`` (increasing) the entries that say something."""
    K = order
    Q, L = len(q_rows(K, q_step)), 2 * K + 1
    flat = np.arange(2 * Q * L * K).reshape(2, Q, L, K)
    source = flat.copy()
    sign = np.ones(flat.shape)
    source[0, 0, :K] = flat[0, 0, K + 1 :][::-1]  # re phi_{0,-l} = re phi_{0,l}
    source[1, 0, :K] = flat[1, 0, K + 1 :][::-1]  # im phi_{0,-l} = -im phi_{0,l}
    sign[1, 0, :K] = -1.0
    sign[1, 0, K] = 0.0  # im phi_{0,0} = 0
    source, sign = source.ravel(), sign.ravel()
    keep = np.unique(source[sign != 0])
    rep = np.searchsorted(keep, source)
    rep[sign == 0] = 0
    return keep, rep, sign
