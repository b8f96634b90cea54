"""Ergodic objectives over a planned trajectory, with analytic gradients (docs/conventions.md §5).

The trajectory's coefficients are the mean of the basis over its states, past and planned:
``c_k = (S_k + sum_t F_k(x_t)) / N`` where ``S_k`` sums (with forgetting weights) the basis over
the states already flown and ``N`` is the total weight. The objective is the ergodic metric
against the map's coefficients ``phi_k``, ``E = sum_k Lambda_k |c_k - phi_k|^2``. Each objective
returns ``E`` and ``dE/d(state_t)`` for every planned state.

R^2 (bearing): states ``(north_m, east_m)``;
``dE/dx_t = (2/N) sum_k Lambda_k (c_k - phi_k) dF_k/dx``.

SE(2) (FOV): states ``(north_m, east_m, yaw_rad)``. ``F_{q,l,s}(x, z) = e^{iqz} P_{ls}(x)`` and
the coefficients are means of ``conj(F)``. By the conjugate symmetry
``phi_{-q,-l,s} = conj(phi_{q,l,s})`` only ``q >= 0`` is kept, the ``q > 0`` terms counted twice.
With ``D = w_q Lambda (c - phi)``: ``dE/dx_t = (2/N) Re sum_k D_k e^{iqz_t} dP_k/dx`` and
``dE/dz_t = (2/N) Re sum_k D_k iq e^{iqz_t} P_k``.

An optional information-seeking term subtracts ``info_weight`` times the mean, over the planned
states, of the map reconstructed from its coefficients divided by its uniform level (1 on a flat
map): a pull toward the peaks that the low-order-weighted ergodic metric alone spreads out. It is
linear in ``F_k(x_t)``, so its gradient folds into ``D``. Objectives return
``J = E / E_0 - info_weight * mean_t ratio(x_t)`` (``E_0 = sum Lambda |phi|^2``).

The position factors ``P_ls(x) = e^{il psi} J_|l|(j_ls r / R) / h_ls`` need Bessel functions, which
scipy evaluates at about a microsecond each: far too slow for 600 functions at every state of
every optimiser iteration. ``RadialTable`` tabulates ``J_|l|(k r) / h`` and its derivative on a
lattice in ``r`` and interpolates with cubic Hermite polynomials (error below 1e-5 of the peak at
``dr = 0.25 m``; tested against scipy), whose derivative is exactly the interpolant's.
"""

from __future__ import annotations

import weakref

import numpy as np
from scipy.special import jv, jvp

from onboard.fourier import CosineBasis, Se2Basis


class RadialTable:
    """Cubic-Hermite tables of ``J_|l|(k_ls r) / h_ls`` and ``d/dr`` for an ``Se2Basis``."""

    def __init__(self, basis: Se2Basis, dr_m: float = 0.25):
        self.basis = basis
        self.dr_m = float(dr_m)
        K = basis.order
        self.l_values = basis.l_values  # (2K+1,)
        absl = np.abs(basis.l_values)[:, None]
        k = basis.wavenumber  # (2K+1, K), rad/m
        # The field's corners sit at r = R; one extra interval keeps the lookup in range.
        r = np.arange(int(np.ceil(basis.radius_m / self.dr_m)) + 2) * self.dr_m
        rk = r[:, None, None] * k[None]
        self.value = (jv(absl[None], rk) / basis.h[None]).reshape(r.size, -1)  # (Nr, (2K+1) K)
        self.slope = (k[None] * jvp(absl[None], rk) / basis.h[None]).reshape(r.size, -1)
        self._l_cols = np.repeat(basis.l_values, K).astype(float)  # l of every column
        self.size = r.size
        # Row i holds [v_i, dr s_i, v_{i+1}, dr s_{i+1}]: one gather per lookup.
        v, s = self.value, self.slope * self.dr_m
        self._rows = np.stack([v[:-1], s[:-1], v[1:], s[1:]], axis=1)  # (Nr-1, 4, cols)

    def radial(self, r_m: np.ndarray, derivative: bool = True):
        """Interpolated ``J / h`` (and ``d(J / h)/dr``) at radii ``r_m`` (T,), each (T, cols)."""
        x = np.clip(np.asarray(r_m, dtype=float) / self.dr_m, 0.0, self.size - 1.000001)
        i = x.astype(int)
        u = x - i
        u2, u3 = u * u, u * u * u
        w = [np.stack([2 * u3 - 3 * u2 + 1, u3 - 2 * u2 + u, -2 * u3 + 3 * u2, u3 - u2], axis=1)]
        if derivative:
            # d/du of the Hermite basis, then du/dr = 1/dr.
            d = np.stack([6 * u2 - 6 * u, 3 * u2 - 4 * u + 1, -6 * u2 + 6 * u, 3 * u2 - 2 * u], 1)
            w.append(d / self.dr_m)
        out = np.matmul(np.stack(w, axis=1), self._rows[i])  # (T, 1 or 2, cols)
        if derivative:
            return out[:, 0], out[:, 1]
        return out[:, 0]

    def position_factors(self, north_m, east_m, gradient: bool = False):
        """``P_ls`` at points, (T, (2K+1) K) complex; with ``gradient`` also dP/dn, dP/de."""
        r, psi = self.basis._polar(north_m, east_m)
        K = self.basis.order
        phase = np.repeat(np.exp(1j * np.outer(psi, self.l_values)), K, axis=1)
        if not gradient:
            return phase * self.radial(r, derivative=False)
        val, der = self.radial(r)
        p = phase * val
        # r = |x - centre|, psi = atan2(de, dn): dr/dn = dn/r, dr/de = de/r,
        # dpsi/dn = -de/r^2, dpsi/de = dn/r^2.
        rs = np.maximum(r, 1e-9)[:, None]
        c = self.basis.grid.size_m / 2.0
        un = (np.asarray(north_m, dtype=float) - c)[:, None] / rs
        ue = (np.asarray(east_m, dtype=float) - c)[:, None] / rs
        il_over_r = 1j * self._l_cols[None] * val / rs
        dpn = phase * (der * un - il_over_r * ue)
        dpe = phase * (der * ue + il_over_r * un)
        return p, dpn, dpe


_TABLES: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def radial_table(basis: Se2Basis, dr_m: float = 0.25) -> RadialTable:
    """The ``RadialTable`` of a basis, built once per basis object (about 3e5 Bessel values)."""
    table = _TABLES.get(basis)
    if table is None or table.dr_m != dr_m:
        table = _TABLES[basis] = RadialTable(basis, dr_m)
    return table


class R2Objective:
    """Ergodic metric on the R^2 cosine basis for a bearing-sensor trajectory."""

    dims = 2

    def __init__(self, basis: CosineBasis, phi_k: np.ndarray, info_weight: float = 0.0):
        self.basis = basis
        self.info_weight = float(info_weight)
        # Reconstructed map over its uniform level: L^2 sum_k phi_k F_k(x) (1 where flat).
        self._ratio = basis.grid.size_m**2
        self.phi = np.asarray(phi_k, dtype=float)
        if self.phi.shape != basis.shape:
            raise ValueError(
                f"R^2 coefficients must have shape {basis.shape}, got {self.phi.shape}"
            )
        self.weights = basis.weights
        self.scale = float((self.weights * self.phi**2).sum())  # E of a trajectory with c = 0
        self.past_sum = np.zeros(basis.shape)
        self.past_weight = 0.0

    def set_past(self, states: np.ndarray, weights: np.ndarray) -> None:
        """States already flown, (P, 2) or wider, with forgetting weights (P,)."""
        if len(states) == 0:
            self.past_sum = np.zeros(self.basis.shape)
            self.past_weight = 0.0
            return
        f = self.basis.evaluate(states[:, 0], states[:, 1])
        self.past_sum = np.tensordot(weights, f, axes=1)
        self.past_weight = float(np.sum(weights))

    def coefficients(self, states: np.ndarray) -> np.ndarray:
        f = self.basis.evaluate(states[:, 0], states[:, 1])
        return (self.past_sum + f.sum(axis=0)) / (self.past_weight + len(states))

    def info_ratio(self, states: np.ndarray) -> np.ndarray:
        """The map reconstructed at the states over its uniform level, (T,)."""
        f = self.basis.evaluate(states[:, 0], states[:, 1])
        return self._ratio * np.tensordot(f, self.phi, axes=2)

    def value(self, states: np.ndarray) -> float:
        """``J = E / E_0 - info_weight * mean_t ratio(x_t)``."""
        e = self.basis.ergodic_metric(self.coefficients(states), self.phi)
        return e / self.scale - self.info_weight * float(self.info_ratio(states).mean())

    def value_grad(self, states: np.ndarray):
        """``J`` and ``dJ/d(north, east)``, shape (T, 2)."""
        T = len(states)
        f, dfn, dfe = self.basis.evaluate(states[:, 0], states[:, 1], gradient=True)
        n_total = self.past_weight + T
        c = (self.past_sum + f.sum(axis=0)) / n_total
        d = self.weights * (c - self.phi)
        e = float((d * (c - self.phi)).sum())
        ratio = self._ratio * np.tensordot(f, self.phi, axes=2)
        j = e / self.scale - self.info_weight * float(ratio.mean())
        # Both terms are linear in F_k(x_t): one effective coefficient array.
        d_eff = 2.0 / (n_total * self.scale) * d - self.info_weight * self._ratio / T * self.phi
        g = np.empty((T, 2))
        g[:, 0] = np.tensordot(dfn, d_eff, axes=2)
        g[:, 1] = np.tensordot(dfe, d_eff, axes=2)
        return j, g


class Se2Objective:
    """Ergodic metric on the SE(2) Fourier-Bessel basis (half spectrum ``q >= 0``)."""

    dims = 3

    def __init__(self, table: RadialTable, phi_k: np.ndarray, info_weight: float = 0.0):
        basis = table.basis
        self.table = table
        self.info_weight = float(info_weight)
        # Reconstruction over its uniform level: (L^2 2 pi) sum_k phi_k F_k(x, z).
        self._ratio = basis.grid.size_m**2 * 2.0 * np.pi
        K = basis.order
        phi_k = np.asarray(phi_k)
        if phi_k.shape != basis.shape:
            raise ValueError(f"SE(2) coefficients must have shape {basis.shape}, got {phi_k.shape}")
        self.q = np.arange(K + 1)
        self.phi = phi_k[K:].reshape(K + 1, -1)  # (K+1, (2K+1) K)
        self._w_q = np.where(self.q == 0, 1.0, 2.0)
        self.weights = self._w_q[:, None] * basis.weights[K:].reshape(K + 1, -1)
        self.scale = float((self.weights * np.abs(self.phi) ** 2).sum())
        self.past_sum = np.zeros_like(self.phi)
        self.past_weight = 0.0

    def _heading(self, yaw_rad):
        return np.exp(1j * np.outer(yaw_rad, self.q))  # (T, K+1)

    def set_past(self, states: np.ndarray, weights: np.ndarray) -> None:
        if len(states) == 0:
            self.past_sum = np.zeros_like(self.phi)
            self.past_weight = 0.0
            return
        p = self.table.position_factors(states[:, 0], states[:, 1])
        hq = self._heading(states[:, 2])
        self.past_sum = np.conj((hq * weights[:, None]).T @ p)
        self.past_weight = float(np.sum(weights))

    def coefficients(self, states: np.ndarray) -> np.ndarray:
        """Half-spectrum trajectory coefficients, (K+1, (2K+1) K), past included."""
        p = self.table.position_factors(states[:, 0], states[:, 1])
        hq = self._heading(states[:, 2])
        return (self.past_sum + np.conj(hq.T @ p)) / (self.past_weight + len(states))

    def _ratio_from(self, hq: np.ndarray, p: np.ndarray) -> np.ndarray:
        # phi~ = Re sum_{q >= 0} w_q phi_k F_k by the conjugate symmetry.
        return self._ratio * (((hq * self._w_q) @ self.phi) * p).real.sum(axis=1)

    def info_ratio(self, states: np.ndarray) -> np.ndarray:
        """The map reconstructed at the states over its uniform level, (T,)."""
        p = self.table.position_factors(states[:, 0], states[:, 1])
        return self._ratio_from(self._heading(states[:, 2]), p)

    def value(self, states: np.ndarray) -> float:
        """``J = E / E_0 - info_weight * mean_t ratio(x_t, z_t)``."""
        p = self.table.position_factors(states[:, 0], states[:, 1])
        hq = self._heading(states[:, 2])
        diff = (self.past_sum + np.conj(hq.T @ p)) / (self.past_weight + len(states)) - self.phi
        e = float((self.weights * (diff.real**2 + diff.imag**2)).sum())
        if self.info_weight == 0.0:
            return e / self.scale
        return e / self.scale - self.info_weight * float(self._ratio_from(hq, p).mean())

    def value_grad(self, states: np.ndarray):
        """``J`` and ``dJ/d(north, east, yaw_rad)``, shape (T, 3)."""
        table = self.table
        T, L = len(states), len(table.l_values)
        r, psi = table.basis._polar(states[:, 0], states[:, 1])
        val, der = table.radial(r)  # (T, (2K+1) K) real
        phase = np.exp(1j * np.outer(psi, table.l_values))[:, :, None]  # (T, 2K+1, 1)
        p = (phase * val.reshape(T, L, -1)).reshape(T, -1)
        hq = self._heading(states[:, 2])
        n_total = self.past_weight + T
        diff = (self.past_sum + np.conj(hq.T @ p)) / n_total - self.phi
        d = self.weights * diff
        e = float((d.real * diff.real + d.imag * diff.imag).sum())
        j = e / self.scale
        d = 2.0 / (n_total * self.scale) * d
        if self.info_weight != 0.0:
            j -= self.info_weight * float(self._ratio_from(hq, p).mean())
            # Both terms are linear in F_k(x_t): one effective coefficient array.
            d = d - self.info_weight * self._ratio / T * self._w_q[:, None] * self.phi
        # a_t = sum_q D e^{iqz_t}; with P = e^{il psi} R(r),
        # dP/dx = e^{il psi} (R' dr/dx + il R dpsi/dx).
        ap = (hq @ d).reshape(T, L, -1) * phase
        x = (ap.real.reshape(T, -1) * der).sum(axis=1)  # Re sum a e^{il psi} R'
        y = -(ap.imag.reshape(T, -1) * (table._l_cols * val)).sum(
            axis=1
        )  # Re sum a e^{il psi} il R
        az = ((hq * (1j * self.q)) @ d) * p
        rs = np.maximum(r, 1e-9)
        c = table.basis.grid.size_m / 2.0
        un, ue = (states[:, 0] - c) / rs, (states[:, 1] - c) / rs
        g = np.empty((T, 3))
        g[:, 0] = un * x - ue * y / rs
        g[:, 1] = ue * x + un * y / rs
        g[:, 2] = az.real.sum(axis=1)
        return j, g
