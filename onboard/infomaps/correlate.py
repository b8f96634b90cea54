"""Correlation of a belief with kernels over target-minus-sensor offsets, by FFT.

Every sum over targets in the information maps has the form

    out[c, i, j] = sum_{a, b} belief[a, b] * K[c, a - i, b - j],

with offsets ``a - i`` and ``b - j`` in ``[-(n-1), n-1]`` (kernel layout of
``Grid.offsets_cells``). A circular correlation of size ``M >= 2n - 1`` reproduces it exactly:
the offsets of in-grid pairs never wrap onto each other. At n = 28 a batched real FFT of size 55
beat a direct ``conv2d`` by a factor of about four on this machine's CPU.
"""

from __future__ import annotations

import numpy as np
import scipy.fft as sfft


class OffsetCorrelator:
    """Precomputed FFTs of ``kernels`` (C, 2n-1, 2n-1); call it with a belief (n, n)."""

    def __init__(self, kernels: np.ndarray):
        kernels = np.asarray(kernels, dtype=np.float64)
        c, s0, s1 = kernels.shape
        if s0 != s1 or s0 % 2 == 0:
            raise ValueError(f"kernels must be (C, 2n-1, 2n-1), got {kernels.shape}")
        self.n = (s0 + 1) // 2
        self.size = s0
        # out = IFFT(FFT(b) * FFT(Kr)) with Kr[(-o) mod M] = K[o]: a circular convolution with
        # the mirrored kernel is the correlation we want.
        o = np.arange(-(self.n - 1), self.n)
        idx = (-o) % self.size
        mirrored = np.empty_like(kernels)
        mirrored[:, idx[:, None], idx[None, :]] = kernels
        self._kernel_fft = sfft.rfft2(mirrored)

    @property
    def channels(self) -> int:
        return self._kernel_fft.shape[0]

    def __call__(self, belief: np.ndarray) -> np.ndarray:
        """Correlations, shape (C, n, n)."""
        if belief.shape != (self.n, self.n):
            raise ValueError(f"belief must be ({self.n}, {self.n}), got {belief.shape}")
        s = (self.size, self.size)
        out = sfft.irfft2(sfft.rfft2(belief, s=s) * self._kernel_fft, s=s)
        return out[:, : self.n, : self.n]
