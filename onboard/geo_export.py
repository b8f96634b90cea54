"""The mission on a map: the estimate, its credible regions and the track as GeoJSON and KML.

Google Earth, QGIS and TAK servers open either file. Coordinates are WGS84 degrees (GeoJSON:
``[lon, lat]``, RFC 7946; KML: ``lon,lat,0``), converted from the field's local frame by the
same ``GeoOrigin`` the service flies with.

- **estimate**: a Point at the posterior mean of the channel searched, ``"role": "estimate"``,
  with its 90 % radius, status, ``p_outside``, ``p_absent`` and channel; every other channel's
  estimate is a Point with ``"role": "channel_estimate"``;
- **credible regions**: for each level (50 % and 90 %), the smallest set of the belief's cells
  holding that much of the probability given that the emitter is in the grid (the highest
  posterior density set, cells taken most probable first), outlined by ``contourpy`` at half
  height of the set's indicator sampled twice per cell, so that the outline follows the cells'
  edges with each corner cut by a quarter cell; one Polygon ring per connected piece
  (``"role": "credible_region"``, ``"level"``). The belief is first blurred by the vehicle's
  position error (``blurred``), as the estimate's disc is. The hypotheses outside the grid
  and "absent" are not drawn; their probabilities are the estimate's properties.
- **track**: the measurement poses as a LineString (``"role": "track"``).
"""

from __future__ import annotations

import functools
import json
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import contourpy
import numpy as np

from onboard.belief import Estimate
from onboard.geometry import GeoOrigin
from onboard.window import Window

LEVELS = (0.5, 0.9)
KML_NS = "http://www.opengis.net/kml/2.2"


def blurred(belief: np.ndarray, sigma_cells: float) -> np.ndarray:
    """The belief's cells moved by a position error common to all of them: each cell's mass
    spread over the grid by a Gaussian of ``sigma_cells`` cells an axis sampled at the cells'
    centres (what leaves the grid is lost: the regions are given the emitter in the grid)."""
    if sigma_cells <= 0:
        return belief
    from scipy.ndimage import gaussian_filter

    return gaussian_filter(np.asarray(belief, dtype=float), sigma_cells, mode="constant",
                           truncate=6.0)  # fmt: skip


def credible_cells(belief: np.ndarray, level: float) -> np.ndarray:
    """Boolean mask of the fewest cells, most probable first, that hold ``level`` of the
    belief (ties broken by cell order)."""
    b = np.asarray(belief, dtype=float).ravel()
    order = np.argsort(-b, kind="stable")
    cum = np.cumsum(b[order]) / b.sum()
    count = min(int(np.searchsorted(cum, level - 1e-12)) + 1, b.size)
    mask = np.zeros(b.size, dtype=bool)
    mask[order[:count]] = True
    return mask.reshape(belief.shape)


def region_rings(mask: np.ndarray, window: Window) -> list[np.ndarray]:
    """Closed outlines ``(k, 2)`` of (north, east) metres in the search frame around the cells
    of ``mask`` (module docstring)."""
    n = mask.shape[0]
    cell = window.size_m / n
    fine = np.kron(mask.astype(float), np.ones((2, 2)))
    fine = np.pad(fine, 1)  # a ring of zeros: every outline closes
    # The fine samples are the centres of half-cells: sample k of the padded grid lies
    # (k - 0.5) half-cells from the window's corner.
    axis = (np.arange(fine.shape[0]) - 0.5) * (cell / 2)
    gen = contourpy.contour_generator(x=axis, y=axis, z=fine, line_type="Separate")
    rings = []
    for line in gen.lines(0.5):
        east, north = line[:, 0], line[:, 1]
        ring = np.column_stack(window.from_grid(north, east))
        if not np.allclose(ring[0], ring[-1]):
            ring = np.vstack([ring, ring[:1]])
        rings.append(ring)
    return rings


@dataclass(frozen=True)
class MissionView:
    """What a map of the mission shows, in the search frame (metres)."""

    origin: GeoOrigin
    estimate: Estimate
    channel: int
    belief: np.ndarray  # the searched channel's cells, (n, n), on ``window``
    window: Window
    track_ne: np.ndarray  # (M, 2)
    others: dict[int, Estimate]  # the other channels' estimates
    mission_id: str = ""

    @classmethod
    def of(cls, pipeline) -> MissionView:
        """The view of a pipeline now."""
        ingest = pipeline.ingest
        selected, others = pipeline.channels()
        return cls(pipeline.config.field.origin, pipeline.estimate(), selected,
                   ingest.belief.belief, ingest.belief.window, pipeline.trajectory_ne(),
                   {c: estimate() for c, estimate in others.items()},
                   pipeline.config.mission_id)  # fmt: skip

    @functools.cached_property
    def regions(self) -> dict[float, list[np.ndarray]]:
        """The outline rings of each credible region, by level (made once for both files), the
        vehicle's position error included as in the estimate's disc."""
        cell_m = self.window.size_m / self.belief.shape[0]
        belief = blurred(self.belief, self.estimate.position_sigma_m / cell_m)
        return {level: region_rings(credible_cells(belief, level), self.window)
                for level in LEVELS}  # fmt: skip

    def lon_lat(self, north, east) -> np.ndarray:
        """(k, 2) of [lon, lat] degrees."""
        lat, lon, _ = self.origin.ned_to_geodetic(np.asarray(north, float),
                                                  np.asarray(east, float))  # fmt: skip
        return np.column_stack([np.ravel(lon), np.ravel(lat)])


def _estimate_properties(e: Estimate, channel: int, role: str) -> dict:
    return {"role": role, "channel": channel, "status": e.status,
            "radius90_m": e.radius90_m, "p_outside": e.p_outside, "p_absent": e.p_absent,
            "north_m": e.mean_north_m, "east_m": e.mean_east_m}  # fmt: skip


def _point(view: MissionView, e: Estimate) -> list[float]:
    return [float(v) for v in view.lon_lat(e.mean_north_m, e.mean_east_m)[0]]


def geojson(view: MissionView) -> dict:
    """A GeoJSON FeatureCollection of the mission (module docstring)."""
    features = [{"type": "Feature", "geometry": {"type": "Point",
                                                 "coordinates": _point(view, view.estimate)},
                 "properties": _estimate_properties(view.estimate, view.channel, "estimate")}]
    for channel, e in view.others.items():
        features.append({"type": "Feature",
                         "geometry": {"type": "Point", "coordinates": _point(view, e)},
                         "properties": _estimate_properties(e, channel, "channel_estimate")})
    for level, rings in view.regions.items():
        polygons = [[_right_handed(view.lon_lat(r[:, 0], r[:, 1])).tolist()] for r in rings]
        features.append({"type": "Feature",
                         "geometry": {"type": "MultiPolygon", "coordinates": polygons},
                         "properties": {"role": "credible_region", "level": level,
                                        "channel": view.channel}})  # fmt: skip
    if len(view.track_ne) >= 2:
        track = view.lon_lat(view.track_ne[:, 0], view.track_ne[:, 1]).tolist()
        features.append({"type": "Feature",
                         "geometry": {"type": "LineString", "coordinates": track},
                         "properties": {"role": "track"}})
    return {"type": "FeatureCollection", "features": features,
            "properties": {"mission_id": view.mission_id}}


def _right_handed(ring: np.ndarray) -> np.ndarray:
    """The ring counter-clockwise (RFC 7946 section 3.1.6 asks exteriors so)."""
    x, y = ring[:, 0], ring[:, 1]
    area2 = float(np.sum(x[:-1] * y[1:] - x[1:] * y[:-1]))
    return ring if area2 >= 0 else ring[::-1]


def kml(view: MissionView) -> str:
    """The same features as a KML document."""
    ET.register_namespace("", KML_NS)
    root = ET.Element(f"{{{KML_NS}}}kml")
    doc = ET.SubElement(root, f"{{{KML_NS}}}Document")
    ET.SubElement(doc, f"{{{KML_NS}}}name").text = f"emitter search {view.mission_id}".strip()
    for sid, colour in (("estimate", "ff0000ff"), ("region50", "9900a5ff"),
                        ("region90", "5500ffff"), ("track", "ffffffff")):  # fmt: skip
        style = ET.SubElement(doc, f"{{{KML_NS}}}Style", id=sid)
        line = ET.SubElement(style, f"{{{KML_NS}}}LineStyle")
        ET.SubElement(line, f"{{{KML_NS}}}color").text = colour
        ET.SubElement(line, f"{{{KML_NS}}}width").text = "2"
        poly = ET.SubElement(style, f"{{{KML_NS}}}PolyStyle")
        ET.SubElement(poly, f"{{{KML_NS}}}fill").text = "0"

    def placemark(name: str, style: str, data: dict):
        pm = ET.SubElement(doc, f"{{{KML_NS}}}Placemark")
        ET.SubElement(pm, f"{{{KML_NS}}}name").text = name
        ET.SubElement(pm, f"{{{KML_NS}}}styleUrl").text = f"#{style}"
        ext = ET.SubElement(pm, f"{{{KML_NS}}}ExtendedData")
        for k, v in data.items():
            d = ET.SubElement(ext, f"{{{KML_NS}}}Data", name=k)
            ET.SubElement(d, f"{{{KML_NS}}}value").text = json.dumps(v)
        return pm

    def coords(lonlat: np.ndarray) -> str:
        return " ".join(f"{lon:.8f},{lat:.8f},0" for lon, lat in lonlat)

    for role, channel, e in [("estimate", view.channel, view.estimate)] + [
            ("channel_estimate", c, o) for c, o in view.others.items()]:
        pm = placemark(f"{'estimate' if role == 'estimate' else 'channel'} {channel}: "
                       f"{e.status}", "estimate", _estimate_properties(e, channel, role))
        pt = ET.SubElement(pm, f"{{{KML_NS}}}Point")
        ET.SubElement(pt, f"{{{KML_NS}}}coordinates").text = coords(
            view.lon_lat(e.mean_north_m, e.mean_east_m))
    for level, rings in view.regions.items():
        pm = placemark(f"{level:.0%} credible region", f"region{round(level * 100)}",
                       {"role": "credible_region", "level": level, "channel": view.channel})
        multi = ET.SubElement(pm, f"{{{KML_NS}}}MultiGeometry")
        for ring in rings:
            poly = ET.SubElement(multi, f"{{{KML_NS}}}Polygon")
            outer = ET.SubElement(ET.SubElement(poly, f"{{{KML_NS}}}outerBoundaryIs"),
                                  f"{{{KML_NS}}}LinearRing")  # fmt: skip
            ET.SubElement(outer, f"{{{KML_NS}}}coordinates").text = coords(
                view.lon_lat(ring[:, 0], ring[:, 1]))
    if len(view.track_ne) >= 2:
        pm = placemark("track", "track", {"role": "track"})
        ls = ET.SubElement(pm, f"{{{KML_NS}}}LineString")
        ET.SubElement(ls, f"{{{KML_NS}}}coordinates").text = coords(
            view.lon_lat(view.track_ne[:, 0], view.track_ne[:, 1]))
    ET.indent(root)
    return '<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(root, encoding="unicode")


def export(view: MissionView, directory: str | Path) -> tuple[Path, Path]:
    """Write ``mission.kml`` and ``mission.geojson`` into ``directory`` (each atomically: a
    reader never sees half a file); returns their paths."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, text in (("mission.geojson", json.dumps(geojson(view), allow_nan=False)),
                       ("mission.kml", kml(view))):  # fmt: skip
        path = directory / name
        tmp = path.with_name(name + ".tmp")
        tmp.write_text(text)
        tmp.replace(path)
        paths.append(path)
    return paths[1], paths[0]
