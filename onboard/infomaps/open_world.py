"""The FOV information map over every hypothesis the filter carries (docs/belief.md): the
field's cells, the points of the outside ring and "no emitter".

The field-only map (``FovMutualInformation``) asks where a reading would best tell the cells
apart. A FOV reading carries little evidence, and where it is taken decides whether it can also
tell an emitter from no emitter (an emitter in the front or back sector of the antennas
predicts the reading, one at the side does not) or an emitter beyond the field from one inside
it; a search flown on the field-only map leaves those questions open for minutes. So the map
is the mutual information between the reading and the whole hypothesis set.

At sensor cell ``x`` and heading ``k``, with ``m_h`` the probability of a located hypothesis
``h`` (the cells at their centres and the outside points), ``F`` and ``B`` the located
probability in the front and back sectors, ``m`` all of it and ``a`` the probability of no
emitter (whose reading is a fair coin):

    P(z = 1) = p_s m + (p_f - p_s) F + (p_b - p_s) B + a / 2
    H(z | h) = h_s m + (h_f - h_s) F + (h_b - h_s) B + a ln 2
    I(x, k)  = h(P(z = 1)) - H(z | h)

(``h`` the binary entropy, ``h_f = h(p_f)`` and so on). The cells' sector sums are offset
correlations, as in the field-only map; the outside points' are running sums over the points
sorted by their bearing from each sensor cell, a geometry computed once. With no outside or
absent probability it is the field-only map.
"""

from __future__ import annotations

import math

import numpy as np

from onboard.geometry import Grid, bearing_deg
from onboard.infomaps.correlate import OffsetCorrelator
from onboard.infomaps.maps import binary_entropy
from onboard.sensors import FovSensor


class SectorSums:
    """The mass of points in a window of bearings seen from each sensor cell: for every cell
    and heading, the points whose bearing lies within ``half_deg`` of the heading plus
    ``turn_deg`` (inclusive), summed from their masses."""

    def __init__(self, grid: Grid, north, east, half_deg: float, turn_deg: float = 0.0):
        cn, ce = (a.ravel() for a in grid.centres_ne_m)
        north, east = np.ravel(north), np.ravel(east)
        beta = np.mod(bearing_deg(cn[:, None], ce[:, None], north[None, :], east[None, :]),
                      360.0)  # (cells, points)
        self._order = np.argsort(beta, axis=1, kind="stable")
        sorted_b = np.take_along_axis(beta, self._order, axis=1)
        ext = np.concatenate([sorted_b, sorted_b + 360.0], axis=1)  # one lap and the next
        lo = np.mod(grid.headings_deg + turn_deg - half_deg, 360.0)  # (H,)
        hi = lo + 2.0 * half_deg
        # The window is ext[first:last]; a running sum over one lap gives it, an index past
        # the lap being that lap's total plus the running sum of the next.
        points = north.size
        first = np.stack([np.searchsorted(row, lo, side="left") for row in ext])  # (cells, H)
        last = np.stack([np.searchsorted(row, hi, side="right") for row in ext])
        self._first, self._first_laps = np.where(first > points, first - points, first), \
            (first > points).astype(float)
        self._last, self._last_laps = np.where(last > points, last - points, last), \
            (last > points).astype(float)
        self._rows = np.arange(cn.size)[:, None]
        self.shape = (grid.n, grid.n, grid.headings)

    def __call__(self, mass: np.ndarray) -> np.ndarray:
        """The window sums, shape (n, n, H), of the points' ``mass`` (points,)."""
        m = np.asarray(mass, dtype=np.float64)[self._order]  # (cells, points), sorted by bearing
        cum = np.zeros((m.shape[0], m.shape[1] + 1))
        np.cumsum(m, axis=1, out=cum[:, 1:])
        total = cum[:, -1:]
        rows = self._rows
        window = (cum[rows, self._last] + self._last_laps * total
                  - cum[rows, self._first] - self._first_laps * total)
        return window.reshape(self.shape)


class FovOpenWorldInformation:
    """The FOV MI map (n, n, H) over the cells, the outside points ``(north, east)`` (the
    grid's frame) and no emitter (module docstring)."""

    def __init__(self, grid: Grid, sensor: FovSensor, outside_north, outside_east):
        self.grid = grid
        self.sensor = sensor
        front, back = sensor.sector_kernels(grid)
        # With symmetric limits (back = 180 - front) the back sector of heading k is the front
        # sector of heading k + H/2: one set of sums serves both.
        self._symmetric = sensor.symmetric and grid.headings % 2 == 0
        self._cells = OffsetCorrelator(front if self._symmetric else np.concatenate([front, back]))
        self._h = grid.headings
        self._out_front = SectorSums(grid, outside_north, outside_east, sensor.front_deg)
        if not self._symmetric:
            self._out_back = SectorSums(grid, outside_north, outside_east,
                                        180.0 - sensor.back_deg, turn_deg=180.0)
        self.outside_points = np.size(outside_north)
        hf, hs, hb = binary_entropy([sensor.p_front, sensor.p_side, sensor.p_back])
        self._h_terms = (float(hf), float(hs), float(hb))
        self.shape = (grid.n, grid.n, grid.headings)

    def __call__(self, cells: np.ndarray, outside: np.ndarray, p_absent: float) -> np.ndarray:
        """``cells`` (n, n) and ``outside`` (points,): the probabilities of the located
        hypotheses; ``p_absent``: of no emitter. All together sum to one."""
        outside = np.asarray(outside, dtype=np.float64)
        if outside.shape != (self.outside_points,):
            raise ValueError(f"outside must have shape ({self.outside_points},), got "
                             f"{outside.shape}")  # fmt: skip
        c = np.moveaxis(self._cells(np.asarray(cells, dtype=np.float64)), 0, -1)
        front = self._out_front(outside)
        if self._symmetric:
            front += c
            back = np.roll(front, -(self._h // 2), axis=-1)
        else:
            back = c[..., self._h :] + self._out_back(outside)
            front += c[..., : self._h]
        m = float(np.sum(cells)) + float(outside.sum())
        s = self.sensor
        p1 = (s.p_side * m + (s.p_front - s.p_side) * front + (s.p_back - s.p_side) * back
              + 0.5 * p_absent)
        hf, hs, hb = self._h_terms
        cond = hs * m + (hf - hs) * front + (hb - hs) * back + math.log(2.0) * p_absent
        return np.clip(binary_entropy(np.clip(p1, 0.0, 1.0)) - cond, 0.0, None)
