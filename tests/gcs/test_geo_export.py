"""The mission on a map: GeoJSON and KML parsed back, coordinates checked against the field
frame, credible regions against a brute-force count of the cells."""

import json
import math
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from onboard.belief import Estimate
from onboard.geo_export import (
    KML_NS,
    MissionView,
    blurred,
    credible_cells,
    export,
    geojson,
    kml,
    region_rings,
)
from onboard.geometry import GeoOrigin
from onboard.window import Window

ORIGIN = GeoOrigin(-35.363261, 149.16523, 584.0)


def estimate(n, e, status="located", radius=3.0):
    return Estimate(n, e, (0, 0), n, e, radius, 1.0, 0.01, 0.02, status)


FIELD = Window(0.0, 0.0, 200.0)


def view(rng, window=FIELD) -> MissionView:
    belief = rng.random((20, 20)) ** 8
    return MissionView(ORIGIN, estimate(123.4, 56.7), 433920, belief / belief.sum(), window,
                       rng.uniform(0, 200, (30, 2)), {434100: estimate(20.0, 180.0)}, "m1")


def test_credible_cells_are_the_fewest_most_probable(rng):
    b = rng.random((12, 12)) ** 4
    b /= b.sum()
    for level in (0.5, 0.9):
        mask = credible_cells(b, level)
        assert b[mask].sum() >= level - 1e-12
        # Brute force: drop the least probable cell of the set and it no longer holds enough.
        assert b[mask].sum() - b[mask].min() < level
        assert b[mask].min() >= b[~mask].max()


def test_the_blur_is_the_gaussian_sum_over_cells(rng):
    """Against a loop over every pair of cells with the Gaussian weight of their offset."""
    b = rng.random((9, 9)) ** 4
    sigma = float(rng.uniform(0.4, 2.0))
    weight = lambda d: math.exp(-d * d / (2 * sigma**2))  # noqa: E731
    norm = sum(weight(k) for k in range(-60, 61))  # the sampled kernel's sum, an axis
    want = np.zeros_like(b)
    for i in range(9):
        for j in range(9):
            for a in range(9):
                for c in range(9):
                    want[i, j] += b[a, c] * weight(i - a) * weight(j - c) / norm**2
    assert np.allclose(blurred(b, sigma), want, rtol=1e-6, atol=1e-12)
    assert blurred(b, 0.0) is b


def test_the_regions_widen_with_the_vehicles_position_error():
    b = np.zeros((20, 20))
    b[10, 10] = 1.0  # sure of one 10 m cell
    sharp = MissionView(ORIGIN, estimate(105.0, 105.0), 0, b, FIELD, np.zeros((0, 2)), {})
    e = Estimate(105.0, 105.0, (10, 10), 105.0, 105.0, 30.0, 1.0, position_sigma_m=12.0)
    wide = MissionView(ORIGIN, e, 0, b, FIELD, np.zeros((0, 2)), {})
    area = lambda rings: sum(abs(np.sum(r[:-1, 0] * r[1:, 1] - r[1:, 0] * r[:-1, 1])) / 2  # noqa: E731
                             for r in rings)
    assert area(wide.regions[0.9]) > 9 * area(sharp.regions[0.9])


def inside(ring: np.ndarray, point) -> bool:
    """Even-odd rule, straight from the definition."""
    x, y = point
    hit = False
    for (x0, y0), (x1, y1) in zip(ring[:-1], ring[1:], strict=True):
        if (y0 > y) != (y1 > y) and x < x0 + (y - y0) * (x1 - x0) / (y1 - y0):
            hit = not hit
    return hit


def test_the_outline_holds_exactly_the_credible_cells(rng):
    window = Window(-300.0, 50.0, 400.0)
    b = rng.random((16, 16)) ** 6
    mask = credible_cells(b / b.sum(), 0.9)
    rings = region_rings(mask, window)
    cell = window.size_m / 16
    for i in range(16):
        for j in range(16):
            centre = (window.north_m + (i + 0.5) * cell, window.east_m + (j + 0.5) * cell)
            covered = sum(inside(r, centre) for r in rings) % 2 == 1
            assert covered == mask[i, j]


def test_geojson_round_trips_to_the_field_frame(rng, tmp_path):
    v = view(rng)
    kml_path, geo_path = export(v, tmp_path)
    doc = json.loads(geo_path.read_text())
    assert doc["type"] == "FeatureCollection"
    (est,) = [f for f in doc["features"] if f["properties"]["role"] == "estimate"]
    lon, lat = est["geometry"]["coordinates"]
    n, e, _ = ORIGIN.geodetic_to_ned(lat, lon)
    assert math.hypot(n - 123.4, e - 56.7) < 0.01
    assert est["properties"]["channel"] == 433920 and est["properties"]["radius90_m"] == 3.0
    (other,) = [f for f in doc["features"] if f["properties"]["role"] == "channel_estimate"]
    assert other["properties"]["channel"] == 434100
    regions = [f for f in doc["features"] if f["properties"]["role"] == "credible_region"]
    assert [f["properties"]["level"] for f in regions] == [0.5, 0.9]
    for f in regions:
        for polygon in f["geometry"]["coordinates"]:
            ring = np.array(polygon[0])
            assert (ring[0] == ring[-1]).all() and len(ring) >= 4
            x, y = ring[:, 0], ring[:, 1]
            assert np.sum(x[:-1] * y[1:] - x[1:] * y[:-1]) > 0  # counter-clockwise
    (track,) = [f for f in doc["features"] if f["properties"]["role"] == "track"]
    lat_lon = np.array(track["geometry"]["coordinates"])
    tn, te, _ = ORIGIN.geodetic_to_ned(lat_lon[:, 1], lat_lon[:, 0])
    assert np.abs(np.column_stack([tn, te]) - v.track_ne).max() < 0.01


def test_kml_parses_and_carries_the_same_points(rng, tmp_path):
    v = view(rng)
    kml_path, _ = export(v, tmp_path)
    root = ET.parse(kml_path).getroot()
    ns = {"k": KML_NS}
    marks = root.findall(".//k:Placemark", ns)
    roles = [json.loads(pm.find(".//k:Data[@name='role']/k:value", ns).text) for pm in marks]
    assert roles.count("estimate") == 1 and roles.count("credible_region") == 2
    est = marks[roles.index("estimate")]
    lon, lat, _ = map(float, est.find(".//k:Point/k:coordinates", ns).text.split(","))
    n, e, _ = ORIGIN.geodetic_to_ned(lat, lon)
    assert math.hypot(n - 123.4, e - 56.7) < 0.01
    assert kml(v) == kml_path.read_text()


@pytest.mark.parametrize("status", ["outside", "absent", "unresolved"])
def test_no_estimate_still_exports_with_its_status(rng, status):
    v = view(rng)
    v = MissionView(v.origin, estimate(10, 10, status, None), 0, v.belief, v.window,
                    v.track_ne[:1], {}, "m")
    doc = geojson(v)
    (est,) = [f for f in doc["features"] if f["properties"]["role"] == "estimate"]
    assert est["properties"]["status"] == status and est["properties"]["radius90_m"] is None
    assert not [f for f in doc["features"] if f["properties"]["role"] == "track"]
