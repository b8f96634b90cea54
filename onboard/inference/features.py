"""The networks' input features of one belief, in numpy (float32).

Channels, for a belief ``b`` normalised to sum to one and ``x = b n^2``: ``x``; ``log x``
(clipped at ``exp(-log_clip)``, divided by ``log_scale``); with ``residual``, the same log of the
residual (``x`` without its largest cell(s), ties included, rescaled to sum to ``n^2``; all zero
when nothing is left); with ``residual_linear``, that residual itself.
"""

from __future__ import annotations

import math

import numpy as np


def channels(residual: bool, residual_linear: bool) -> int:
    return 2 + int(residual) + int(residual_linear)


def belief_features(belief: np.ndarray, log_clip: float = 20.0, log_scale: float = 10.0,
                    residual: bool = False, residual_linear: bool = False) -> np.ndarray:
    """One belief ``(n, n)`` -> ``(1, channels, n, n)`` float32 features, each step written
    into the output (a dozen numpy calls on n^2 numbers)."""
    b = np.asarray(belief, dtype=np.float32)
    n2 = np.float32(b.size)
    has_residual = residual or residual_linear
    # A residual without its linear channel is made in a scratch plane after the output's.
    scratch = int(residual and not residual_linear)
    c = channels(residual, residual_linear)
    full = np.empty((1, c + scratch) + b.shape, dtype=np.float32)
    out = full[:, :c]
    x = out[0, 0]
    floor = np.float32(math.exp(-log_clip))
    # Divide, then scale: ``n2 / sum`` (or ``n2 / mass`` below) overflows float32 for a sum
    # under about 2e-36, which a residual reaches.
    np.divide(b, b.sum(dtype=np.float32), out=x)
    x *= n2
    if not has_residual:
        _log(x, out[0, 1], floor, log_scale)
        return out
    rest = full[0, -1]
    np.multiply(x, x < x.max(), out=rest)
    mass = rest.sum(dtype=np.float32)
    if mass > 0:
        rest /= mass
        rest *= n2
    if residual:  # both logs in one pass: planes (0, last) -> (1, 2)
        _log(full[0, :: full.shape[1] - 1], full[0, 1:3], floor, log_scale)
    else:
        _log(x, out[0, 1], floor, log_scale)
    return out


def _log(x: np.ndarray, dst: np.ndarray, floor: np.float32, log_scale: float) -> None:
    np.maximum(x, floor, out=dst)
    np.log(dst, out=dst)
    dst *= np.float32(1.0 / log_scale)
