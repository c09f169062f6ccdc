"""GeoJSON in and out: planned routes (written atomically) and read-only helpers for polygons and points.

A route is written as a FeatureCollection whose first feature is the path as a LineString in the map CRS
(cell centres), with properties ``cost``, ``length_m`` and ``planner`` (and the per-leg figures), followed by
one Point feature per waypoint. Since RFC 7946 GeoJSON assumes WGS 84, the file also carries the legacy
``crs`` member (``{"type": "name", "properties": {"name": "urn:ogc:def:crs:EPSG::32633"}}``) that GDAL and
QGIS read, so the path lands where the cost map is. Coordinates are rounded (:func:`coordinate_decimals`:
1 mm in a projected CRS, 1e-8 degree, about 1 mm, in a geographic one) so the file carries no float noise
such as ``770506.0499999999``.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError, require_file
from ..util import atomic_path

__all__ = ["RouteFeature", "coordinate_decimals", "write_route_geojson", "read_route_geojson", "crs_member",
           "read_features", "read_polygons", "read_points"]


@dataclass(frozen=True, eq=False)
class RouteFeature:
    """A route read back from GeoJSON: the path in map coordinates and its properties."""

    path_xy: np.ndarray
    cost: float
    length_m: float
    planner: str
    crs: str | None
    properties: dict = field(default_factory=dict)
    waypoints_xy: np.ndarray = field(default_factory=lambda: np.empty((0, 2)))


def crs_member(crs: str | None) -> dict | None:
    """The legacy GeoJSON ``crs`` member naming ``crs`` (an authority URN if PROJ knows one, else WKT)."""
    if not crs:
        return None
    from pyproj import CRS
    from pyproj.exceptions import CRSError as PyprojCRSError

    try:
        c = CRS.from_user_input(crs)
    except PyprojCRSError:
        return {"type": "name", "properties": {"name": str(crs)}}
    auth = c.to_authority(min_confidence=90)
    if auth:
        return {"type": "name", "properties": {"name": f"urn:ogc:def:crs:{auth[0]}::{auth[1]}"}}
    return {"type": "name", "properties": {"name": c.to_wkt()}}


def _crs_from_member(doc: dict) -> str | None:
    member = doc.get("crs")
    if not isinstance(member, dict):
        return None
    name = (member.get("properties") or {}).get("name")
    if not isinstance(name, str):
        return None
    if name.startswith("urn:ogc:def:crs:"):
        parts = name.split(":")
        auth, code = parts[4], parts[-1]
        return f"{auth}:{code}"
    return name


PROJECTED_DECIMALS = 3  # 1 mm in a metre-based CRS (0.3 mm in a foot-based one)
GEOGRAPHIC_DECIMALS = 8  # 1e-8 degree: about 1.1 mm on the ground
UNKNOWN_DECIMALS = 6  # no (or an unreadable) CRS: units unknown, so keep more digits; still no noise


def coordinate_decimals(crs: str | None) -> int:
    """Decimals written for route coordinates in ``crs``: about 1 mm on the ground, whatever the units."""
    if not crs:
        return UNKNOWN_DECIMALS
    from pyproj import CRS
    from pyproj.exceptions import CRSError as PyprojCRSError

    try:
        c = CRS.from_user_input(crs)
    except PyprojCRSError:
        return UNKNOWN_DECIMALS
    if c.is_geographic:
        return GEOGRAPHIC_DECIMALS
    return PROJECTED_DECIMALS if c.is_projected else UNKNOWN_DECIMALS


def _num(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


def write_route_geojson(path, route, crs: str | None) -> Path:
    """Write a route as GeoJSON (atomically).

    Parameters
    ----------
    path : path-like
        Output ``.geojson`` file.
    route : aerialmap.plan.route.Route
        The planned route (``path_xy``, ``cost``, ``length_m``, ``planner``, ``legs``).
    crs : str or None
        The map CRS of ``route.path_xy`` (WKT or any PROJ string), named in the ``crs`` member; it also
        sets the rounding of the coordinates (:func:`coordinate_decimals`).

    Returns
    -------
    pathlib.Path
    """
    xy = np.asarray(route.path_xy, dtype=np.float64)
    if xy.ndim != 2 or xy.shape[1] != 2 or len(xy) == 0:
        raise InputError(f"route path must be a non-empty (K, 2) array, got shape {xy.shape}")
    # ~1 mm: cell centres (origin + (col + 0.5) * cell size) carry float noise in their last bits.
    xy = np.round(xy, coordinate_decimals(crs))
    coords = xy.tolist() if len(xy) > 1 else [xy[0].tolist(), xy[0].tolist()]
    props = {"cost": _num(route.cost), "length_m": _num(route.length_m), "planner": route.planner,
             "legs": [{"leg": lg.index, "cost": _num(lg.cost), "length_m": _num(lg.length_m)}
                      for lg in getattr(route, "legs", [])]}
    line = {"type": "LineString", "coordinates": coords}
    features = [{"type": "Feature", "geometry": line, "properties": props}]
    wp_rc = np.asarray(getattr(route, "waypoints_rc", np.empty((0, 2))))
    if len(wp_rc):
        # Waypoints as their cell centres, which are also the vertices the path passes through.
        rc = np.asarray(route.path_rc)
        for n, cell in enumerate(wp_rc, start=1):
            hit = np.flatnonzero((rc[:, 0] == cell[0]) & (rc[:, 1] == cell[1]))
            if hit.size:
                pt = {"type": "Point", "coordinates": xy[hit[0]].tolist()}
                features.append({"type": "Feature", "geometry": pt, "properties": {"waypoint": n}})
    doc: dict = {"type": "FeatureCollection", "name": "route"}
    member = crs_member(crs)
    if member:
        doc["crs"] = member
    doc["features"] = features
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(doc) + "\n")
    return Path(path)


def _load(path) -> dict:
    p = require_file(path, "GeoJSON file")
    try:
        doc = json.loads(p.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise InputError(f"{p} is not valid JSON ({err}); give a GeoJSON file") from None
    if not isinstance(doc, dict) or doc.get("type") not in ("FeatureCollection", "Feature"):
        raise InputError(f"{p} is not a GeoJSON Feature or FeatureCollection")
    return doc


def _features(doc: dict) -> list[dict]:
    if doc["type"] == "Feature":
        return [doc]
    feats = doc.get("features")
    if not isinstance(feats, list):
        raise InputError("GeoJSON FeatureCollection has no 'features' list")
    return feats


def read_route_geojson(path) -> RouteFeature:
    """Read a route written by :func:`write_route_geojson` (or any GeoJSON with a LineString feature).

    Raises
    ------
    InputError
        If the file holds no LineString feature.
    """
    doc = _load(path)
    feats = _features(doc)
    line = next((f for f in feats if (f.get("geometry") or {}).get("type") == "LineString"), None)
    if line is None:
        raise InputError(f"{path} holds no LineString feature; is it a route written by aerialmap plan?")
    props = dict(line.get("properties") or {})
    xy = np.asarray(line["geometry"]["coordinates"], dtype=np.float64)[:, :2]
    pts = [(f["properties"]["waypoint"], f["geometry"]["coordinates"][:2]) for f in feats
           if (f.get("geometry") or {}).get("type") == "Point" and "waypoint" in (f.get("properties") or {})]
    wps = np.asarray([c for _, c in sorted(pts)], dtype=np.float64).reshape(-1, 2)

    def _f(key):
        v = props.get(key)
        return float("nan") if v is None else float(v)

    return RouteFeature(path_xy=xy, cost=_f("cost"), length_m=_f("length_m"),
                        planner=str(props.get("planner", "")), crs=_crs_from_member(doc), properties=props,
                        waypoints_xy=wps)


def read_features(path) -> tuple[list[tuple[object, dict]], str | None]:
    """All features of a GeoJSON file as ``([(shapely geometry, properties), ...], crs)``.

    ``crs`` is the legacy ``crs`` member as ``AUTH:CODE`` (or WKT), ``None`` when absent (RFC 7946: WGS 84).
    Features without geometry are skipped.
    """
    from shapely.geometry import shape

    doc = _load(path)
    out = []
    for i, f in enumerate(_features(doc)):
        geom = f.get("geometry")
        if not geom:
            continue
        try:
            out.append((shape(geom), dict(f.get("properties") or {})))
        except (KeyError, ValueError, TypeError, AttributeError) as err:
            raise InputError(f"feature {i} of {path} has an invalid geometry ({err}); fix or remove it") \
                from None
    return out, _crs_from_member(doc)


def read_polygons(path) -> tuple[list[tuple[object, dict]], str | None]:
    """Polygon and MultiPolygon features of a GeoJSON file, as :func:`read_features` returns them."""
    feats, crs = read_features(path)
    return [(g, p) for g, p in feats if g.geom_type in ("Polygon", "MultiPolygon")], crs


def read_points(path) -> tuple[np.ndarray, list[dict], str | None]:
    """Point features of a GeoJSON file as ``(xy (N, 2) array, properties, crs)``."""
    feats, crs = read_features(path)
    pts = [(g, p) for g, p in feats if g.geom_type == "Point"]
    xy = np.asarray([(g.x, g.y) for g, _ in pts], dtype=np.float64).reshape(-1, 2)
    return xy, [p for _, p in pts], crs
