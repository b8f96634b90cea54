"""Training-data augmentation by the square field's symmetries (the dihedral group D4).

Both sensor models are equivariant under the eight rotations and reflections of the field
about its centre: the bearing noise is isotropic and its 36 bins map onto themselves under
quarter turns and mirror images; the FOV sectors are symmetric about the boresight and the
``H`` headings map onto themselves when ``H`` is divisible by 4. The step action set (8
directions, +-20 degree turns) is symmetric too, so a transformed search is as likely as the
original one. Hence for every element ``g`` of D4

    map(g . belief) = g . map(belief),        coef(g . belief) = g . coef(belief),

and one search gives eight. ``tests/models/test_augment.py`` checks every element against the
exact maps and coefficients recomputed from the transformed belief (agreement to 1e-12).

An element is ``(t, k)``: transpose the grid if ``t``, then ``np.rot90`` it ``k`` times. How it
acts on each tensor, derived from the conventions of ``onboard.geometry`` and
``onboard.fourier`` and pinned by that test:

- beliefs, input features, bearing maps: the same transpose and rotations of the grid axes;
- FOV maps ``(.., n, n, H)``: also move the heading index, ``h -> H/4 - h`` for the transpose
  and ``h -> h + H/4`` for a quarter turn;
- cosine coefficients ``c[k1, k2]``: the transpose transposes ``c``; a quarter turn transposes
  ``c`` and flips the sign of odd ``k1``;
- SE(2) coefficients ``c[q, l, s]``: the transpose conjugates ``c`` and multiplies it by
  ``exp(-i (q + l) pi / 2)``; a quarter turn multiplies by the same phase.

Coefficient networks see normalised vectors (``(c - mean) / scale``), so their targets are
un-normalised, transformed and normalised again.

The same symmetry serves at inference (``symmetrised_*``): run the network on all eight
transformed beliefs in one batch, move each output back by the inverse element and average.
The result is exactly equivariant whatever the network learned, and averaging eight views
removes the part of the network's error that is not itself symmetric.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
import torch

ELEMENTS = tuple((t, k) for t in (0, 1) for k in range(4))


def inverse(element):
    """The element undoing ``element``: reflections are their own inverse, a turn by ``k``
    quarter turns is undone by ``-k``."""
    t, k = element
    return element if t else (0, (-k) % 4)


def _grid(x: torch.Tensor, element, dims: tuple[int, int]) -> torch.Tensor:
    t, k = element
    if t:
        x = x.transpose(*dims)
    return torch.rot90(x, k, dims=dims) if k else x


def _fov_map(y: torch.Tensor, element) -> torch.Tensor:
    """``(B, n, n, H)`` distributions over (cell, heading)."""
    t, k = element
    H = y.shape[-1]
    if H % 4:
        raise ValueError(f"D4 augmentation needs headings divisible by 4, got {H}")
    y = _grid(y, element, (1, 2))
    if t:  # new[.., (H/4 - h) % H] = old[.., h]
        idx = (H // 4 - torch.arange(H)) % H
        y = y[..., idx]
    return torch.roll(y, k * (H // 4), dims=-1)


def _cosine(c: torch.Tensor, element) -> torch.Tensor:
    """``(B, K+1, K+1)`` cosine coefficients."""
    t, k = element
    sign = (-1.0) ** torch.arange(c.shape[1], dtype=c.dtype)
    if t:
        c = c.transpose(1, 2)
    for _ in range(k):
        c = c.transpose(1, 2) * sign[None, :, None]
    return c


def _se2_half(c: torch.Tensor, element, order: int, q_step: int = 1) -> torch.Tensor:
    """``(B, 2, Q, 2K+1, K)`` real/imaginary parts of the ``q >= 0`` half (rows ``q = 0,
    q_step, ...``)."""
    t, k = element
    K = order
    re, im = c[:, 0], c[:, 1]
    if t:
        im = -im
    turns = (t + k) % 4
    if turns:
        cos, sin = _phase(K, q_step, turns, c.dtype)
        re, im = re * cos - im * sin, re * sin + im * cos
    return torch.stack([re, im], dim=1)


@lru_cache(maxsize=64)
def _phase(order: int, q_step: int, turns: int, dtype: torch.dtype):
    """``cos`` and ``sin`` of ``-(q + l) turns pi / 2`` on the ``(q, l, 1)`` grid (cached: the
    D4-averaged inference applies it eight times a call)."""
    q = torch.arange(0, order + 1, q_step, dtype=dtype)[:, None, None]
    ell = torch.arange(-order, order + 1, dtype=dtype)[None, :, None]
    theta = -(q + ell) * turns * (math.pi / 2)
    return torch.cos(theta), torch.sin(theta)


def transform_maps(y: torch.Tensor, element, modality: str) -> torch.Tensor:
    """Map targets ``(B, n, n)`` (bearing) or ``(B, n, n, H)`` (FOV)."""
    if modality == "bearing":
        return _grid(y, element, (1, 2))
    return _fov_map(y, element)


def transform_coefficients(y: torch.Tensor, element, modality: str, order: int,
                           mean: torch.Tensor | None = None, scale: float = 1.0,
                           q_step: int = 1) -> torch.Tensor:
    """Flat coefficient vectors ``(B, D)`` in ``models.coefs.to_vectors`` layout (``q_step``
    likewise).

    With ``mean`` and ``scale`` the vectors are normalised ones (``(c - mean) / scale``).
    """
    raw = y * scale + mean if mean is not None else y
    B, K = raw.shape[0], order
    if modality == "bearing":
        out = _cosine(raw.view(B, K + 1, K + 1), element)
    else:
        rows = len(range(0, K + 1, q_step))
        out = _se2_half(raw.view(B, 2, rows, 2 * K + 1, K), element, K, q_step)
    out = out.reshape(B, -1)
    return (out - mean) / scale if mean is not None else out


def transform_features(x: torch.Tensor, element) -> torch.Tensor:
    """Beliefs ``(B, n, n)`` or input features ``(B, C, n, n)``: the grid axes are the last two."""
    return _grid(x, element, (x.dim() - 2, x.dim() - 1))


def symmetrised_log_maps(net, features: torch.Tensor, modality: str) -> torch.Tensor:
    """A map network averaged over D4: ``features`` ``(1, C, n, n)`` -> log-map of the
    normalised geometric mean of the eight back-transformed outputs (``(n, n)`` or
    ``(n, n, H)``)."""
    y = net(torch.cat([transform_features(features, g) for g in ELEMENTS]))
    back = torch.cat([transform_maps(y[i : i + 1], inverse(g), modality)
                      for i, g in enumerate(ELEMENTS)])
    mean = back.mean(dim=0)
    return mean - torch.logsumexp(mean.reshape(-1), dim=0)


def symmetrised_vectors(net, features: torch.Tensor, modality: str, order: int,
                        mean: torch.Tensor, scale: float, q_step: int = 1) -> torch.Tensor:
    """A coefficient network averaged over D4: ``features`` ``(1, C, n, n)`` -> one
    normalised vector ``(D,)``, the mean of the eight back-transformed predictions."""
    y = net(torch.cat([transform_features(features, g) for g in ELEMENTS]))
    back = torch.cat([
        transform_coefficients(y[i : i + 1], inverse(g), modality, order, mean, scale, q_step)
        for i, g in enumerate(ELEMENTS)
    ])
    return back.mean(dim=0)


# --- Canonicalisation: one orientation per belief ------------------------------------------
#
# Instead of averaging over the eight views, move each belief to a canonical orientation
# before the network and move the output back after it: the element ``g`` that puts the
# belief's mean into one octant of the field (``2 m_row + m_col`` largest over the eight
# images, ``m`` the mean's offset from the centre in cells, which picks
# ``m_row >= m_col >= 0``). A network trained on canonical beliefs only has to learn an eighth
# of the input space, and ``g^-1 . net(g . belief)`` is exactly equivariant (up to the choice
# on the octant's edges) at the cost of one inference.


def canonical_elements(beliefs) -> torch.Tensor:
    """``(B, n, n)`` beliefs (torch or numpy, any positive scale) -> ``(B,)`` indices into
    ``ELEMENTS`` of the element that moves each belief to its canonical orientation."""
    return torch.from_numpy(_canonical(np.asarray(beliefs, dtype=np.float64)))


def canonical_element(belief) -> int:
    """``canonical_elements`` of one belief ``(n, n)``, in as few numpy calls as the rule
    allows (the per-inference path, ``models.checkpoint.Inference``)."""
    belief = np.asarray(belief)
    return int(np.argmax(score_matrix(belief.shape[-1]) @ belief.reshape(-1)))


def _canonical(b: np.ndarray) -> np.ndarray:
    """The rule: the belief's mean offset from the centre (times the belief's sum, a positive
    scale that cannot change the argmax), its eight images, and the image with the largest
    ``2 m_row + m_col``; all of it linear in the belief, so one product with
    ``score_matrix(n)``."""
    n = b.shape[-1]
    return np.argmax(b.reshape(len(b), n * n) @ score_matrix(n).T, axis=1)


@lru_cache(maxsize=8)
def score_matrix(n: int) -> np.ndarray:
    """``(8, n^2)``: row ``e`` dotted with a flattened belief is ``2 m_row + m_col`` of the
    mean offset of ``ELEMENTS[e] . b`` (``m = A[e] @ mean``, ``mean = coords @ b``)."""
    idx = np.arange(n) - (n - 1) / 2.0
    coords = np.stack([np.repeat(idx, n), np.tile(idx, n)])  # (2, n^2): cell (i, j) row-major
    m = _mean_images(n) @ coords  # (8, 2, n^2)
    return 2.0 * m[:, 0] + m[:, 1]


def grid_permutations(n: int) -> np.ndarray:
    """``(8, n^2)`` indices: ``(ELEMENTS[e] . b).ravel() == b.ravel()[P[e]]`` for a belief
    ``(n, n)`` (the grid transform of ``transform_features``, in numpy)."""
    cells = np.arange(n * n).reshape(n, n)
    return np.stack([np.rot90(cells.T if t else cells, k).ravel() for t, k in ELEMENTS])


@lru_cache(maxsize=8)
def _mean_images(n: int) -> np.ndarray:
    """``(8, 2, 2)``: the (row, column) mean offset of ``ELEMENTS[e] . b`` is ``A[e] @`` that
    of ``b``, read off by moving the two coordinate grids (``<g . b, R> = <b, g^-1 . R>``, the
    grid transform being a permutation; each row of ``A[e]`` is a signed unit vector)."""
    idx = torch.arange(n, dtype=torch.float64) - (n - 1) / 2.0
    rows, cols = idx[:, None].expand(n, n), idx[None, :].expand(n, n)
    basis = torch.stack([rows.reshape(-1), cols.reshape(-1)])  # (2, n^2)
    out = []
    for g in ELEMENTS:
        back = inverse(g)
        moved = torch.stack([transform_features(rows, back).reshape(-1),
                             transform_features(cols, back).reshape(-1)])
        out.append(moved @ basis.T / (basis[0] @ basis[0]))
    return torch.stack(out).numpy()


def per_element(x: torch.Tensor, elements: torch.Tensor, fn) -> torch.Tensor:
    """``fn(x[rows], g)`` for each group of rows sharing an element, stacked back in order."""
    out = None
    for e, g in enumerate(ELEMENTS):
        rows = torch.nonzero(elements == e).squeeze(1)
        if len(rows) == 0:
            continue
        part = fn(x[rows], g)
        if out is None:
            out = x.new_empty((len(x), *part.shape[1:]))
        out[rows] = part
    return out if out is not None else x


def signed_permutation(transform, shape: tuple[int, ...]):
    """``(index, sign)`` with ``transform(v) == sign * v.reshape(-1)[index]`` (reshaped) for
    every ``v`` of ``shape``, for a ``transform`` that only permutes entries and flips signs:
    every D4 element on grids and maps, and on coefficient vectors (the SE(2) phases are
    powers of ``i``). Read off the transform of ``1, 2, ..., size``; raises if ``transform``
    is not such a map."""
    size = math.prod(shape)
    probe = torch.arange(1, size + 1, dtype=torch.float64).reshape(shape)
    out = transform(probe).reshape(-1).numpy()
    index = np.rint(np.abs(out)).astype(np.int64) - 1
    sign = np.sign(out)
    if (np.abs(np.abs(out) - (index + 1)).max() > 1e-6 * size
            or not np.array_equal(np.sort(index), np.arange(size))):
        raise ValueError("transform is not a signed permutation")
    return index, sign
