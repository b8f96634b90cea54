"""Sensor models (docs/conventions.md §2): one object per modality for filtering, maps and
simulation.

Every consumer (filter, exact maps, training data, simulated payload) reads the sensor
parameters from these objects, never from copies.

- ``BearingSensor``: a beam-steered antenna reporting ``z = beta + w``, ``w ~ N(0, sigma^2)``.
  The filter uses the wrapped-Gaussian density; mutual information uses ``bins`` bins of
  Gaussian mass.
- ``FovSensor``: forward and aft directional antennas; ``z = 1`` when the forward strength
  exceeds the aft one. ``P(z = 1)`` is ``p_front`` within ``front_deg`` of the nose,
  ``p_back`` beyond ``back_deg``, ``p_side`` in between.
- ``RssiSensor``: an omnidirectional antenna's received strength, log-distance path loss
  ``z = P0 - 10 n log10(max(d, d_min) / 1 m) + w`` with the transmit power ``P0`` unknown.

``hypotheses()`` gives the variants of a sensor that the filter carries side by side for the
whole search: an unknown shared by every reading (RSSI's ``P0``, one variant per level of its
prior; a bearing sensor's heading error, one per ``heading_offsets_deg``, none by default)
must be a persistent hypothesis, not marginalised afresh at each reading. The FOV sensor has
none: ``(self,)``.

At zero offset (sensor on the target) the bearing is undefined: the bearing model is uniform and
the FOV model gives ``p_side``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np
from scipy.special import log_ndtr, logsumexp, ndtr, ndtri

from onboard.geometry import Grid, bearing_deg, wrap_deg

# Offsets closer than this (metres) count as co-located.
COLOCATED_M = 1e-9
# A FOV square seen from within this many of its sides spans a wide angle: its sector
# fractions are read at FOV_NEAR_POINTS x FOV_NEAR_POINTS points, not 2 x 2.
FOV_NEAR_SIDES = 4.0
FOV_NEAR_POINTS = 8
# Standard units beyond which a Gaussian's tail, Phi(-8.5) = 9.5e-18, is below double rounding.
GAUSS_TAIL = 8.5


@dataclass(frozen=True)
class Pose:
    """Sensor pose in the local NED frame: metres and degrees (yaw clockwise from north)."""

    north_m: float
    east_m: float
    yaw_deg: float = 0.0


def _bearings_to(pose: Pose, north, east) -> tuple[np.ndarray, np.ndarray]:
    """Bearing (deg) from the pose to each point and a co-location mask, the points' shape."""
    beta = bearing_deg(pose.north_m, pose.east_m, north, east)
    colocated = np.hypot(north - pose.north_m, east - pose.east_m) < COLOCATED_M
    return beta, colocated


def _offset_bearings(grid: Grid) -> tuple[np.ndarray, np.ndarray]:
    """Bearing (deg) of every target-minus-sensor offset and the zero-offset mask, (2n-1, 2n-1)."""
    di, dj = grid.offsets_cells
    beta = bearing_deg(0.0, 0.0, di.astype(float), dj.astype(float))
    return beta, (di == 0) & (dj == 0)


@dataclass(frozen=True)
class BearingSensor:
    """Beam-steered bearing sensor; ``sigma_deg`` is the noise standard deviation in degrees.

    ``heading_offsets_deg``: the vehicle heading's possible errors (a compass bias shifts every
    bearing made absolute with it alike), each a persistent hypothesis of the filter; ``(0,)``
    trusts the heading. ``offset_deg``: a known error (a reading is the true bearing plus it,
    plus noise), to which each hypothesis adds its own.
    """

    sigma_deg: float = 10.0
    bins: int = 36
    modality: Literal["bearing"] = "bearing"
    heading_offsets_deg: tuple[float, ...] = (0.0,)
    offset_deg: float = 0.0

    def __post_init__(self):
        if not (math.isfinite(self.sigma_deg) and 0.0 < self.sigma_deg <= 90.0):
            raise ValueError(f"bearing sigma_deg must be in (0, 90], got {self.sigma_deg!r}")
        if int(self.bins) != self.bins or self.bins < 4:
            raise ValueError(f"bearing bins must be an integer >= 4, got {self.bins!r}")
        offsets = self.heading_offsets_deg
        if not offsets or any(not (isinstance(o, (int, float)) and math.isfinite(o)
                                   and abs(o) <= 45.0) for o in (*offsets, self.offset_deg)):
            raise ValueError("bearing heading_offsets_deg and offset_deg must be angles within "
                             f"45 degrees, got {offsets!r} and {self.offset_deg!r}")

    @property
    def sigma_rad(self) -> float:
        return math.radians(self.sigma_deg)

    @property
    def bin_width_deg(self) -> float:
        return 360.0 / self.bins

    # -- continuous likelihood (filter) -------------------------------------------------------

    def density(self, z_deg: float, beta_deg, colocated=None, sigma_deg=None) -> np.ndarray:
        """Wrapped-Gaussian density of ``z`` given true bearing(s) ``beta``, per degree.

        ``sigma_deg`` (broadcast with ``beta``) replaces the sensor's own. The wrap sum runs
        over enough periods to be exact to double precision for sigma <= 120. Co-located
        entries get the uniform density ``1 / 360``.
        """
        d = wrap_deg(np.asarray(z_deg, dtype=float) - np.asarray(beta_deg, dtype=float))
        s = self.sigma_deg if sigma_deg is None else np.asarray(sigma_deg, dtype=float)
        d, s = np.broadcast_arrays(d, s)
        # |d| <= 180: the periods -1..1 hold all but e^-81 of the smallest term for sigma <= 40;
        # wider ones take -3..3.
        total = sum(np.exp(-0.5 * ((d + 360.0 * k) / s) ** 2) for k in (-1, 0, 1))
        wide = s > 40.0
        if np.any(wide):
            dw, sw = d[wide], s[wide]
            total = np.array(total, dtype=float)
            total[wide] += sum(np.exp(-0.5 * ((dw + 360.0 * k) / sw) ** 2) for k in (-3, -2, 2, 3))
        dens = total / (s * math.sqrt(2 * math.pi))
        if colocated is not None:
            dens = np.where(colocated, 1.0 / 360.0, dens)
        return dens

    def log_likelihood(self, z_deg: float, pose: Pose, grid: Grid) -> np.ndarray:
        """``log p(z | pose, target cell)`` for every target cell, shape ``(n, n)``."""
        return self.log_likelihood_at(z_deg, pose, *grid.centres_ne_m)

    def log_likelihood_at(self, z_deg: float, pose: Pose, north, east) -> np.ndarray:
        """``log p(z | pose, target at (north, east))`` for arrays of target positions."""
        z = self.validate(z_deg) - self.offset_deg
        beta, colocated = _bearings_to(pose, north, east)
        return np.log(self.density(z, beta, colocated))

    def log_likelihood_square(self, z_deg: float, pose: Pose, north, east, size_m) -> np.ndarray:
        """``log p(z | pose, target spread evenly over the square of side size_m centred at
        (north, east))``, approximately: the square's own angular spread, ``size / (sqrt(12)
        d)`` radians at distance ``d``, is added in quadrature to the noise (sigma at most 120
        degrees; a pose inside a square reads it as uniform)."""
        return self.log_likelihood_view(z_deg, self.square_view(pose, north, east, size_m))

    @staticmethod
    def square_view(pose: Pose, north, east, size_m) -> tuple:
        """What ``log_likelihood_view`` needs of the squares seen from a pose, shared by every
        noise level: the bearings, the squares read as uniform, their angular spreads."""
        beta, colocated = _bearings_to(pose, north, east)
        d = np.hypot(np.asarray(north) - pose.north_m, np.asarray(east) - pose.east_m)
        size = np.asarray(size_m, dtype=float)
        spread = np.degrees(size / (math.sqrt(12.0) * np.maximum(d, 1e-9)))
        return beta, colocated | (d < 0.5 * size), spread

    def log_likelihood_view(self, z_deg: float, view: tuple) -> np.ndarray:
        z = self.validate(z_deg) - self.offset_deg
        beta, uniform, spread = view
        sigma = np.minimum(np.hypot(self.sigma_deg, spread), 120.0)
        return np.log(self.density(z, beta, uniform, sigma))

    def log_uniform(self) -> float:
        """Log-density of a reading that carries no information: uniform over 360 degrees."""
        return -math.log(360.0)

    def noisier(self, level: float) -> BearingSensor:
        """The same sensor with ``level`` times the noise (sigma capped at 90 degrees)."""
        return replace(self, sigma_deg=min(self.sigma_deg * level, 90.0))

    def hypotheses(self) -> tuple[BearingSensor, ...]:
        """The persistent variants the filter carries: one per heading offset."""
        if self.heading_offsets_deg == (0.0,):
            return (self,)
        return tuple(replace(self, offset_deg=self.offset_deg + float(o),
                             heading_offsets_deg=(0.0,)) for o in self.heading_offsets_deg)

    # -- discretised measurement (mutual information) -----------------------------------------

    def bin_probabilities(self, beta_deg) -> np.ndarray:
        """``P(bin m | beta)``, bins centred on ``m * 360 / bins``; shape ``beta.shape + (bins,)``.

        Gaussian mass of each bin, ``Phi((d + w/2)/sigma) - Phi((d - w/2)/sigma)`` with
        ``d = wrap(beta - m w)``, each row renormalised to sum to 1 (docs/conventions.md §2).
        """
        beta = np.asarray(beta_deg, dtype=float)[..., None]
        centres = np.arange(self.bins) * self.bin_width_deg
        d = wrap_deg(beta - centres)
        half = 0.5 * self.bin_width_deg
        p = ndtr((d + half) / self.sigma_deg) - ndtr((d - half) / self.sigma_deg)
        return p / p.sum(axis=-1, keepdims=True)

    def offset_kernels(self, grid: Grid) -> np.ndarray:
        """``P(bin m | offset)`` over target-minus-sensor offsets, shape ``(bins, 2n-1, 2n-1)``."""
        beta, zero = _offset_bearings(grid)
        p = self.bin_probabilities(beta)
        p[zero] = 1.0 / self.bins
        return np.moveaxis(p, -1, 0)

    def bin_of(self, z_deg: float) -> int:
        """Index of the bin containing a bearing in degrees."""
        return int(round(float(np.mod(z_deg, 360.0)) / self.bin_width_deg)) % self.bins

    # -- simulation ---------------------------------------------------------------------------

    def sample(self, pose: Pose, target_ne_m: tuple[float, float], rng: np.random.Generator):
        """Draw a bearing measurement in [0, 360) degrees from the pose to the target."""
        if math.hypot(target_ne_m[0] - pose.north_m, target_ne_m[1] - pose.east_m) < COLOCATED_M:
            return float(rng.uniform(0.0, 360.0))
        beta = bearing_deg(pose.north_m, pose.east_m, *target_ne_m) + self.offset_deg
        return float(np.mod(beta + rng.normal(0.0, self.sigma_deg), 360.0))

    @staticmethod
    def validate(z_deg) -> float:
        """A bearing reading must be a finite number in [0, 360) degrees."""
        try:
            z = float(z_deg)
        except (TypeError, ValueError):
            raise ValueError(f"bearing must be a number, got {z_deg!r}") from None
        if not math.isfinite(z) or not 0.0 <= z < 360.0:
            raise ValueError(f"bearing must be finite and in [0, 360) deg, got {z_deg!r}")
        return z

    def params(self) -> dict:
        return {"modality": self.modality, "sigma_deg": self.sigma_deg, "bins": self.bins}


@dataclass(frozen=True)
class FovSensor:
    """Forward/aft antenna pair; probabilities of ``z = 1`` by sector (paper eq. 6)."""

    p_front: float = 0.9
    p_side: float = 0.5
    p_back: float = 0.1
    front_deg: float = 60.0
    back_deg: float = 120.0
    modality: Literal["fov"] = "fov"

    def __post_init__(self):
        for name in ("p_front", "p_side", "p_back"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0.0 < v < 1.0):
                raise ValueError(f"fov {name} must be in (0, 1), got {v!r}")
        if not (0.0 < self.front_deg <= self.back_deg < 180.0):
            raise ValueError(
                f"fov limits need 0 < front_deg <= back_deg < 180, got "
                f"{self.front_deg!r} and {self.back_deg!r}"
            )

    @property
    def symmetric(self) -> bool:
        """True when the back sector of heading h is the front sector of heading h + 180."""
        return self.back_deg == 180.0 - self.front_deg

    def p_one(self, beta_deg, heading_deg, colocated=None) -> np.ndarray:
        """``P(z = 1)`` for bearing(s) ``beta`` and heading(s) ``heading``, broadcast."""
        rel = np.abs(wrap_deg(np.asarray(beta_deg, dtype=float) - heading_deg))
        p = np.where(
            rel <= self.front_deg,
            self.p_front,
            np.where(rel >= self.back_deg, self.p_back, self.p_side),
        )
        if colocated is not None:
            p = np.where(colocated, self.p_side, p)
        return p

    def log_likelihood(self, z: int, pose: Pose, grid: Grid) -> np.ndarray:
        """``log P(z | pose, target cell)`` for every target cell, shape ``(n, n)``."""
        return self.log_likelihood_at(z, pose, *grid.centres_ne_m)

    def log_likelihood_at(self, z: int, pose: Pose, north, east) -> np.ndarray:
        """``log P(z | pose, target at (north, east))`` for arrays of target positions."""
        z = self.validate(z)
        beta, colocated = _bearings_to(pose, north, east)
        p1 = self.p_one(beta, pose.yaw_deg, colocated)
        return np.log(p1 if z == 1 else 1.0 - p1)

    def log_likelihood_square(self, z: int, pose: Pose, north, east, size_m) -> np.ndarray:
        """``log P(z | pose, target spread evenly over the square of side size_m centred at
        (north, east))``: the mean of ``P`` over 2 x 2 points of the square, or over
        ``FOV_NEAR_POINTS`` x ``FOV_NEAR_POINTS`` points when the pose is within
        ``FOV_NEAR_SIDES`` sides of its centre."""
        return self.log_likelihood_view(z, self.square_view(pose, north, east, size_m))

    def square_view(self, pose: Pose, north, east, size_m) -> tuple:
        """What ``log_likelihood_view`` needs of the squares seen from a pose, shared by every
        noise level: the fractions of each square's points (as ``log_likelihood_square``
        takes them) in the front and in the back sector (co-located points are in neither)."""
        north, east, size = np.broadcast_arrays(*(np.asarray(a, dtype=float)
                                                  for a in (north, east, size_m)))
        front, back = self._sector_fractions(pose, north, east, size, 2)
        near = np.hypot(north - pose.north_m, east - pose.east_m) < FOV_NEAR_SIDES * size
        if np.any(near):
            front, back = np.array(front), np.array(back)
            front[near], back[near] = self._sector_fractions(pose, north[near], east[near],
                                                             size[near], FOV_NEAR_POINTS)
        return front, back

    def _sector_fractions(self, pose: Pose, north, east, size, points: int) -> tuple:
        """The fractions of each square's ``points`` x ``points`` points in the front and the
        back sector."""
        f = (np.arange(points) + 0.5) / points - 0.5
        fn, fe = (a.ravel()[:, None] for a in np.meshgrid(f, f, indexing="ij"))
        beta, colocated = _bearings_to(pose, north + fn * size, east + fe * size)
        rel = np.abs(wrap_deg(beta - pose.yaw_deg))
        front = ((rel <= self.front_deg) & ~colocated).mean(axis=0)
        back = ((rel >= self.back_deg) & ~colocated).mean(axis=0)
        return front, back

    def log_likelihood_view(self, z: int, view: tuple) -> np.ndarray:
        z = self.validate(z)
        front, back = view
        p1 = self.p_front * front + self.p_back * back + self.p_side * (1.0 - front - back)
        return np.log(p1 if z == 1 else 1.0 - p1)

    def log_uniform(self) -> float:
        """Log-probability of a reading that carries no information: a fair coin."""
        return -math.log(2.0)

    def noisier(self, level: float) -> FovSensor:
        """The same sectors with ``level`` times less contrast: each probability moves toward
        ``p_side`` by the factor ``1 / level``."""
        c = 1.0 / level
        return replace(self, p_front=self.p_side + c * (self.p_front - self.p_side),
                       p_back=self.p_side + c * (self.p_back - self.p_side))

    def hypotheses(self) -> tuple[FovSensor, ...]:
        """The persistent variants the filter carries: none beyond the sensor itself."""
        return (self,)

    def sector_kernels(self, grid: Grid) -> tuple[np.ndarray, np.ndarray]:
        """Indicator kernels of the front and back sectors per heading, each ``(H, 2n-1, 2n-1)``.

        The zero offset is in neither sector (it takes ``p_side``).
        """
        beta, zero = _offset_bearings(grid)
        rel = np.abs(wrap_deg(beta[None] - grid.headings_deg[:, None, None]))
        front = (rel <= self.front_deg) & ~zero
        back = (rel >= self.back_deg) & ~zero
        return front.astype(float), back.astype(float)

    @staticmethod
    def measurement_from_strengths(forward_dbm, aft_dbm) -> int:
        """Binary measurement from the two raw strengths: 1 when forward exceeds aft."""
        for name, v in (("forward_dbm", forward_dbm), ("aft_dbm", aft_dbm)):
            if not isinstance(v, (int, float, np.floating, np.integer)) or not math.isfinite(v):
                raise ValueError(f"{name} must be a finite number, got {v!r}")
            if not -200.0 <= v <= 30.0:
                raise ValueError(f"{name} must be in [-200, 30] dBm, got {v!r}")
        return int(forward_dbm > aft_dbm)

    def sample(self, pose: Pose, target_ne_m: tuple[float, float], rng: np.random.Generator) -> int:
        """Draw a binary measurement from the pose to the target."""
        colocated = (
            math.hypot(target_ne_m[0] - pose.north_m, target_ne_m[1] - pose.east_m) < COLOCATED_M
        )
        beta = bearing_deg(pose.north_m, pose.east_m, *target_ne_m)
        return int(rng.random() < float(self.p_one(beta, pose.yaw_deg, colocated)))

    @staticmethod
    def validate(z) -> int:
        if isinstance(z, (bool, np.bool_)):
            return int(z)
        if isinstance(z, (int, np.integer)) and z in (0, 1):
            return int(z)
        if isinstance(z, (float, np.floating)) and z in (0.0, 1.0):
            return int(z)
        raise ValueError(f"fov measurement must be 0 or 1, got {z!r}")

    def params(self) -> dict:
        return {
            "modality": self.modality,
            "p_front": self.p_front,
            "p_side": self.p_side,
            "p_back": self.p_back,
            "front_deg": self.front_deg,
            "back_deg": self.back_deg,
        }


def _mirrored(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(a, b)`` with ``Phi(b) - Phi(a) = Phi(hi) - Phi(lo)`` and ``a < 0`` or ``b <= 0``: an
    interval in the upper tail mirrored into the lower one, where ``Phi`` keeps its relative
    precision."""
    upper = lo > 0.0
    return np.where(upper, -hi, lo), np.where(upper, -lo, hi)


def gauss_mass(lo, hi) -> np.ndarray:
    """``Phi(hi) - Phi(lo)`` for ``lo <= hi`` (standard units), without cancellation in the
    upper tail."""
    a, b = _mirrored(*np.broadcast_arrays(np.asarray(lo, dtype=float),
                                          np.asarray(hi, dtype=float)))
    return ndtr(b) - ndtr(a)


def log_gauss_mass(lo, hi) -> np.ndarray:
    """``log(Phi(hi) - Phi(lo))`` for ``lo <= hi``, accurate far out in either tail. Where
    both ends lie beyond ``GAUSS_TAIL`` it is 0: the mass misses 1 by under 2e-17, below the
    rounding of anything it is added to (and the tails cost most of an RSSI update)."""
    lo, hi = np.broadcast_arrays(np.asarray(lo, dtype=float), np.asarray(hi, dtype=float))
    out = np.zeros(lo.shape)
    need = (lo > -GAUSS_TAIL) | (hi < GAUSS_TAIL)
    if not np.any(need):
        return out
    a, b = _mirrored(lo[need], hi[need])
    mass = ndtr(b) - ndtr(a)
    with np.errstate(divide="ignore"):
        value = np.log(mass)
    tiny = mass < 1e-250  # beyond ndtr's range: from the logarithms of the two ends
    if np.any(tiny):
        la, lb = log_ndtr(a[tiny]), log_ndtr(b[tiny])
        with np.errstate(divide="ignore"):
            value[tiny] = lb + np.log1p(-np.exp(la - lb))
    out[need] = value
    return out


@dataclass(frozen=True)
class RssiSensor:
    """Received strength of an omnidirectional antenna, in dBm (docs/conventions.md §2).

    ``z = P0 - 10 n log10(max(d, d_min_m) / 1 m) + w``, ``w ~ N(0, sigma_db^2)``: ``d`` the
    horizontal distance to the emitter (m), ``n`` = ``path_loss_exponent``, ``P0`` the
    transmit power as received at 1 m (dBm). Readings outside ``[z_min_dbm, z_max_dbm]`` are
    out of range (``validate`` raises), so the density of an accepted reading is that Gaussian
    truncated to the range: ``N(z; mu, s^2) / (Phi((z_max - mu) / s) - Phi((z_min - mu) / s))``
    with ``mu = P0 - L(d)``, ``L(d) = 10 n log10(max(d, d_min))``.

    ``P0`` is unknown: its prior is uniform over ``p0_levels`` levels from ``p0_min_dbm`` to
    ``p0_max_dbm`` (``p0_grid_dbm``). Every reading shares it, so the filter carries one
    variant per level for the whole search (``hypotheses``: each with ``p0_dbm`` fixed) and
    learns it. ``p0_dbm`` set fixes it (a transmitter of known power: one hypothesis). With it
    None a single reading's model is the mixture ``P(z | d) = sum_k pi_k P(z | d, P0_k)``,
    ``pi_k = 1 / K``: the likelihoods and the bins below use it.

    Mutual information: ``bins`` bins of width ``(z_max - z_min) / bins`` over the range, bin
    ``m`` holding the Gaussian mass of ``[z_min + m w, z_min + (m + 1) w]``, each ``P0``
    level's row renormalised to sum to 1 over the range, then mixed.

    ``true_p0_dbm``: the simulated emitter's power, read by ``sample`` only (None: the middle of
    the prior range); the filter and the maps never see it.
    """

    sigma_db: float = 4.0
    path_loss_exponent: float = 2.0
    d_min_m: float = 1.0
    z_min_dbm: float = -130.0
    z_max_dbm: float = -10.0
    p0_min_dbm: float = -60.0
    p0_max_dbm: float = -10.0
    p0_levels: int = 11
    p0_dbm: float | None = None
    true_p0_dbm: float | None = None
    bins: int = 30
    modality: Literal["rssi"] = "rssi"

    def __post_init__(self):
        for name in ("sigma_db", "path_loss_exponent", "d_min_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"rssi {name} must be a finite number > 0, got {v!r}")
        if not (math.isfinite(self.z_min_dbm) and math.isfinite(self.z_max_dbm)
                and self.z_min_dbm < self.z_max_dbm):
            raise ValueError(f"rssi range needs finite z_min_dbm < z_max_dbm, got "
                             f"{self.z_min_dbm!r} and {self.z_max_dbm!r}")
        if not (math.isfinite(self.p0_min_dbm) and math.isfinite(self.p0_max_dbm)
                and self.p0_min_dbm <= self.p0_max_dbm):
            raise ValueError(f"rssi prior needs finite p0_min_dbm <= p0_max_dbm, got "
                             f"{self.p0_min_dbm!r} and {self.p0_max_dbm!r}")
        if int(self.p0_levels) != self.p0_levels or self.p0_levels < 1:
            raise ValueError(f"rssi p0_levels must be an integer >= 1, got {self.p0_levels!r}")
        for name in ("p0_dbm", "true_p0_dbm"):
            v = getattr(self, name)
            if v is not None and not math.isfinite(v):
                raise ValueError(f"rssi {name} must be a finite number or null, got {v!r}")
        if int(self.bins) != self.bins or self.bins < 2:
            raise ValueError(f"rssi bins must be an integer >= 2, got {self.bins!r}")

    @property
    def p0_grid_dbm(self) -> np.ndarray:
        """The prior's levels of ``P0`` (dBm at 1 m), evenly from ``p0_min_dbm`` to
        ``p0_max_dbm`` (one level: the middle)."""
        if self.p0_levels == 1:
            return np.array([0.5 * (self.p0_min_dbm + self.p0_max_dbm)])
        return np.linspace(self.p0_min_dbm, self.p0_max_dbm, int(self.p0_levels))

    @property
    def p0s_dbm(self) -> np.ndarray:
        """The ``P0`` values this sensor's model mixes evenly: ``p0_dbm`` alone when fixed."""
        return self.p0_grid_dbm if self.p0_dbm is None else np.array([float(self.p0_dbm)])

    @property
    def bin_width_db(self) -> float:
        return (self.z_max_dbm - self.z_min_dbm) / self.bins

    def path_loss_db(self, distance_m) -> np.ndarray:
        """``L(d) = 10 n log10(max(d, d_min_m) / 1 m)``, dB."""
        d = np.maximum(np.asarray(distance_m, dtype=float), self.d_min_m)
        return 10.0 * self.path_loss_exponent * np.log10(d)

    # -- continuous likelihood (filter) -------------------------------------------------------

    def log_density(self, z_dbm: float, loss_db, sigma_db=None) -> np.ndarray:
        """``log p(z | L)`` per dB for path loss(es) ``loss_db``: the truncated Gaussian of
        the class docstring with ``mu = P0 - L``, mixed evenly over ``p0s_dbm``; ``sigma_db``
        (broadcast with ``loss_db``) replaces the sensor's own."""
        s = self.sigma_db if sigma_db is None else np.asarray(sigma_db, dtype=float)
        loss, s = np.broadcast_arrays(np.asarray(loss_db, dtype=float), s)
        mu = self.p0s_dbm.reshape((-1,) + (1,) * loss.ndim) - loss  # (K, ...)
        log_f = (-0.5 * ((z_dbm - mu) / s) ** 2 - np.log(s * math.sqrt(2.0 * math.pi))
                 - log_gauss_mass((self.z_min_dbm - mu) / s, (self.z_max_dbm - mu) / s))
        if log_f.shape[0] == 1:
            return log_f[0]
        return logsumexp(log_f, axis=0) - math.log(log_f.shape[0])

    def log_likelihood(self, z_dbm: float, pose: Pose, grid: Grid) -> np.ndarray:
        """``log p(z | pose, target cell)`` for every target cell, shape ``(n, n)``."""
        return self.log_likelihood_at(z_dbm, pose, *grid.centres_ne_m)

    def log_likelihood_at(self, z_dbm: float, pose: Pose, north, east) -> np.ndarray:
        """``log p(z | pose, target at (north, east))`` for arrays of target positions."""
        z = self.validate(z_dbm)
        d = np.hypot(np.asarray(north) - pose.north_m, np.asarray(east) - pose.east_m)
        return self.log_density(z, self.path_loss_db(d))

    def log_likelihood_square(self, z_dbm: float, pose: Pose, north, east, size_m) -> np.ndarray:
        """``log p(z | pose, target spread evenly over the square of side size_m centred at
        (north, east))``, approximately: the square's own spread of path loss is added in
        quadrature to the noise (``square_view``)."""
        return self.log_likelihood_view(z_dbm, self.square_view(pose, north, east, size_m))

    def square_view(self, pose: Pose, north, east, size_m) -> tuple:
        """What ``log_likelihood_view`` needs of the squares seen from a pose, shared by every
        noise level and ``P0`` hypothesis: the path loss to each centre and the square's spread
        of path loss, ``|dL/dd| size / sqrt(12) = 10 n size / (sqrt(12) ln(10) r)`` dB with
        ``r = max(d, d_min_m, size / 2)`` (the spread of a uniform square's points along any
        direction is ``size / sqrt(12)``; ``r`` keeps it finite at and inside the square)."""
        d = np.hypot(np.asarray(north) - pose.north_m, np.asarray(east) - pose.east_m)
        size = np.asarray(size_m, dtype=float)
        r = np.maximum(np.maximum(d, self.d_min_m), 0.5 * size)
        spread = 10.0 * self.path_loss_exponent * size / (math.sqrt(12.0) * math.log(10.0) * r)
        return self.path_loss_db(d), spread

    def log_likelihood_view(self, z_dbm: float, view: tuple) -> np.ndarray:
        z = self.validate(z_dbm)
        loss, spread = view
        return self.log_density(z, loss, np.hypot(self.sigma_db, spread))

    def log_uniform(self) -> float:
        """Log-density of a reading that carries no information: uniform over the range."""
        return -math.log(self.z_max_dbm - self.z_min_dbm)

    def noisier(self, level: float) -> RssiSensor:
        """The same sensor with ``level`` times the noise."""
        return replace(self, sigma_db=self.sigma_db * level)

    def hypotheses(self) -> tuple[RssiSensor, ...]:
        """One variant per ``P0`` level, each with its ``p0_dbm`` fixed (``(self,)`` when the
        power is known): the filter carries them for the whole search."""
        if self.p0_dbm is not None:
            return (self,)
        return tuple(replace(self, p0_dbm=float(p)) for p in self.p0_grid_dbm)

    # -- discretised measurement (mutual information) -----------------------------------------

    def bin_probabilities(self, distance_m) -> np.ndarray:
        """``P(bin m | d) = sum_k pi_k P(bin m | d, P0_k)``, shape ``d.shape + (bins,)``.

        ``P(bin m | d, P0) = (Phi((e_(m+1) - mu) / s) - Phi((e_m - mu) / s)) / total``,
        ``e_m = z_min + m w``, ``mu = P0 - L(d)``, ``total`` the row's sum (the mass in the
        range). A row whose mass underflows (``mu`` some 38 sigma beyond the range) is put on
        the end bin nearest to ``mu``: the limit of the truncated Gaussian.
        """
        d = np.asarray(distance_m, dtype=float)
        edges = self.z_min_dbm + np.arange(self.bins + 1) * self.bin_width_db
        mu = (self.p0s_dbm[:, None] - self.path_loss_db(d).ravel()[None, :])[..., None]
        u = (edges - mu) / self.sigma_db  # (K, points, bins + 1)
        p = gauss_mass(u[..., :-1], u[..., 1:])
        total = p.sum(axis=-1, keepdims=True)
        lost = total[..., 0] == 0.0
        if np.any(lost):
            end = np.where(mu[..., 0] < self.z_min_dbm, 0, self.bins - 1)
            p[lost, end[lost]] = 1.0
            total[lost] = 1.0
        p = (p / total).mean(axis=0)
        return p.reshape(d.shape + (self.bins,))

    def offset_kernels(self, grid: Grid) -> np.ndarray:
        """``P(bin m | offset)`` over target-minus-sensor offsets, shape ``(bins, 2n-1, 2n-1)``
        (distance ``c |offset|``; the zero offset is at ``d_min_m``)."""
        di, dj = grid.offsets_cells
        p = self.bin_probabilities(grid.cell_m * np.hypot(di, dj))
        return np.moveaxis(p, -1, 0)

    def bin_of(self, z_dbm: float) -> int:
        """Index of the bin containing a reading in dBm (the ends hold the range's limits)."""
        m = math.floor((float(z_dbm) - self.z_min_dbm) / self.bin_width_db)
        return int(min(max(m, 0), self.bins - 1))

    # -- simulation ---------------------------------------------------------------------------

    @property
    def simulated_p0_dbm(self) -> float:
        """The power ``sample`` transmits at: ``true_p0_dbm``, or the middle of the prior."""
        if self.true_p0_dbm is not None:
            return float(self.true_p0_dbm)
        return 0.5 * (self.p0_min_dbm + self.p0_max_dbm)

    def sample(self, pose: Pose, target_ne_m: tuple[float, float],
               rng: np.random.Generator) -> float:
        """Draw a reading in ``[z_min_dbm, z_max_dbm]`` from the pose with the emitter at
        ``target_ne_m`` transmitting ``simulated_p0_dbm``: the truncated Gaussian, by its
        inverse CDF (one uniform draw; mirrored in the upper tail for precision)."""
        d = math.hypot(target_ne_m[0] - pose.north_m, target_ne_m[1] - pose.east_m)
        mu = self.simulated_p0_dbm - float(self.path_loss_db(d))
        a, b = (self.z_min_dbm - mu) / self.sigma_db, (self.z_max_dbm - mu) / self.sigma_db
        if a > 0.0:
            x = -float(ndtri(rng.uniform(ndtr(-b), ndtr(-a))))
        else:
            x = float(ndtri(rng.uniform(ndtr(a), ndtr(b))))
        return float(min(max(mu + self.sigma_db * x, self.z_min_dbm), self.z_max_dbm))

    def validate(self, z_dbm) -> float:
        """A reading must be a finite number of dBm in ``[z_min_dbm, z_max_dbm]``."""
        if isinstance(z_dbm, (bool, np.bool_)):
            raise ValueError(f"rssi must be a number of dBm, got {z_dbm!r}")
        try:
            z = float(z_dbm)
        except (TypeError, ValueError):
            raise ValueError(f"rssi must be a number of dBm, got {z_dbm!r}") from None
        if not math.isfinite(z) or not self.z_min_dbm <= z <= self.z_max_dbm:
            raise ValueError(f"rssi must be finite and in [{self.z_min_dbm:g}, "
                             f"{self.z_max_dbm:g}] dBm, got {z_dbm!r}")
        return z

    def params(self) -> dict:
        return {
            "modality": self.modality,
            "sigma_db": self.sigma_db,
            "path_loss_exponent": self.path_loss_exponent,
            "d_min_m": self.d_min_m,
            "z_min_dbm": self.z_min_dbm,
            "z_max_dbm": self.z_max_dbm,
            "p0_min_dbm": self.p0_min_dbm,
            "p0_max_dbm": self.p0_max_dbm,
            "p0_levels": self.p0_levels,
            "p0_dbm": self.p0_dbm,
            "true_p0_dbm": self.true_p0_dbm,
            "bins": self.bins,
        }


Sensor = BearingSensor | FovSensor | RssiSensor


def sensor_from_params(params: dict) -> Sensor:
    """Rebuild a sensor from ``params()`` output (checkpoints, configs)."""
    p = dict(params)
    modality = p.pop("modality", None)
    if modality == "bearing":
        return BearingSensor(**p)
    if modality == "fov":
        return FovSensor(**p)
    if modality == "rssi":
        return RssiSensor(**p)
    raise ValueError(f"unknown sensor modality {modality!r}; expected 'bearing', 'fov' or "
                     "'rssi'")
