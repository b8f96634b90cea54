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
from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix, csr_matrix
from scipy.spatial import cKDTree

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
        return cls(north_m - size_m / 2, east_m - size_m / 2, size_m)

    @property
    def centre_ne_m(self) -> tuple[float, float]:
        return self.north_m + self.size_m / 2, self.east_m + self.size_m / 2

    def to_grid(self, pose: Pose) -> Pose:
        """A pose in the search's frame, in the grid's frame."""
        return Pose(pose.north_m - self.north_m, pose.east_m - self.east_m, pose.yaw_deg)

    def from_grid(self, north_m, east_m):
        """Grid-frame coordinates (scalars or arrays) in the search's frame."""
        return np.asarray(north_m) + self.north_m, np.asarray(east_m) + self.east_m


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


def _overlap_1d(c1, s1, c2, s2):
    """Length of the overlap of the intervals ``c1 +- s1/2`` and ``c2 +- s2/2``."""
    lo = np.maximum(c1 - s1 / 2, c2 - s2 / 2)
    hi = np.minimum(c1 + s1 / 2, c2 + s2 / 2)
    return np.clip(hi - lo, 0.0, None)
