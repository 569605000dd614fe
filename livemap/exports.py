"""Standard exports of the map and its tracks (docs/operations.md, "Exports").

* GeoJSON (RFC 7946): the map as a ``FeatureCollection`` of ``Point``s, one per object, with its id, class,
  velocity, confidence, first/last seen and contributing vehicles as properties; tracks as one ``LineString``
  per object id (its positions over time, the times in ``properties.t_s``). With a WGS84 ``origin`` (latitude,
  longitude in degrees, altitude in metres) the map's local east-north-up metres are converted with pymap3d and
  coordinates are ``[longitude, latitude, altitude]`` as RFC 7946 requires; without one, coordinates stay local
  metres ``[x_m, y_m, z_m]`` and the collection says so in ``properties.crs`` (``"local-enu-m"``), which RFC 7946
  readers ignore.
* MOTChallenge-style CSV (what tracking tools such as py-motmetrics and TrackEval read): one line per object per
  time step, ``frame, id, bb_left, bb_top, bb_width, bb_height, conf, x, y, z``; ``frame`` counts time steps from
  1, the "box" is the object's ground footprint in the map's x/y metres (its class's typical width and length,
  axis-aligned; its corner written 1-based as MOT's are, so a MOT reader that subtracts 1 gets metres), and
  ``x, y, z`` are its world position in metres (the MOT 3D fields).
"""

from __future__ import annotations

import csv
from collections.abc import Iterable, Sequence
from pathlib import Path

from livemap.classes import CLASS_FOOTPRINT_M, CLASS_NAMES
from livemap.map import ObjectState

LOCAL_CRS = "local-enu-m"
TRACK_FORMATS = ("csv", "mot", "geojson")


def _coordinates(position_m: Sequence[float], origin: Sequence[float] | None) -> list[float]:
    x, y, z = (float(v) for v in position_m)
    if origin is None:
        return [round(x, 3), round(y, 3), round(z, 3)]
    import pymap3d  # only where an origin is configured

    lat, lon, alt = pymap3d.enu2geodetic(x, y, z, float(origin[0]), float(origin[1]), float(origin[2]))
    return [round(float(lon), 8), round(float(lat), 8), round(float(alt), 3)]


def object_properties(state: ObjectState, now_s: float | None = None) -> dict:
    props = {"id": int(state.id), "class": CLASS_NAMES[state.cls], "confidence": round(float(state.confidence), 4),
             "velocity_mps": [round(float(v), 3) for v in state.velocity_mps],
             "first_seen_s": round(float(state.first_seen_s), 3), "last_seen_s": round(float(state.last_seen_s), 3),
             "vehicles": list(state.vehicles), "observations": int(state.observations)}
    if now_s is not None:
        props["age_s"] = round(float(now_s) - float(state.last_seen_s), 3)
    return props


def map_geojson(states: Iterable[ObjectState], origin: Sequence[float] | None = None, t_s: float | None = None,
                version: int | None = None) -> dict:
    """The map at one moment as a GeoJSON FeatureCollection."""
    features = [{"type": "Feature", "id": int(s.id),
                 "geometry": {"type": "Point", "coordinates": _coordinates(s.position_m, origin)},
                 "properties": object_properties(s, t_s)} for s in states]
    return {"type": "FeatureCollection", "features": features,
            "properties": {"crs": "EPSG:4326" if origin is not None else LOCAL_CRS, "t_s": t_s, "version": version,
                           "origin_wgs84": list(origin) if origin is not None else None}}


class TrackExport:
    """Every object at every time step, written as the run goes (``add``) and finished by ``close``, in one of
    ``TRACK_FORMATS``: ``csv`` (this project's own columns: t_s, id, cls, x_m, y_m, z_m, last_seen_s), ``mot``
    (MOTChallenge-style) or ``geojson`` (one LineString per object, written at ``close``)."""

    def __init__(self, path: str | Path, fmt: str | None = None, origin: Sequence[float] | None = None):
        self.path = Path(path)
        self.fmt = fmt or track_format_for(self.path)
        if self.fmt not in TRACK_FORMATS:
            raise ValueError(f"track format must be one of {TRACK_FORMATS}, got {self.fmt!r}")
        self.origin = origin
        self.steps = 0
        self._tracks: dict[int, dict] = {}
        self._file = None if self.fmt == "geojson" else open(self.path, "w", newline="")
        self._writer = csv.writer(self._file) if self._file else None
        if self.fmt == "csv":
            self._writer.writerow(["t_s", "id", "cls", "x_m", "y_m", "z_m", "last_seen_s"])

    def add(self, t_s: float, states: Sequence[ObjectState]) -> None:
        self.steps += 1
        for s in states:
            x, y, z = (float(v) for v in s.position_m)
            if self.fmt == "csv":
                self._writer.writerow([f"{t_s:.3f}", s.id, CLASS_NAMES[s.cls], f"{x:.3f}", f"{y:.3f}", f"{z:.3f}",
                                       f"{s.last_seen_s:.3f}"])
            elif self.fmt == "mot":
                length_m, width_m = CLASS_FOOTPRINT_M[CLASS_NAMES[s.cls]]
                # MOT boxes are 1-based (readers such as py-motmetrics subtract 1): + 1 so that they read metres
                self._writer.writerow([self.steps, s.id, f"{x - width_m / 2 + 1:.3f}", f"{y - length_m / 2 + 1:.3f}",
                                       f"{width_m:.3f}", f"{length_m:.3f}", f"{s.confidence:.4f}", f"{x:.3f}",
                                       f"{y:.3f}", f"{z:.3f}"])
            else:
                track = self._tracks.setdefault(int(s.id), {"class": CLASS_NAMES[s.cls], "t_s": [], "points": []})
                track["class"] = CLASS_NAMES[s.cls]  # the class the map holds last
                track["t_s"].append(round(float(t_s), 3))
                track["points"].append(_coordinates(s.position_m, self.origin))

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None
        elif self.fmt == "geojson":
            import json

            self.path.write_text(json.dumps(tracks_geojson(self._tracks, self.origin)))

    def __enter__(self) -> "TrackExport":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def tracks_geojson(tracks: dict[int, dict], origin: Sequence[float] | None) -> dict:
    features = []
    for obj_id, track in sorted(tracks.items()):
        # RFC 7946: a LineString has at least two positions; an object seen at one step only is a Point
        points = track["points"]
        geometry = {"type": "LineString", "coordinates": points} if len(points) >= 2 \
            else {"type": "Point", "coordinates": points[0]}
        features.append({"type": "Feature", "id": obj_id, "geometry": geometry,
                         "properties": {"id": obj_id, "class": track["class"], "t_s": track["t_s"]}})
    return {"type": "FeatureCollection", "features": features,
            "properties": {"crs": "EPSG:4326" if origin is not None else LOCAL_CRS,
                           "origin_wgs84": list(origin) if origin is not None else None}}


def track_format_for(path: Path) -> str:
    suffix = path.suffix.lower()
    return {".geojson": "geojson", ".json": "geojson", ".txt": "mot"}.get(suffix, "csv")


def parse_origin(text: str) -> tuple[float, float, float]:
    """``LAT,LON[,ALT]`` (degrees, degrees, metres) -> a checked tuple; ValueError naming what is wrong."""
    parts = [p.strip() for p in text.split(",")]
    if len(parts) not in (2, 3):
        raise ValueError(f"origin must be LAT,LON[,ALT], got {text!r}")
    try:
        lat, lon, alt = (float(p) for p in (*parts, "0")[:3])
    except ValueError:
        raise ValueError(f"origin must be numbers LAT,LON[,ALT], got {text!r}") from None
    if not (-90 <= lat <= 90 and -180 <= lon <= 180 and -1e4 <= alt <= 1e5):
        raise ValueError(f"origin out of range (latitude -90..90, longitude -180..180): {text!r}")
    return lat, lon, alt
