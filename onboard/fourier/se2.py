"""Fourier basis on SE(2) (position and heading) for FOV maps (docs/conventions.md §5).

The SE(2) harmonics of Chirikjian and Kyatkin (section 10.3) are matrix elements of the
group's unitary representations: a heading harmonic times a position factor
``e^{i l psi} J_l(p r)``, ``(r, psi)`` the polar coordinates of the position, in which the
polar angle's order equals the Bessel order ``l`` (by Jacobi-Anger these are the angular
components of plane waves of wavenumber ``p``). ErgodicControl.jl pairs the polar angle with
the other index and its reconstructions are poor; we keep the pairing of the representation.

The continuous radial frequency ``p`` must be sampled. We sample it at the Bessel zeros,
``p = j_{|l|,s} / R``, which makes the position factors an orthogonal (Fourier-Bessel) basis
on the disc of radius ``R`` around the field centre; the field lies inside the disc and the map
is zero outside the field. So

    F_{q,l,s}(x, z) = e^{i q z} e^{i l psi} J_{|l|}(j_{|l|,s} r / R) / h_{l,s},
    h_{l,s}^2 = 4 pi^2 (R^2 / 2) J_{|l|+1}(j_{|l|,s})^2,

with heading frequency ``q`` and order ``l`` in ``-K..K`` and radial index ``s`` in ``1..K``:
``(2K+1)^2 K`` functions (20 825 at K = 17), orthonormal on the disc times the circle.

- Origin and angles: ``r``, ``psi`` from the field centre, ``psi = atan2(east, north)`` (east of
  north, as bearings), ``z`` the heading in radians clockwise from north.
- Symmetry: ``F_{-q,-l,s} = conj(F_{q,l,s})``, so a real map's coefficients obey
  ``phi_{-q,-l,s} = conj(phi_{q,l,s})`` and reconstructions are real.
- Coefficients of a map given as a distribution over states: ``phi_k = sum phi conj(F_k)``,
  a complex array of shape ``(2K+1, 2K+1, K)`` indexed ``[q + K, l + K, s - 1]``.
- Reconstruction: ``phi~ = c^2 dz sum_k phi_k F_k`` (``dz = 2 pi / H``), the L2 projection onto
  the span (up to the grid's quadrature error), so the error falls as ``K`` grows.
- Ergodic weights ``Lambda = (1 + q^2 + l^2 + s^2)^(-2)``.
- Cost: the heading sum is a real FFT along the 36 headings; then one complex matrix product of
  ``(K+1) x n^2`` by ``n^2 x (2K+1) K`` (about 8e6 complex multiply-adds at n = 28, K = 17);
  negative ``q`` follow from the symmetry.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.special import jn_zeros, jv

from onboard.geometry import Grid


class Se2Basis:
    """SE(2) Fourier-Bessel basis for a grid with ``H`` headings; ``K`` = ``order``."""

    def __init__(self, grid: Grid, order: int = 17, radius_m: float | None = None):
        if not 1 <= order < grid.headings // 2:
            raise ValueError(f"SE(2) order K must be in [1, H/2), got {order!r}")
        self.grid = grid
        self.order = order
        # The smallest disc around the centre that contains the field (a larger one measured
        # no better: D(phi || phi~) within 3 % for R up to 1.2 times this).
        self.radius_m = radius_m if radius_m is not None else grid.size_m / math.sqrt(2)
        if self.radius_m < grid.size_m / math.sqrt(2):
            raise ValueError(f"SE(2) radius {self.radius_m} m does not contain the field")
        K = order
        self.l_values = np.arange(-K, K + 1)
        self.q_values = np.arange(-K, K + 1)
        # zeros[l, s-1] = j_{l, s} for l = 0..K
        self.zeros = np.stack([jn_zeros(l, K) for l in range(K + 1)])
        absl = np.abs(self.l_values)
        self.wavenumber = self.zeros[absl] / self.radius_m  # (2K+1, K), rad/m
        j_next = jv(absl[:, None] + 1, self.zeros[absl])
        self.h = np.sqrt(4 * math.pi**2 * self.radius_m**2 / 2 * j_next**2)  # (2K+1, K)
        q, l, s = np.meshgrid(self.q_values, self.l_values, np.arange(1, K + 1), indexing="ij")
        self.weights = (1.0 + q**2 + l**2 + s**2) ** -2.0
        north, east = grid.centres_ne_m
        # Position factors at the cell centres, (n*n, (2K+1)*K), divided by h.
        self._pos = self.position_factors(north.ravel(), east.ravel())
        self._pos_conj = np.conj(self._pos)
        self._volume = grid.cell_m**2 * (2 * math.pi / grid.headings)

    @property
    def shape(self) -> tuple[int, int, int]:
        K = self.order
        return (2 * K + 1, 2 * K + 1, K)

    def _polar(self, north_m, east_m):
        c = self.grid.size_m / 2.0
        dn = np.asarray(north_m, dtype=float) - c
        de = np.asarray(east_m, dtype=float) - c
        return np.hypot(dn, de), np.arctan2(de, dn)

    def position_factors(self, north_m, east_m) -> np.ndarray:
        """``e^{i l psi} J_|l|(k_ls r) / h_ls`` at points, shape (T, (2K+1) * K)."""
        r, psi = self._polar(north_m, east_m)
        absl = np.abs(self.l_values)
        bessel = jv(absl[None, :, None], self.wavenumber[None] * r[:, None, None])
        phase = np.exp(1j * self.l_values[None, :, None] * psi[:, None, None])
        return (phase * bessel / self.h[None]).reshape(r.size, -1)

    def coefficients(self, phi: np.ndarray) -> np.ndarray:
        """``phi_k = sum_states phi conj(F_k)`` of a map (n, n, H) given as a distribution."""
        n, H, K = self.grid.n, self.grid.headings, self.order
        if phi.shape != (n, n, H):
            raise ValueError(f"FOV map must have shape {(n, n, H)}, got {phi.shape}")
        # sum_z phi(x, z) e^{-i q z} for q = 0..K: a real FFT along the headings.
        heading_dft = np.fft.rfft(phi.reshape(n * n, H), axis=1)[:, : K + 1]
        pos = (heading_dft.T @ self._pos_conj).reshape(K + 1, 2 * K + 1, K)
        coef = np.empty(self.shape, dtype=complex)
        coef[K:] = pos
        # phi_{-q,-l,s} = conj(phi_{q,l,s}); reversing the l axis maps l -> -l.
        coef[:K] = np.conj(pos[1:][::-1, ::-1])
        return coef

    def reconstruct(self, coef: np.ndarray) -> np.ndarray:
        """``phi~ = c^2 dz sum_k phi_k F_k``, real, shape (n, n, H); may go negative."""
        n, H, K = self.grid.n, self.grid.headings, self.order
        if coef.shape != self.shape:
            raise ValueError(f"SE(2) coefficients must have shape {self.shape}, got {coef.shape}")
        # G_q(x) = sum_{l,s} phi_{q,l,s} F_ls(x) for q >= 0; G_{-q} = conj(G_q).
        g = coef[K:].reshape(K + 1, -1) @ self._pos.T  # (K+1, n*n)
        spectrum = np.zeros((n * n, H // 2 + 1), dtype=complex)
        spectrum[:, : K + 1] = g.T
        # sum_q G_q e^{i q z_k} = H * irfft(G_0..G_K) on the H headings.
        return (H * np.fft.irfft(spectrum, n=H, axis=1) * self._volume).reshape(n, n, H)

    def evaluate(self, north_m, east_m, yaw_rad) -> np.ndarray:
        """``F_k`` at states, shape (T, 2K+1, 2K+1, K)."""
        pos = self.position_factors(north_m, east_m).reshape(-1, 1, 2 * self.order + 1, self.order)
        heading = np.exp(1j * np.outer(np.asarray(yaw_rad, dtype=float), self.q_values))
        return heading[:, :, None, None] * pos

    def trajectory_coefficients(self, north_m, east_m, yaw_rad) -> np.ndarray:
        """``c_k``: the mean of ``conj(F_k)`` over the trajectory's states (as ``phi_k``)."""
        return np.conj(self.evaluate(north_m, east_m, yaw_rad)).mean(axis=0)

    def ergodic_metric(self, c_k: np.ndarray, phi_k: np.ndarray) -> float:
        """``E = sum_k Lambda_k |c_k - phi_k|^2``."""
        return float((self.weights * np.abs(c_k - phi_k) ** 2).sum())
