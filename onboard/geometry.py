"""Field, grid and heading geometry, and NED <-> latitude/longitude (docs/conventions.md §1).

Local frame: NED metres with the origin at the field's south-west corner. Cell ``(i, j)`` has
``i`` the north index and ``j`` the east index; its centre is at ``((i + 0.5) c, (j + 0.5) c)``.
Headings are ``k * 360 / H`` degrees clockwise from north.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

# WGS-84 ellipsoid.
_WGS84_A_M = 6378137.0
_WGS84_E2 = 6.69437999014e-3


def wrap_deg(angle_deg):
    """Wrap an angle (scalar or array, degrees) to (-180, 180].

    ``(a + 180) mod 360 - 180`` maps +180 to -180; that single point is folded back to +180 so
    that the interval is the half-open one of docs/conventions.md §1.
    """
    a = np.mod(np.asarray(angle_deg, dtype=float) + 180.0, 360.0) - 180.0
    a = np.where(a == -180.0, 180.0, a)
    return float(a) if np.ndim(a) == 0 else a


def bearing_deg(from_north_m, from_east_m, to_north_m, to_east_m):
    """Bearing east of north in [0, 360) degrees: ``atan2(d_east, d_north)``
    (docs/conventions.md §1)."""
    b = np.degrees(
        np.arctan2(
            np.asarray(to_east_m, dtype=float) - from_east_m,
            np.asarray(to_north_m, dtype=float) - from_north_m,
        )
    )
    b = np.mod(b, 360.0)
    return float(b) if np.ndim(b) == 0 else b


@dataclass(frozen=True)
class Grid:
    """Square search field of side ``size_m`` split into ``n x n`` cells and ``headings`` yaws."""

    size_m: float = 200.0
    n: int = 28
    headings: int = 36

    def __post_init__(self):
        if not (math.isfinite(self.size_m) and self.size_m > 0):
            raise ValueError(f"grid size_m must be a positive finite number, got {self.size_m!r}")
        if int(self.n) != self.n or self.n < 2:
            raise ValueError(f"grid n must be an integer >= 2, got {self.n!r}")
        if int(self.headings) != self.headings or self.headings < 4 or self.headings % 2:
            raise ValueError(f"grid headings must be an even integer >= 4, got {self.headings!r}")

    @property
    def cell_m(self) -> float:
        """Cell side ``c = L / n`` in metres."""
        return self.size_m / self.n

    @property
    def heading_step_deg(self) -> float:
        return 360.0 / self.headings

    @cached_property
    def centres_m(self) -> np.ndarray:
        """Cell-centre coordinates along one axis, shape ``(n,)``, metres."""
        return (np.arange(self.n) + 0.5) * self.cell_m

    @cached_property
    def centres_ne_m(self) -> tuple[np.ndarray, np.ndarray]:
        """North and east coordinates of every cell centre, each shape ``(n, n)``."""
        north, east = np.meshgrid(self.centres_m, self.centres_m, indexing="ij")
        north.setflags(write=False)
        east.setflags(write=False)
        return north, east

    @cached_property
    def headings_deg(self) -> np.ndarray:
        """Heading values ``k * 360 / H`` in degrees, shape ``(H,)``."""
        h = np.arange(self.headings) * self.heading_step_deg
        h.setflags(write=False)
        return h

    @cached_property
    def offsets_cells(self) -> tuple[np.ndarray, np.ndarray]:
        """Target-minus-sensor offsets in cells, each shape ``(2n-1, 2n-1)``.

        Index ``[u, v]`` holds the offset ``(u - (n-1), v - (n-1))`` (north, east); every kernel
        over offsets in this project uses this layout.
        """
        o = np.arange(-(self.n - 1), self.n)
        di, dj = np.meshgrid(o, o, indexing="ij")
        di.setflags(write=False)
        dj.setflags(write=False)
        return di, dj

    def contains(self, north_m: float, east_m: float) -> bool:
        return 0.0 <= north_m <= self.size_m and 0.0 <= east_m <= self.size_m

    def cell_of(self, north_m: float, east_m: float) -> tuple[int, int]:
        """Index of the cell containing a point; points on the far edges go to the last cell."""
        if not self.contains(north_m, east_m):
            raise ValueError(f"point ({north_m:.2f}, {east_m:.2f}) m is outside the field")
        i = min(int(north_m / self.cell_m), self.n - 1)
        j = min(int(east_m / self.cell_m), self.n - 1)
        return i, j

    def heading_index(self, yaw_deg: float) -> int:
        """Nearest heading index to a yaw in degrees."""
        return int(round(float(np.mod(yaw_deg, 360.0)) / self.heading_step_deg)) % self.headings


@dataclass(frozen=True)
class GeoOrigin:
    """Latitude, longitude and altitude (AMSL) of the field's south-west corner.

    The conversion is a local tangent plane on the WGS-84 ellipsoid (meridional and
    prime-vertical radii at the origin). Over a few kilometres its error is below a centimetre
    per kilometre squared of offset, far below GPS noise.
    """

    lat_deg: float = 0.0
    lon_deg: float = 0.0
    alt_m: float = 0.0

    def __post_init__(self):
        if not (math.isfinite(self.lat_deg) and -90.0 < self.lat_deg < 90.0):
            raise ValueError(f"origin lat_deg must be in (-90, 90), got {self.lat_deg!r}")
        if not (math.isfinite(self.lon_deg) and -180.0 <= self.lon_deg <= 180.0):
            raise ValueError(f"origin lon_deg must be in [-180, 180], got {self.lon_deg!r}")
        if not math.isfinite(self.alt_m):
            raise ValueError(f"origin alt_m must be finite, got {self.alt_m!r}")

    @cached_property
    def _radii_m(self) -> tuple[float, float]:
        s = math.sin(math.radians(self.lat_deg))
        w = 1.0 - _WGS84_E2 * s * s
        meridional = _WGS84_A_M * (1.0 - _WGS84_E2) / w**1.5
        prime_vertical = _WGS84_A_M / math.sqrt(w)
        return meridional, prime_vertical * math.cos(math.radians(self.lat_deg))

    def ned_to_geodetic(self, north_m, east_m, down_m=0.0):
        """NED metres from the origin -> (lat_deg, lon_deg, alt_m AMSL)."""
        r_n, r_e = self._radii_m
        lat = self.lat_deg + np.degrees(np.asarray(north_m, dtype=float) / r_n)
        lon = self.lon_deg + np.degrees(np.asarray(east_m, dtype=float) / r_e)
        lon = np.mod(lon + 180.0, 360.0) - 180.0
        alt = self.alt_m - np.asarray(down_m, dtype=float)
        return lat, lon, alt

    def geodetic_to_ned(self, lat_deg, lon_deg, alt_m=None):
        """(lat_deg, lon_deg[, alt_m AMSL]) -> NED metres from the origin."""
        r_n, r_e = self._radii_m
        north = np.radians(np.asarray(lat_deg, dtype=float) - self.lat_deg) * r_n
        dlon = np.mod(np.asarray(lon_deg, dtype=float) - self.lon_deg + 180.0, 360.0) - 180.0
        east = np.radians(dlon) * r_e
        down = 0.0 if alt_m is None else self.alt_m - np.asarray(alt_m, dtype=float)
        return north, east, down
