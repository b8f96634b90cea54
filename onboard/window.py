"""The grid's window on the search area, and moving the belief from one window to another.

A search area can be far larger than what a grid of ``n`` cells resolves, and a converged belief
far smaller. The filter, maps and planners work in their grid's own frame (south-west corner at
the origin, side ``size_m``); a ``Window`` places that frame in the search's local frame. When the
window changes, the belief is carried across with ``square_transfer``: every hypothesis is a
square of the plane holding its probability evenly, each new square receives the probability of
the old squares it overlaps, in proportion to the overlap, and the part of an old square that no
new square covers goes to the new hypothesis nearest to it. Nothing is created or lost.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from scipy.sparse import coo_matrix, csr_matrix
from scipy.spatial import cKDTree

from onboard.geometry import Grid
from onboard.sensors import Pose


@dataclass(frozen=True)
class Window:
    """A square of side ``size_m`` whose south-west corner is at (``north_m``, ``east_m``) in the
    search's local frame: where the grid lies."""

    north_m: float
    east_m: float
    size_m: float

    def __post_init__(self):
        if not (math.isfinite(self.north_m) and math.isfinite(self.east_m)):
            raise ValueError(f"window corner must be finite, got ({self.north_m!r}, "
                             f"{self.east_m!r})")  # fmt: skip
        if not (math.isfinite(self.size_m) and self.size_m > 0):
            raise ValueError(f"window size_m must be a positive finite number, got "
                             f"{self.size_m!r}")  # fmt: skip

    @classmethod
    def centred(cls, north_m: float, east_m: float, size_m: float) -> Window:
        return cls(float(north_m - size_m / 2), float(east_m - size_m / 2), float(size_m))

    @property
    def centre_ne_m(self) -> tuple[float, float]:
        return self.north_m + self.size_m / 2, self.east_m + self.size_m / 2

    def to_grid(self, pose: Pose) -> Pose:
        """A pose in the search's frame, in the grid's frame."""
        return Pose(pose.north_m - self.north_m, pose.east_m - self.east_m, pose.yaw_deg)

    def from_grid(self, north_m, east_m):
        """Grid-frame coordinates (scalars or arrays) in the search's frame."""
        return np.asarray(north_m) + self.north_m, np.asarray(east_m) + self.east_m

    def moved_from_grid(self, item, *pairs: tuple[str, str]):
        """A dataclass (a waypoint, an estimate) whose ``(north, east)`` field pairs, default
        ``("north_m", "east_m")``, are in the grid's frame, with them in the search's."""
        changes = {}
        for n, e in pairs or (("north_m", "east_m"),):
            changes[n] = getattr(item, n) + self.north_m
            changes[e] = getattr(item, e) + self.east_m
        return replace(item, **changes)


def square_transfer(old: tuple, new: tuple) -> csr_matrix:
    """The transfer matrix ``T`` (new x old) of probability held evenly over squares.

    ``old`` and ``new`` are ``(north, east, side)`` arrays of the squares' centres and sides in
    one frame. ``T[j, i]`` is the fraction of old square ``i``'s area that new square ``j``
    covers, plus, for the new square whose centre is nearest to old square ``i``'s, the fraction
    that no new square covers; every column sums to 1, so ``T @ mass`` keeps the total. The new
    squares are assumed not to overlap one another (a grid and a ring around it).
    """
    on, oe, os_ = (np.asarray(a, dtype=float).ravel() for a in np.broadcast_arrays(*old))
    nn, ne, ns = (np.asarray(a, dtype=float).ravel() for a in np.broadcast_arrays(*new))
    tree = cKDTree(np.column_stack([nn, ne]))
    # Candidate pairs: centres closer, in the max-norm, than the two half-sides together.
    reach = 0.5 * (os_ + ns.max()) * (1.0 + 1e-9)
    lists = tree.query_ball_point(np.column_stack([on, oe]), r=reach, p=np.inf)
    counts = np.fromiter((len(c) for c in lists), dtype=np.intp, count=len(lists))
    cols = np.repeat(np.arange(on.size), counts)
    rows = np.fromiter((j for c in lists for j in c), dtype=np.intp, count=int(counts.sum()))
    frac = (_overlap_1d(on[cols], os_[cols], nn[rows], ns[rows])
            * _overlap_1d(oe[cols], os_[cols], ne[rows], ns[rows]) / os_[cols] ** 2)  # fmt: skip
    covered = np.bincount(cols, weights=frac, minlength=on.size)
    _, nearest = tree.query(np.column_stack([on, oe]))
    left = np.clip(1.0 - covered, 0.0, None)
    rows = np.concatenate([rows, nearest])
    cols = np.concatenate([cols, np.arange(on.size)])
    data = np.concatenate([frac, left])
    t = coo_matrix((data, (rows, cols)), shape=(nn.size, on.size)).tocsr()
    # Overlaps summed in floating point can exceed a square's area by an ulp; rescale so that
    # each column sums to exactly what it held.
    sums = np.asarray(t.sum(axis=0)).ravel()
    return t @ csr_matrix((1.0 / sums, (np.arange(on.size), np.arange(on.size))),
                          shape=(on.size, on.size))  # fmt: skip


def cells_per_side(squares: int) -> int:
    """The side of a square grid of ``squares`` squares."""
    return max(1, round(math.sqrt(squares)))


def _overlap_1d(c1, s1, c2, s2):
    """Length of the overlap of the intervals ``c1 +- s1/2`` and ``c2 +- s2/2``."""
    lo = np.maximum(c1 - s1 / 2, c2 - s2 / 2)
    hi = np.minimum(c1 + s1 / 2, c2 + s2 / 2)
    return np.clip(hi - lo, 0.0, None)


# -- following the belief ------------------------------------------------------------------

# Window sides are the smallest side times powers of this factor, so that a search meets only a
# few grids (each with its own maps, bases and planner, built once).
SIZE_STEP = math.sqrt(2.0)


@dataclass(frozen=True)
class Zoom:
    """When and how the window follows the belief (docs/area.md).

    ``area``: the operator's search area, the first window (the geofence is this area, never the
    window); ``min_size_m``: the smallest window (its squares are ``min_size_m / (n
    subdivision)`` wide); ``max_size_m``: the largest (default twice the area's side);
    ``every``: readings between two looks; ``mass``: the probability (given an emitter in or
    around the window) that the squares a zoomed window keeps must hold; ``grow_p``: the share
    of that probability on the outside ring at which the window moves toward it and doubles.
    """

    area: Window
    min_size_m: float = 40.0
    max_size_m: float | None = None
    every: int = 5
    mass: float = 0.995
    grow_p: float = 0.5

    def __post_init__(self):
        if not 0 < self.min_size_m <= self.area.size_m:
            raise ValueError(f"zoom min_size_m must be in (0, {self.area.size_m}], got "
                             f"{self.min_size_m!r}")  # fmt: skip
        if self.max_size_m is not None and not self.max_size_m >= self.area.size_m:
            raise ValueError(f"zoom max_size_m must be at least the area's side, got "
                             f"{self.max_size_m!r}")  # fmt: skip
        if int(self.every) != self.every or self.every < 1:
            raise ValueError(f"zoom every must be an integer >= 1, got {self.every!r}")
        if not 0.5 <= self.mass < 1.0:
            raise ValueError(f"zoom mass must be in [0.5, 1), got {self.mass!r}")
        if not 0.0 < self.grow_p < 1.0:
            raise ValueError(f"zoom grow_p must be in (0, 1), got {self.grow_p!r}")

    @property
    def largest_m(self) -> float:
        return self.max_size_m if self.max_size_m is not None else 2.0 * self.area.size_m

    def snapped(self, size_m: float) -> float:
        """The smallest allowed side at least ``size_m`` (within the limits)."""
        if size_m >= self.largest_m:
            return self.largest_m
        k = max(0, math.ceil(math.log(max(size_m, 1e-9) / self.min_size_m, SIZE_STEP) - 1e-9))
        return min(self.min_size_m * SIZE_STEP**k, self.largest_m)

    def next_window(self, window: Window, north, east, size, mass, cells: int) -> Window | None:
        """The window to move to, or None to stay.

        ``north``, ``east``, ``size``: the filter's squares in the search frame (the first
        ``cells`` the window's, the rest its outside ring); ``mass``: their probabilities given
        an emitter. Grows (doubles, centred on the mean) when the ring holds ``grow_p`` or
        more; zooms in when the heaviest squares holding ``mass`` fit in a window of at most
        half the side (with a quarter of margin around them), centred on them; moves, at the
        same side, when those squares reach into the window's outermost row of squares and
        fit in the side.
        """
        mass = np.asarray(mass, dtype=float)
        total = mass.sum()
        if not total > 0:
            return None
        mass = mass / total
        mn, me = float((mass * north).sum()), float((mass * east).sum())
        if mass[cells:].sum() >= self.grow_p:
            side = self.snapped(min(2.0 * window.size_m, self.largest_m))
            if side <= window.size_m and math.hypot(*np.subtract(window.centre_ne_m, (mn, me))) \
                    < window.size_m / 4:  # fmt: skip
                return None  # as large as allowed and already on the mass
            return Window.centred(mn, me, side)
        order = np.argsort(mass)[::-1]
        keep = order[: int(np.searchsorted(np.cumsum(mass[order]), self.mass)) + 1]
        half = size[keep] / 2
        lo_n, hi_n = (north[keep] - half).min(), (north[keep] + half).max()
        lo_e, hi_e = (east[keep] - half).min(), (east[keep] + half).max()
        side = self.snapped(1.5 * max(hi_n - lo_n, hi_e - lo_e))
        centre = ((lo_n + hi_n) / 2, (lo_e + hi_e) / 2)
        if side <= window.size_m / 2 + 1e-9:
            return Window.centred(*centre, side)
        # Pressing against the boundary: the squares reach the window's outer cells.
        edge = window.size_m / cells_per_side(cells)
        inside = (lo_n >= window.north_m + edge and lo_e >= window.east_m + edge
                  and hi_n <= window.north_m + window.size_m - edge
                  and hi_e <= window.east_m + window.size_m - edge)  # fmt: skip
        if inside or side > window.size_m:
            return None
        return Window.centred(*centre, window.size_m)


class WindowedFilter:
    """A ``HistogramFilter`` on a grid that follows the belief over the search area (``zoom``
    None: a grid fixed on the area, from the origin).

    Poses come in and estimates go out in the search's frame; the filter, the maps and the
    planner work in the window's grid (``window.to_grid`` / ``from_grid``). Every
    ``zoom.every`` readings ``update`` asks ``zoom.next_window`` and, when it names one,
    carries the belief there (``HistogramFilter.regridded``); ``window_changes`` counts those.
    """

    def __init__(self, filt, zoom: Zoom | None):
        self.zoom = zoom
        self.window = zoom.area if zoom is not None else Window(0.0, 0.0, filt.grid.size_m)
        if filt.grid.size_m != self.window.size_m:
            raise ValueError(f"the filter's field ({filt.grid.size_m} m) is not the area's "
                             f"({self.window.size_m} m)")  # fmt: skip
        self.filter = filt
        self.window_changes = 0
        self._since_look = 0

    @property
    def grid(self):
        return self.filter.grid

    @property
    def belief(self) -> np.ndarray:
        return self.filter.belief

    def open_belief(self):
        """``HistogramFilter.open_belief`` of the window's grid."""
        return self.filter.open_belief()

    def update(self, z, pose: Pose) -> bool:
        """Apply a reading taken at ``pose`` (search frame); True when the window then moved."""
        self.filter.update(z, self.window.to_grid(pose))
        self._since_look += 1
        if self.zoom is None or self._since_look < self.zoom.every:
            return False
        self._since_look = 0
        return self.look()

    def look(self) -> bool:
        """Move the window if the belief asks for it (``Zoom.next_window``)."""
        f = self.filter
        mass = np.exp(f._point_log_mass())
        north, east = self.window.from_grid(f.points_north_m, f.points_east_m)
        new = self.zoom.next_window(self.window, north, east, f.point_size_m, mass, f.cells)
        if new is None:
            return False
        grid = Grid(size_m=new.size_m, n=f.grid.n, headings=f.grid.headings)
        shift = (new.north_m - self.window.north_m, new.east_m - self.window.east_m)
        self.filter = f.regridded(grid, shift)
        self.window = new
        self.window_changes += 1
        return True

    def restore(self, window: Window, log_joint, log_absent: float) -> None:
        """Put a saved state in place: the belief on ``window``'s grid (checkpoints)."""
        f = self.filter
        if window.size_m != f.grid.size_m:
            f = f.regridded(Grid(size_m=window.size_m, n=f.grid.n, headings=f.grid.headings),
                            (0.0, 0.0))  # the settings and shape; the state is set below
        f.set_state(log_joint, log_absent)
        self.filter, self.window = f, window

    def estimate(self):
        """The filter's estimate with its positions in the search frame."""
        return self.window.moved_from_grid(self.filter.estimate(), ("mean_north_m", "mean_east_m"),
                                           ("map_north_m", "map_east_m"))  # fmt: skip
