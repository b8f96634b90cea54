"""Cosine basis on the field ``[0, L]^2`` for bearing-modality maps (docs/conventions.md §5).

``F_k(x) = cos(k1 pi x_n / L) cos(k2 pi x_e / L) / h_k`` with ``k1, k2 = 0..K`` and
``h_k = sqrt(L^2 e(k1) e(k2))``, ``e(0) = 1``, ``e(k > 0) = 1/2``: orthonormal on the field, and
exactly orthogonal under the midpoint rule on the grid for ``K < n``. Coefficient arrays have
shape ``(K+1, K+1)`` indexed ``[k1 north, k2 east]``.
"""

from __future__ import annotations

import numpy as np

from onboard.geometry import Grid


class CosineBasis:
    """R^2 Fourier basis for a grid; coefficients, reconstruction, evaluation at points."""

    def __init__(self, grid: Grid, order: int = 5):
        if not 1 <= order < grid.n:
            raise ValueError(f"R^2 basis order K must be in [1, n), got {order!r}")
        self.grid = grid
        self.order = order
        k = np.arange(order + 1)
        self._k_pi_over_l = k * np.pi / grid.size_m
        # Cosines at cell centres, (n, K+1), one axis (the field is square).
        self._cos = np.cos(np.outer(grid.centres_m, self._k_pi_over_l))
        e = np.where(k == 0, 1.0, 0.5)
        self.h = np.sqrt(grid.size_m**2 * np.outer(e, e))
        k1, k2 = np.meshgrid(k, k, indexing="ij")
        self.weights = (1.0 + k1**2 + k2**2) ** -1.5  # Lambda_k

    @property
    def shape(self) -> tuple[int, int]:
        return (self.order + 1, self.order + 1)

    def coefficients(self, phi: np.ndarray) -> np.ndarray:
        """``phi_k = sum_cells phi F_k(centre)`` of a map given as a distribution (n, n)."""
        return (self._cos.T @ phi @ self._cos) / self.h

    def reconstruct(self, coef: np.ndarray) -> np.ndarray:
        """``phi~(cell) = c^2 sum_k phi_k F_k(centre)``, shape (n, n); may go negative."""
        return self.grid.cell_m**2 * (self._cos @ (coef / self.h) @ self._cos.T)

    def evaluate(self, north_m: np.ndarray, east_m: np.ndarray, gradient: bool = False):
        """``F_k`` at points, shape (T, K+1, K+1); with ``gradient`` also dF/dn and dF/de."""
        an = np.outer(np.asarray(north_m, dtype=float), self._k_pi_over_l)
        ae = np.outer(np.asarray(east_m, dtype=float), self._k_pi_over_l)
        cn, ce = np.cos(an), np.cos(ae)
        f = cn[:, :, None] * ce[:, None, :] / self.h
        if not gradient:
            return f
        sn, se = -np.sin(an) * self._k_pi_over_l, -np.sin(ae) * self._k_pi_over_l
        dfn = sn[:, :, None] * ce[:, None, :] / self.h
        dfe = cn[:, :, None] * se[:, None, :] / self.h
        return f, dfn, dfe

    def trajectory_coefficients(self, north_m, east_m) -> np.ndarray:
        """``c_k``: the mean of ``F_k`` over the trajectory's points."""
        return self.evaluate(north_m, east_m).mean(axis=0)

    def ergodic_metric(self, c_k: np.ndarray, phi_k: np.ndarray) -> float:
        """``E = sum_k Lambda_k (c_k - phi_k)^2``."""
        return float((self.weights * (c_k - phi_k) ** 2).sum())
