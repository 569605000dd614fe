"""GeoJSON and MOTChallenge-style exports (livemap.exports, issue 24), against hand-computed values, the GeoJSON
model of geojson-pydantic, and py-motmetrics' own MOT reader."""

from __future__ import annotations

import json
import math

import motmetrics
import pytest
from geojson_pydantic import FeatureCollection

from livemap.exports import TrackExport, map_geojson, parse_origin
from livemap.map import ObjectState
from tests.test_evaluate import livemap

WGS84_A_M = 6378137.0  # the WGS84 ellipsoid's equatorial radius


def car(obj_id: int, x: float, y: float, t_s: float = 1.0) -> ObjectState:
    return ObjectState(obj_id, 2, (x, y, 0.0), (1.0, 0.0, 0.0), 0.9, 0.5, t_s, ("cav_0", "cav_1"), 3)


def test_map_geojson_in_local_metres_validates_and_round_trips():
    doc = map_geojson([car(4, 10.0, -2.5), car(9, 0.125, 3.0)], t_s=1.5, version=7)
    model = FeatureCollection.model_validate(doc)
    assert [f.geometry.coordinates for f in model.features] == [(10.0, -2.5, 0.0), (0.125, 3.0, 0.0)]
    assert doc["features"][0]["properties"] == {"id": 4, "class": "car", "confidence": 0.9,
                                                "velocity_mps": [1.0, 0.0, 0.0], "first_seen_s": 0.5,
                                                "last_seen_s": 1.0, "vehicles": ["cav_0", "cav_1"],
                                                "observations": 3, "age_s": 0.5}
    assert doc["properties"]["crs"] == "local-enu-m" and doc["properties"]["version"] == 7
    again = json.loads(json.dumps(doc))
    assert FeatureCollection.model_validate(again) == model


def test_map_geojson_with_an_origin_is_longitude_latitude():
    # 100 m east and 200 m north of (0, 0) on the equator: the arc lengths on the ellipsoid's equator and
    # meridian (meridian radius of curvature at the equator a(1 - e^2)); altitude rises by the curvature drop.
    doc = map_geojson([car(1, 100.0, 200.0)], origin=(0.0, 0.0, 0.0))
    lon, lat, alt = doc["features"][0]["geometry"]["coordinates"]
    e2 = 6.69437999014e-3
    assert lon == pytest.approx(math.degrees(100.0 / WGS84_A_M), abs=1e-8)
    assert lat == pytest.approx(math.degrees(200.0 / (WGS84_A_M * (1 - e2))), abs=1e-8)
    assert alt == pytest.approx(0.0, abs=0.01)  # (100^2 + 200^2) / 2R = 0.004 m
    assert doc["properties"]["crs"] == "EPSG:4326"
    FeatureCollection.model_validate(doc)


def test_mot_export_is_read_by_motmetrics(tmp_path):
    path = tmp_path / "tracks.txt"
    with TrackExport(path) as export:  # .txt: MOT
        export.add(0.0, [car(4, 10.0, 20.0)])
        export.add(0.2, [car(4, 10.2, 20.0), car(5, -3.0, 1.0)])
    assert path.read_text().splitlines()[0] == "1,4,10.100,18.750,1.800,4.500,0.9000,10.000,20.000,0.000"
    frames = motmetrics.io.loadtxt(str(path), fmt="mot15-2D")
    assert list(frames.index) == [(1, 4), (2, 4), (2, 5)]
    # the footprint of a car (1.8 m x 4.5 m) at (-3, 1), in metres once motmetrics has made it 0-based
    assert frames.loc[(2, 5)][["X", "Y", "Width", "Height"]].tolist() == pytest.approx([-3.9, -1.25, 1.8, 4.5])


def test_geojson_tracks_are_linestrings_per_object(tmp_path):
    path = tmp_path / "tracks.geojson"
    with TrackExport(path) as export:
        export.add(0.0, [car(4, 10.0, 20.0)])
        export.add(0.2, [car(4, 10.2, 20.0), car(5, -3.0, 1.0)])
    doc = json.loads(path.read_text())
    FeatureCollection.model_validate(doc)
    by_id = {f["id"]: f for f in doc["features"]}
    assert by_id[4]["geometry"] == {"type": "LineString", "coordinates": [[10.0, 20.0, 0.0], [10.2, 20.0, 0.0]]}
    assert by_id[4]["properties"]["t_s"] == [0.0, 0.2]
    assert by_id[5]["geometry"] == {"type": "Point", "coordinates": [-3.0, 1.0, 0.0]}


@pytest.mark.parametrize("text", ["1", "a,b", "91,0", "0,181", "nan,0", "1,2,3,4"])
def test_bad_origins_are_refused_with_the_reason(text):
    with pytest.raises(ValueError, match="origin"):
        parse_origin(text)


def test_eval_cli_refuses_a_bad_origin_in_one_line(tmp_path):
    result = livemap("eval", "--trace", str(tmp_path), "--export-tracks", str(tmp_path / "t.geojson"),
                     "--origin", "95,0")
    assert result.returncode == 2
    assert result.stderr.strip().count("\n") == 0 and "--origin" in result.stderr, result.stderr


def test_eval_cli_exports_geojson_tracks_in_wgs84(small_trace, tmp_path):
    path = tmp_path / "tracks.geojson"
    result = livemap("eval", "--trace", str(small_trace), "--detector", "oracle", "--features", "none",
                     "--export-tracks", str(path), "--origin", "48.1,11.5,520", "--no-progress")
    assert result.returncode == 0, result.stderr
    doc = json.loads(path.read_text())
    FeatureCollection.model_validate(doc)
    assert doc["features"] and doc["properties"]["crs"] == "EPSG:4326"
    for f in doc["features"]:  # the small trace spans ~100 m: every point within 0.01 degrees of the origin
        coords = f["geometry"]["coordinates"]
        points = coords if f["geometry"]["type"] == "LineString" else [coords]
        assert all(abs(lon - 11.5) < 0.01 and abs(lat - 48.1) < 0.01 for lon, lat, _ in points)
