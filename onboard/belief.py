"""Bayes filter over where the emitter is, in log space (docs/belief.md, docs/conventions.md §3).

The paper's filter is a histogram over the field's cells, ``b(t) <- b(t) P(z | x, t)``,
normalised. A real search leaves that closed world, so the filter can carry more hypotheses:

- **outside**: the emitter is beyond the field, at one of a coarse ring of points (two cells
  apart) reaching ``outside_band_m`` past each edge; its readings follow the same sensor model;
- **absent**: no emitter the model describes: every reading is uniform (``log_uniform``);
- **noise levels**: the sensor may be noisier than configured; each located hypothesis is
  carried once per level of ``noise_levels`` (``Sensor.noisier``; None: the modality's
  ``DEFAULT_NOISE_LEVELS``), each with the prior weight of ``noise_weights`` (None: alike, or
  the modality's ``DEFAULT_NOISE_WEIGHTS`` with its default levels), and the levels are
  marginalised, so the posterior learns how noisy the readings are;
- **sensor hypotheses**: an unknown that every reading shares (RSSI's transmit power ``P0``)
  is carried the same way, once per variant of ``Sensor.hypotheses()``; the variants are the
  product (noise level x hypothesis), level-major, so ``log_joint`` has ``levels x
  hypotheses`` rows (bearing and FOV have one hypothesis: one row per level);
- **outliers**: each reading is, with probability ``outlier_weight``, uniform whatever the
  emitter's position: ``P(z | x) = (1 - w) P_model(z | x) + w u(z)``.

The field's hypotheses are ``subdivision`` x ``subdivision`` squares per cell: a search flies
within a cell's width of the emitter, where readings resolve far less than a cell, and a
belief held at the cells' centres then puts all of its probability on one cell, sometimes the
wrong one beside the emitter. The maps and planners see the sub-cells summed to cells.

With all of these off (the defaults of the class) it is the paper's filter. Each update's
likelihood is also floored at ``floor`` times its largest value over the located hypotheses, so
one wild reading cannot lock a hypothesis at zero. The information maps and planners see
``open_belief()``: the cells' probabilities given that the emitter is in the field
(``belief``), with the outside points' and no emitter's beside them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from onboard.geometry import Grid
from onboard.sensors import Pose, Sensor
from onboard.window import square_transfer

# A hypothesis this many nats below the best is as good as gone but can still come back.
LOG_RANGE = 700.0
# How much noisier than configured the sensor may be, when the configuration does not say. FOV
# readings from a sensor with little contrast look like readings with no emitter at all, so it
# gets a narrower range than the bearing sensor (1.33 takes 0.9 / 0.1 to 0.8 / 0.2).
DEFAULT_NOISE_LEVELS = {"bearing": (1.0, 1.5, 2.0, 3.0), "fov": (1.0, 1.33),
                        "rssi": (1.0, 1.5, 2.0)}
# The prior weight of each default level (None: alike). FOV leans on the modelled contrast: at
# 1.33 the readings are nearly a fair coin, so an even prior lets noise pass for an emitter.
DEFAULT_NOISE_WEIGHTS = {"bearing": None, "fov": (0.8, 0.2), "rssi": None}
# Points per side of each square when the 90 % radius is measured (each hypothesis's probability
# spread evenly over its square): at least 4, more while the squares that carry the
# probability are few, up to RADIUS_POINTS points in all.
RADIUS_SUBDIVISION = 4
RADIUS_SUBDIVISION_MAX = 16
RADIUS_POINTS = 20_000
MERGE_ABOVE = 1000


@dataclass(frozen=True)
class OpenBelief:
    """What the maps and planners see of a belief with outside and absent hypotheses:
    ``cells`` (n, n), where the emitter is given that it is in the field (sums to 1), and the
    probabilities of the field (``p_field``), of each outside point (``outside``, at
    ``outside_north_m``, ``outside_east_m`` in the grid's frame) and of no emitter
    (``p_absent``); the last three sum to 1 with ``outside``'s total."""

    cells: np.ndarray
    p_field: float
    outside: np.ndarray
    outside_north_m: np.ndarray
    outside_east_m: np.ndarray
    p_absent: float

    @property
    def open_mass(self) -> float:
        """The probability that the emitter is not in the field."""
        return float(self.outside.sum()) + self.p_absent


def field_cells(belief) -> np.ndarray:
    """The cells (n, n) of a belief given as an array or as an ``OpenBelief``."""
    return belief.cells if isinstance(belief, OpenBelief) else belief


@dataclass(frozen=True)
class Estimate:
    """Summary of a belief. Metres in the local NED frame; entropy in nats.

    ``mean_*``: the posterior mean over every located hypothesis (cells and outside points);
    ``map_*``: the field's most likely cell; ``radius90_m``: the radius of the disc around the
    mean that holds the emitter with probability 0.9 if there is one (90 % of the located
    hypotheses' probability, the vehicle's position error ``position_sigma_m`` included), or
    None while the status is ``absent``; ``p_outside``, ``p_absent``: the probabilities of
    those hypotheses; ``status``: ``located`` (a 90 % disc, ``p_outside + p_absent`` at most
    ``fix_p``), ``outside`` or ``absent`` (either at least ``warn_p``), or ``unresolved``.
    """

    mean_north_m: float
    mean_east_m: float
    map_cell: tuple[int, int]
    map_north_m: float
    map_east_m: float
    radius90_m: float | None
    entropy_nats: float
    p_outside: float = 0.0
    p_absent: float = 0.0
    status: str = "located"
    position_sigma_m: float = 0.0  # the vehicle's position error the disc includes

    @property
    def located(self) -> bool:
        return self.status == "located"

    def lat_lon(self, origin) -> tuple[float, float]:
        """The mean in degrees of latitude and longitude, given the frame's ``GeoOrigin``."""
        lat, lon, _ = origin.ned_to_geodetic(self.mean_north_m, self.mean_east_m)
        return float(lat), float(lon)

    def describe(self, origin=None) -> str:
        """One line for people: the estimate, or why there is none (with latitude and
        longitude when the frame's ``GeoOrigin`` is given)."""
        where = ""
        if origin is not None:
            where = " lat {:.7f} lon {:.7f}".format(*self.lat_lon(origin))
        if self.status == "outside":
            return (f"no estimate: the emitter is likely outside the field (p {self.p_outside:.2f}"
                    f", toward north {self.mean_north_m:.0f} m east {self.mean_east_m:.0f} m"
                    f"{where})")
        if self.status == "absent":
            return (f"no estimate: the readings look like no emitter the sensor model "
                    f"describes (p {self.p_absent:.2f})")
        radius = "none" if self.radius90_m is None else f"{self.radius90_m:.1f} m"
        if self.radius90_m is not None and self.position_sigma_m > 0:
            radius += f" with the vehicle's {self.position_sigma_m:.1f} m position error"
        text = (f"north {self.mean_north_m:.1f} m east {self.mean_east_m:.1f} m{where}, 90 % "
                f"radius {radius}")
        if self.status == "unresolved":
            text = "no estimate yet: " + text
        return text + f" (p outside {self.p_outside:.2f}, absent {self.p_absent:.2f})"

    def short(self, origin=None) -> str:
        """At most 50 characters, for a STATUSTEXT; the estimate in latitude and longitude
        (7 decimals: about a centimetre) when the frame's ``GeoOrigin`` is given."""
        if self.status == "outside":
            return f"no est: outside p{self.p_outside:.2f}"
        if self.status == "absent":
            return f"no est: no emitter p{self.p_absent:.2f}"
        if not self.located:
            return f"no est yet N{self.mean_north_m:.0f} E{self.mean_east_m:.0f}"
        if origin is not None:
            return "est {:.7f} {:.7f} r90 {:.1f}m".format(*self.lat_lon(origin),
                                                           self.radius90_m)
        return f"est N{self.mean_north_m:.0f} E{self.mean_east_m:.0f} r90 {self.radius90_m:.0f}m"


def logsumexp(a: np.ndarray, axis=None):
    """``log(sum(exp(a)))`` over ``axis``, without overflow (``a`` finite or -inf)."""
    m = np.max(a, axis=axis, keepdims=True)
    m = np.where(np.isfinite(m), m, 0.0)
    with np.errstate(divide="ignore"):
        out = np.log(np.sum(np.exp(a - m), axis=axis, keepdims=True)) + m
    return out.item() if axis is None else np.squeeze(out, axis=axis)


def validate_belief(belief: np.ndarray, n: int | None = None) -> np.ndarray:
    """Return ``belief`` as float64 normalised to sum 1; raise ValueError naming the defect."""
    b = np.asarray(belief)
    if b.ndim != 2 or b.shape[0] != b.shape[1]:
        raise ValueError(f"belief must be a square 2-D array, got shape {b.shape}")
    if n is not None and b.shape[0] != n:
        raise ValueError(f"belief must have shape ({n}, {n}) for this grid, got {b.shape}")
    if not np.issubdtype(b.dtype, np.number) or np.iscomplexobj(b):
        raise ValueError(f"belief must be real numbers, got dtype {b.dtype}")
    b = b.astype(np.float64)
    if not np.all(np.isfinite(b)):
        raise ValueError("belief contains NaN or infinite values")
    if np.any(b < 0):
        raise ValueError(f"belief has negative entries (min {b.min():.3g})")
    total = b.sum()
    if not total > 0:
        raise ValueError("belief sums to zero")
    return b / total


def entropy_nats(belief: np.ndarray) -> float:
    """Shannon entropy ``-sum b log b`` in nats (0 log 0 = 0)."""
    p = belief[belief > 0]
    return float(-(p * np.log(p)).sum())


def radius90(north, east, size_m, mass, centre, level: float = 0.9,
             merge=None, sigma_m: float = 0.0) -> float | None:
    """Radius of the disc around ``centre`` that holds ``level`` of the probability, each
    point's ``mass`` spread evenly over its square of side ``size_m`` (``radius_subdivision``
    sub-points a side, so exact to within ``size_m / 8``, and to ``size_m / 32`` for a belief on
    a few squares); None when all the points together hold less than ``level``.

    Points are taken heaviest first until what is left is below 1e-12, so that a converged
    belief costs a few points, not the whole grid. ``merge`` (optional): a function that
    returns ``(north, east, size, mass)`` coarser, used when more than ``MERGE_ABOVE`` points
    carry the probability; a diffuse belief's radius is then measured on its cells, which
    moves it by less than a cell.

    ``sigma_m``: the standard deviation, in each horizontal axis, of an error common to every
    place (the vehicle's own position error: the whole belief sits where the vehicle thinks
    it measured from); the probability is then that of the belief blurred by it
    (``blurred_radius``).
    """
    mass = np.asarray(mass, dtype=float).ravel()
    if mass.sum() < level - 1e-12:
        return None
    order = np.argsort(mass)[::-1]
    left = mass.sum() - np.cumsum(mass[order])
    keep = order[: int(np.searchsorted(-left, -1e-12)) + 1]
    if merge is not None and keep.size > MERGE_ABOVE:
        return radius90(*merge(), centre, level, sigma_m=sigma_m)
    north, east = np.ravel(north)[keep], np.ravel(east)[keep]
    size = np.broadcast_to(np.asarray(size_m, dtype=float), mass.shape)[keep]
    k = radius_subdivision(keep.size)
    if sigma_m * k > size.max():  # a blur finer than that is below the sub-points' own spacing
        # Sub-points no finer than the blur, each a Gaussian of its own square's spread and
        # the blur together (the sum of a uniform square's and a wider Gaussian's errors is
        # Gaussian to within a per cent of the radius; tests/test_belief.py).
        k = min(k, math.ceil(size.max() / sigma_m))
    else:
        sigma_m = 0.0
    offsets = (np.arange(k) + 0.5) / k - 0.5  # fractions of a side
    sub_n, sub_e, sub_mass = np.broadcast_arrays(
        north[:, None, None] + size[:, None, None] * offsets[None, :, None],
        east[:, None, None] + size[:, None, None] * offsets[None, None, :],
        (mass[keep] / (k * k))[:, None, None])
    sub_mass = sub_mass.ravel()
    dist = np.hypot(sub_n - centre[0], sub_e - centre[1]).ravel()
    by = np.argsort(dist, kind="stable")
    cum = np.cumsum(sub_mass[by])
    i = min(int(np.searchsorted(cum, level - 1e-12)), dist.size - 1)
    if sigma_m == 0:
        return float(dist[by[i]])
    spread = np.broadcast_to(np.sqrt(sigma_m**2 + (size / k) ** 2 / 12.0)[:, None, None],
                             sub_n.shape).ravel()  # fmt: skip
    return blurred_radius(dist, sub_mass, spread, level, guess=float(dist[by[i]]))


def blurred_radius(dist, mass, sigma, level: float = 0.9, guess: float | None = None) -> float:
    """The radius ``r`` at which points at distances ``dist`` from the centre, each moved by
    its own isotropic Gaussian error of deviation ``sigma`` (per axis), lie within ``r`` with
    probability ``level``: ``sum_i mass_i P(|d_i + e_i| <= r) = level``. Each term is the
    non-central chi-square distribution (2 degrees of freedom, non-centrality
    ``(d_i / sigma_i)^2``) at ``(r / sigma_i)^2``, the Rice distribution's; solved to 0.1 %
    of the smallest deviation."""
    from scipy.optimize import brentq
    from scipy.special import chndtr, ndtr

    dist, mass, sigma = (np.asarray(a, dtype=float).ravel() for a in (dist, mass, sigma))

    def held(r: float) -> float:
        # More than 8 sigma inside or outside the circle a point is in or out to 1e-14; the
        # distribution is evaluated only between. Beyond 20 sigma from the centre it is the
        # normal one of the radial error, shifted by the tangential error's mean (to 2e-4:
        # the non-central one is slow there).
        near = np.abs(dist - r) <= 8.0 * sigma
        inside = float(mass[(dist < r) & ~near].sum())
        x, d, m = r / sigma[near], dist[near] / sigma[near], mass[near]
        far = d >= 20.0
        p = np.empty_like(d)
        p[far] = ndtr(x[far] - np.sqrt(d[far] ** 2 + 1.0))
        p[~far] = chndtr(x[~far] ** 2, 2.0, d[~far] ** 2)
        return inside + float(m @ p) - level

    top = float(dist.max() + 8.0 * sigma.max())  # beyond it, less than 1e-13 of each point
    lo, hi = 0.0, top
    if guess is not None:  # the radius without the blur: the answer is usually a few sigma off
        a, b = max(guess - 3.0 * sigma.max(), 0.0), min(guess + 3.0 * sigma.max(), top)
        lo = a if held(a) < 0 else 0.0
        hi = b if held(b) > 0 else top
    if held(hi) <= 0:  # the points hold no more than ``level``: all of it, as far as it goes
        return top
    return float(brentq(held, lo, hi, xtol=1e-3 * float(sigma.min())))


def radius_subdivision(squares: int) -> int:
    """Points per side of each of ``squares`` squares when the 90 % radius is measured."""
    k = int(math.sqrt(RADIUS_POINTS / max(squares, 1)))
    return max(RADIUS_SUBDIVISION, min(RADIUS_SUBDIVISION_MAX, k))


def estimate(belief: np.ndarray, grid: Grid) -> Estimate:
    """The estimate of a field-only belief (no outside or absent hypotheses)."""
    north, east = grid.centres_ne_m
    mn = float((belief * north).sum())
    me = float((belief * east).sum())
    i, j = np.unravel_index(int(np.argmax(belief)), belief.shape)
    return Estimate(
        mean_north_m=mn,
        mean_east_m=me,
        map_cell=(int(i), int(j)),
        map_north_m=float(north[i, j]),
        map_east_m=float(east[i, j]),
        radius90_m=radius90(north, east, grid.cell_m, belief, (mn, me)),
        entropy_nats=entropy_nats(belief),
    )


def log_normalise(log_b: np.ndarray) -> np.ndarray:
    """Shift log-probabilities so that they log-sum-exp to zero."""
    m = log_b.max()
    return log_b - (m + math.log(np.exp(log_b - m).sum()))


def outside_points(grid: Grid, band_m: float) -> tuple[np.ndarray, np.ndarray, float]:
    """Centres (north, east) of the outside hypotheses and their spacing: a square lattice about
    two cells apart (the field's side in whole spacings, so that no square reaches into the
    field) covering the band ``band_m`` wide (rounded up to whole spacings) around the field,
    the field itself left out."""
    per_side = math.ceil(grid.n / 2)
    spacing = grid.size_m / per_side
    rings = max(1, math.ceil(band_m / spacing - 1e-9))
    k = 2 * rings + per_side
    axis = -rings * spacing + (np.arange(k) + 0.5) * spacing
    north, east = np.meshgrid(axis, axis, indexing="ij")
    outside = ~((north > 0) & (north < grid.size_m) & (east > 0) & (east < grid.size_m))
    return north[outside], east[outside], spacing


def check_parameters(*, floor, diffusion, outside_prior, absent_prior, outlier_weight,
                     noise_levels, outside_band_m, warn_p, subdivision,
                     squares=False, noise_weights=None, fix_p=1.0,
                     position_sigma_m=0.0) -> None:
    """Raise ValueError naming the first filter parameter out of its range."""
    if not 0.0 <= floor < 1.0:
        raise ValueError(f"floor must be in [0, 1), got {floor!r}")
    if not 0.0 <= diffusion < 1.0:
        raise ValueError(f"diffusion must be in [0, 1), got {diffusion!r}")
    if not (0.0 <= outside_prior and 0.0 <= absent_prior and outside_prior + absent_prior < 1.0):
        raise ValueError("outside_prior and absent_prior must be >= 0 with a sum below 1, got "
                         f"{outside_prior!r} and {absent_prior!r}")
    if not 0.0 <= outlier_weight < 1.0:
        raise ValueError(f"outlier_weight must be in [0, 1), got {outlier_weight!r}")
    if noise_levels is not None and (
            not noise_levels or any(not (math.isfinite(v) and v >= 1.0) for v in noise_levels)):
        raise ValueError(f"noise_levels must be a list of numbers >= 1, got {noise_levels!r}")
    if noise_weights is not None and (
            not noise_weights or any(not (math.isfinite(v) and v > 0) for v in noise_weights)):
        raise ValueError(f"noise_weights must be a list of numbers > 0, got {noise_weights!r}")
    if outside_band_m is not None and not (math.isfinite(outside_band_m) and outside_band_m > 0):
        raise ValueError(f"outside_band_m must be > 0, got {outside_band_m!r}")
    if not 0.0 < warn_p <= 1.0:
        raise ValueError(f"warn_p must be in (0, 1], got {warn_p!r}")
    if not 0.0 < fix_p <= 1.0:
        raise ValueError(f"fix_p must be in (0, 1], got {fix_p!r}")
    if isinstance(subdivision, bool) or not isinstance(subdivision, int) or not (
            1 <= subdivision <= 8):
        raise ValueError(f"subdivision must be an integer in [1, 8], got {subdivision!r}")
    if not isinstance(squares, bool):
        raise ValueError(f"squares must be true or false, got {squares!r}")
    if position_sigma_m is not None and not (
            isinstance(position_sigma_m, (int, float)) and 0.0 <= position_sigma_m <= 1000.0):
        raise ValueError(f"position_sigma_m must be in [0, 1000] m, got {position_sigma_m!r}")


def noise_prior(modality: str, levels, weights) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """The noise levels a filter carries and their prior weights: with ``levels`` None the
    modality's defaults (and, with ``weights`` None too, its default weights); with ``weights``
    None the levels alike. ValueError when there is not one weight per level."""
    if levels is None:
        levels = DEFAULT_NOISE_LEVELS[modality]
        if weights is None:
            weights = DEFAULT_NOISE_WEIGHTS[modality]
    levels = tuple(float(v) for v in levels)
    weights = (1.0,) * len(levels) if weights is None else tuple(float(w) for w in weights)
    if len(weights) != len(levels):
        raise ValueError(f"noise_weights needs one weight per noise level of {modality} "
                         f"{levels}, got {weights!r}")
    return levels, weights


def _normalised(log_joint: np.ndarray, log_absent: float) -> tuple[np.ndarray, float]:
    """Shift the located hypotheses and absent together so that they log-sum-exp to zero."""
    total = np.logaddexp(logsumexp(log_joint), log_absent)
    return log_joint - total, float(log_absent - total)


def _log_prior(field_p: float, cells: int, outside_p: float, outside: int,
               weights: np.ndarray, hypotheses: int) -> np.ndarray:
    """The located hypotheses' log prior (variants, cells + outside): ``field_p`` and
    ``outside_p`` spread evenly over their points and over every variant, then each level
    scaled by ``L w / sum(w)`` for its weight ``w`` among ``L`` levels, the sensor hypotheses of
    a level alike. With weights alike that scale is exactly 1, so the prior is the uniform one
    bit for bit."""
    k = weights.size * hypotheses
    row = np.empty(cells + outside)
    row[:cells] = math.log(field_p / (k * cells))
    if outside:
        row[cells:] = math.log(outside_p / (k * outside))
    scale = np.log(weights * weights.size / math.fsum(weights))
    return np.repeat(scale, hypotheses)[:, None] + row[None, :]


class HistogramFilter:
    """Bayes filter for one sensor over the field and the optional open-world hypotheses
    (module docstring). ``log_joint`` has shape ``(variants, points)``: a row per noise level
    and sensor hypothesis (``variants``, level-major), a column per place, the field's squares
    (``subdivision`` a cell side, row-major over the field) then the outside points;
    ``log_absent`` is the absent hypothesis. Together they log-sum-exp to zero. ``levels``:
    the noise levels; ``hypotheses``: how many sensor hypotheses each level carries;
    ``variants``: the sensor of each row."""

    def __init__(
        self,
        grid: Grid,
        sensor: Sensor,
        floor: float = 1e-6,
        diffusion: float = 0.0,
        *,
        outside_prior: float = 0.0,
        absent_prior: float = 0.0,
        outlier_weight: float = 0.0,
        noise_levels: tuple[float, ...] | None = (1.0,),
        outside_band_m: float | None = None,
        warn_p: float = 0.5,
        subdivision: int = 1,
        squares: bool = False,
        noise_weights: tuple[float, ...] | None = None,
        fix_p: float = 1.0,
        position_sigma_m: float = 0.0,
    ):
        check_parameters(floor=floor, diffusion=diffusion, outside_prior=outside_prior,
                         absent_prior=absent_prior, outlier_weight=outlier_weight,
                         noise_levels=noise_levels, outside_band_m=outside_band_m,
                         warn_p=warn_p, subdivision=subdivision, squares=squares,
                         noise_weights=noise_weights, fix_p=fix_p,
                         position_sigma_m=position_sigma_m)  # fmt: skip
        self.grid = grid
        self.sensor = sensor
        self.settings = dict(floor=floor, diffusion=diffusion, outside_prior=outside_prior,
                             absent_prior=absent_prior, outlier_weight=outlier_weight,
                             noise_levels=noise_levels, outside_band_m=outside_band_m,
                             warn_p=warn_p, subdivision=subdivision, squares=squares,
                             noise_weights=noise_weights, fix_p=fix_p)  # fmt: skip
        self._log_floor = math.log(floor) if floor > 0 else -math.inf
        self.diffusion = diffusion
        self.outlier_weight = outlier_weight
        self.warn_p = warn_p
        self.fix_p = fix_p
        # The vehicle's horizontal position error (1 sigma an axis), which the disc includes;
        # the service keeps it at the autopilot's own figure as it changes in flight.
        self.position_sigma_m = position_sigma_m
        self.levels, noise_weights = noise_prior(sensor.modality, noise_levels, noise_weights)
        weights = np.asarray(noise_weights, dtype=np.float64)
        self.hypotheses = len(sensor.hypotheses())
        self.variants = tuple(h for v in self.levels
                              for h in (sensor if v == 1.0 else sensor.noisier(v)).hypotheses())
        self.subdivision = subdivision
        self.squares = squares
        fine = Grid(size_m=grid.size_m, n=grid.n * subdivision, headings=grid.headings)
        north, east = (a.ravel() for a in fine.centres_ne_m)
        sizes = np.full(north.size, fine.cell_m)
        self.cells = north.size  # the field's hypotheses: sub-cells, row-major over the field
        if outside_prior > 0:
            band = grid.size_m / 2 if outside_band_m is None else outside_band_m
            on, oe, spacing = outside_points(grid, band)
            north, east = np.concatenate([north, on]), np.concatenate([east, oe])
            sizes = np.concatenate([sizes, np.full(on.size, spacing)])
        self.points_north_m, self.points_east_m, self.point_size_m = north, east, sizes
        # The prior: field, outside and absent as configured, uniform within each; each noise
        # level weighted by ``noise_weights``, the sensor hypotheses of a level alike.
        field_p = 1.0 - outside_prior - absent_prior
        self._log_prior = _log_prior(field_p, self.cells, outside_prior, north.size - self.cells,
                                     weights, self.hypotheses)
        self._log_prior_absent = math.log(absent_prior) if absent_prior > 0 else -math.inf
        self.updates = 0
        self.reset()

    @classmethod
    def from_config(cls, config, grid: Grid, sensor: Sensor) -> HistogramFilter:
        """The filter a ``FilterConfig`` describes."""
        return cls(grid, sensor, floor=config.floor, diffusion=config.diffusion,
                   outside_prior=config.outside_prior, absent_prior=config.absent_prior,
                   outlier_weight=config.outlier_weight, noise_levels=config.noise_levels,
                   outside_band_m=config.outside_band_m, warn_p=config.warn_p,
                   subdivision=config.subdivision, squares=config.squares,
                   noise_weights=config.noise_weights, fix_p=config.fix_p,
                   position_sigma_m=config.position_sigma_m or 0.0)  # fmt: skip

    # -- state ----------------------------------------------------------------------------------

    def reset(self) -> None:
        """Back to the prior."""
        self.log_joint = self._log_prior.copy()
        self.log_absent = self._log_prior_absent
        self.updates = 0

    @property
    def shape(self) -> tuple[int, int]:
        return self.log_joint.shape

    def set_state(self, log_joint: np.ndarray, log_absent: float) -> None:
        """Restore a state saved from ``log_joint`` and ``log_absent`` (checkpoints)."""
        log_joint = np.asarray(log_joint, dtype=np.float64)
        if log_joint.shape != self.shape:
            raise ValueError(f"belief state must have shape {self.shape}, got {log_joint.shape}")
        total = np.logaddexp(logsumexp(log_joint), log_absent)
        if not (np.all(np.isfinite(log_joint)) and math.isfinite(total)
                and abs(total) < 1e-6):
            raise ValueError("belief state is not a normalised set of finite log-probabilities")
        self.log_joint = log_joint.copy()
        self.log_absent = float(log_absent)

    def set_belief(self, belief: np.ndarray) -> None:
        """Put a field belief (n, n) in place: all of the probability in the field, spread over
        the noise levels as the prior spreads it."""
        b = validate_belief(belief, self.grid.n)
        q = self.subdivision
        b = np.repeat(np.repeat(b, q, axis=0), q, axis=1) / (q * q)  # even over each cell
        with np.errstate(divide="ignore"):
            log_b = np.log(b).ravel()
        log_b = log_normalise(np.maximum(log_b, log_b.max() - LOG_RANGE))
        log_levels = logsumexp(self._log_prior[:, : self.cells], axis=1)
        log_levels = log_levels - logsumexp(log_levels)
        joint = np.full(self.shape, -LOG_RANGE - 50.0)
        joint[:, : self.cells] = log_levels[:, None] + log_b[None, :]
        self.log_joint = joint - logsumexp(joint)
        self.log_absent = -math.inf

    def regridded(self, grid: Grid, corner_ne_m: tuple[float, float]) -> HistogramFilter:
        """This belief on another grid, whose south-west corner lies at ``corner_ne_m`` in this
        filter's frame, with the same settings (an outside band given as None is again half the
        new field's side). Each noise level's probability, and the prior's, moves by
        ``onboard.window.square_transfer`` (nothing created or lost); absent keeps its own."""
        new = HistogramFilter(grid, self.sensor, **self.settings)
        old_squares = (self.points_north_m, self.points_east_m, self.point_size_m)
        new_squares = (new.points_north_m + corner_ne_m[0], new.points_east_m + corner_ne_m[1],
                       new.point_size_m)  # fmt: skip
        t = square_transfer(old_squares, new_squares)

        def carried(log_p):
            m = log_p.max()
            with np.errstate(divide="ignore"):
                out = np.log(t @ np.exp(log_p - m).T).T + m
            return np.maximum(out, log_p.max() - LOG_RANGE)

        # The transfer keeps each total; renormalising only removes its rounding.
        new.log_joint, new.log_absent = _normalised(carried(self.log_joint), self.log_absent)
        new._log_prior, new._log_prior_absent = _normalised(carried(self._log_prior),
                                                            self._log_prior_absent)
        new.updates = self.updates
        new.position_sigma_m = self.position_sigma_m
        return new

    # -- what it believes -----------------------------------------------------------------------

    def _point_log_mass(self) -> np.ndarray:
        """log P(emitter at point), levels marginalised, shape (points,)."""
        return logsumexp(self.log_joint, axis=0)

    @property
    def belief(self) -> np.ndarray:
        """The field's cells given that the emitter is in the field, shape (n, n), sums to 1."""
        n, q = self.grid.n, self.subdivision
        log_fine = self._point_log_mass()[: self.cells].reshape(n, q, n, q)
        b = np.exp(log_normalise(logsumexp(log_fine, axis=(1, 3))))
        return b / b.sum()

    def open_belief(self) -> OpenBelief:
        """The belief as the maps and planners see it, with the outside and absent
        hypotheses."""
        mass = np.exp(self._point_log_mass())
        return OpenBelief(cells=self.belief, p_field=float(mass[: self.cells].sum()),
                          outside=mass[self.cells:], p_absent=self.p_absent,
                          outside_north_m=self.points_north_m[self.cells:],
                          outside_east_m=self.points_east_m[self.cells:])  # fmt: skip

    @property
    def p_absent(self) -> float:
        return float(math.exp(self.log_absent))

    @property
    def p_outside(self) -> float:
        if self.shape[1] == self.cells:
            return 0.0
        return float(math.exp(logsumexp(self.log_joint[:, self.cells:])))

    @property
    def p_field(self) -> float:
        return float(math.exp(logsumexp(self.log_joint[:, : self.cells])))

    def _variant_log_mass(self) -> np.ndarray:
        """log P(variant), places marginalised, shape (levels, hypotheses)."""
        return logsumexp(self.log_joint, axis=1).reshape(len(self.levels), self.hypotheses)

    def noise_posterior(self) -> np.ndarray:
        """P(noise level | readings, emitter present), shape (levels,)."""
        log_levels = logsumexp(self._variant_log_mass(), axis=1)
        return np.exp(log_levels - logsumexp(log_levels))

    def power_posterior(self) -> np.ndarray:
        """P(sensor hypothesis | readings, emitter present), shape (hypotheses,): for RSSI the
        posterior over the levels of the transmit power ``sensor.p0_grid_dbm``, for a bearing
        sensor with ``heading_offsets_deg`` over those offsets (otherwise ``[1.0]``)."""
        log_h = logsumexp(self._variant_log_mass(), axis=0)
        return np.exp(log_h - logsumexp(log_h))

    # -- update ---------------------------------------------------------------------------------

    def log_likelihood(self, z, pose: Pose) -> tuple[np.ndarray, float]:
        """``log P(z | hypothesis)`` for the located hypotheses (levels, points) and for absent;
        invalid ``z`` or pose raises ValueError."""
        if not (math.isfinite(pose.north_m) and math.isfinite(pose.east_m)):
            raise ValueError(f"pose must be finite, got {pose}")
        if self.sensor.modality == "fov" and not math.isfinite(pose.yaw_deg):
            raise ValueError(f"pose yaw must be finite for the fov sensor, got {pose}")
        n, e, size = self.points_north_m, self.points_east_m, self.point_size_m
        if self.squares:
            view = self.sensor.square_view(pose, n, e, size)  # the geometry, once for all levels
            ll = np.stack([s.log_likelihood_view(z, view) for s in self.variants])
        else:
            ll = np.stack([s.log_likelihood_at(z, pose, n, e) for s in self.variants])
        log_u = self.sensor.log_uniform()
        w = self.outlier_weight
        if w > 0:
            ll = np.logaddexp(ll + math.log1p(-w), log_u + math.log(w))
        return np.maximum(ll, ll.max() + self._log_floor), log_u

    def update(self, z, pose: Pose) -> None:
        """Bayes update with measurement ``z`` taken at ``pose``; invalid ``z`` raises ValueError.

        ``log b += log P(z | h)`` for every hypothesis h, then normalise; optionally mix a
        fraction ``diffusion`` of the prior back in (for a slowly moving target).
        """
        ll, ll_absent = self.log_likelihood(z, pose)
        joint = self.log_joint + ll
        absent = self.log_absent + ll_absent
        total = np.logaddexp(logsumexp(joint), absent)
        joint, absent = joint - total, absent - total
        if self.diffusion > 0.0:
            keep, mix = math.log1p(-self.diffusion), math.log(self.diffusion)
            joint = np.logaddexp(joint + keep, self._log_prior + mix)
            absent = float(np.logaddexp(absent + keep, self._log_prior_absent + mix))
        best = max(joint.max(), absent)
        self.log_joint = np.maximum(joint, best - LOG_RANGE)
        self.log_absent = absent if absent == -math.inf else max(absent, best - LOG_RANGE)
        renorm = np.logaddexp(logsumexp(self.log_joint), self.log_absent)
        self.log_joint -= renorm
        self.log_absent -= renorm
        self.updates += 1

    def estimate(self) -> Estimate:
        mass = np.exp(self._point_log_mass())
        p_absent = self.p_absent
        located = mass.sum()
        n, e = self.points_north_m, self.points_east_m
        mn, me = float((mass * n).sum() / located), float((mass * e).sum() / located)
        n_, q = self.grid.n, self.subdivision
        cells = mass[: self.cells].reshape(n_, q, n_, q).sum(axis=(1, 3))
        i, j = divmod(int(np.argmax(cells)), n_)
        north_c, east_c = self.grid.centres_ne_m
        p_outside = float(mass[self.cells:].sum())

        if p_outside >= self.warn_p:
            status = "outside"
        elif p_absent >= self.warn_p:
            status = "absent"
        elif p_outside + p_absent > self.fix_p:
            status = "unresolved"
        else:
            status = "located"

        # The disc is of where the emitter is if there is one: the located hypotheses'
        # probability scaled to 1. None while no emitter is the likelier (status absent).
        def merged():  # the field's sub-cells summed to cells, the outside points as they are
            return (np.concatenate([north_c.ravel(), n[self.cells:]]),
                    np.concatenate([east_c.ravel(), e[self.cells:]]),
                    np.concatenate([np.full(cells.size, self.grid.cell_m),
                                    self.point_size_m[self.cells:]]),
                    np.concatenate([cells.ravel(), mass[self.cells:]]) / located)  # fmt: skip

        radius = None
        if status != "absent":
            radius = radius90(n, e, self.point_size_m, mass / located, (mn, me),
                              merge=merged if self.subdivision > 1 else None,
                              sigma_m=self.position_sigma_m)  # fmt: skip
        everything = np.append(mass, p_absent)
        return Estimate(
            mean_north_m=mn,
            mean_east_m=me,
            map_cell=(i, j),
            map_north_m=float(north_c[i, j]),
            map_east_m=float(east_c[i, j]),
            radius90_m=radius,
            entropy_nats=entropy_nats(everything / everything.sum()),
            p_outside=p_outside,
            p_absent=p_absent,
            status=status,
            position_sigma_m=self.position_sigma_m,
        )
