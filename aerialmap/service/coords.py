"""Coordinates of requests: CRS parsing (cached), request points to map points and back, off-map checks,
and the GeoJSON Feature of a route."""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from .catalog import MapInfo
from .worker import FieldError


@lru_cache(maxsize=64)
def _transformer(src: str, dst: str):
    from pyproj import CRS, Transformer

    return Transformer.from_crs(CRS.from_user_input(src), CRS.from_user_input(dst), always_xy=True)


@lru_cache(maxsize=64)
def _parse_crs(text: str):
    from pyproj import CRS

    return CRS.from_user_input(text)


def check_crs(crs: str | None, info: MapInfo) -> str | None:
    """The request CRS, or None when coordinates are in the map CRS."""
    if crs is None:
        return None
    try:
        want = _parse_crs(crs)
    except Exception:  # noqa: BLE001 - any PROJ failure means the string is not a usable CRS
        raise FieldError("crs", f"invalid CRS {crs[:80]!r}; give e.g. EPSG:4326 or omit it to use the map's "
                         f"CRS ({info.crs_name})", "bad_crs") from None
    if want.is_compound or len(want.axis_info) != 2 or not (want.is_geographic or want.is_projected):
        raise FieldError("crs", f"{crs[:80]!r} is a {want.type_name}, not a 2-D horizontal CRS; give a "
                         "geographic 2-D (e.g. EPSG:4326) or projected CRS, or omit it to use the map's "
                         f"CRS ({info.crs_name})", "bad_crs")
    if info.grid.crs is None:
        raise FieldError("crs", f"map '{info.id}' has no CRS, so coordinates in {crs[:80]!r} cannot be "
                         "placed on it; omit 'crs' and give map coordinates", "bad_crs")
    if want == _parse_crs(info.grid.crs):
        return None
    return crs


def to_map(points, crs: str | None, info: MapInfo, field: str) -> np.ndarray:
    """Points of a request (in ``crs``; None = map CRS) in the map CRS, checked finite."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    if crs is not None:
        try:
            x, y = _transformer(crs, info.grid.crs).transform(p[:, 0], p[:, 1])
        except Exception:  # noqa: BLE001 - PROJ errors for points outside the CRS's domain
            x = y = np.full(len(p), np.nan)
        p = np.stack([np.asarray(x, float), np.asarray(y, float)], axis=1)
    bad = np.flatnonzero(~np.isfinite(p).all(axis=1))
    if bad.size:
        i = int(bad[0])
        name = f"{field}[{i}]" if len(p) > 1 else field
        raise FieldError(name, f"{name} cannot be transformed from {crs} to the map CRS; check the "
                         "coordinates and their order (x/lon first)", "bad_waypoint")
    return p


def _fmt_bounds(crs: str | None, info: MapInfo, geographic: bool = False) -> str:
    """The map's outer bounds as text, in ``crs`` (None = map CRS), rounded like the coordinates (6 decimals
    and lon/lat when ``geographic``)."""
    xmin, ymin, xmax, ymax = info.grid.bounds
    if crs is not None:
        try:
            xmin, ymin, xmax, ymax = _transformer(info.grid.crs, crs).transform_bounds(xmin, ymin, xmax, ymax)
        except Exception:  # noqa: BLE001 - a CRS the bounds cannot be transformed into: give map bounds
            return f"{_fmt_bounds(None, info)} in the map CRS ({info.crs_name})"
    nd = 6 if geographic else 3
    ax, ay = ("lon", "lat") if geographic else ("x", "y")
    return f"{ax} {xmin:.{nd}f}..{xmax:.{nd}f}, {ay} {ymin:.{nd}f}..{ymax:.{nd}f}"


def check_on_map(given, p_map: np.ndarray, crs: str | None, info: MapInfo, names: list[tuple[str, str]],
                 given_crs: str | None = None):
    """Raise ``bad_waypoint`` for the first point off the map (``names``: (field, label) per point).

    ``crs`` is the request CRS as :func:`check_crs` returns it (None: the map's), ``given_crs`` the string
    the client sent (None: none). The point and the map bounds are reported in the CRS the point was given
    in, and the hint to set a CRS only when none was.
    """
    g = info.grid
    r, c = g.world_to_cell(p_map[:, 0], p_map[:, 1])
    inside = g.contains_cell(r, c)
    if inside.all():
        return
    i = int(np.flatnonzero(~inside)[0])
    fld, label = names[i]
    x, y = (float(v) for v in given[i])
    label_crs = given_crs if given_crs is not None else crs
    geographic = label_crs is not None and bool(_parse_crs(label_crs).is_geographic)
    nd = 6 if geographic else 3
    where = f" in {label_crs[:80]}" if label_crs is not None else ""
    hint = f"in {label_crs[:80]}" if label_crs is not None else "in its CRS (or set the waypoint CRS)"
    bounds = _fmt_bounds(crs, info, geographic)
    raise FieldError(fld, f"{label} ({x:.{nd}f}, {y:.{nd}f}){where} is off the map ({bounds}); give coordinates "
                     f"inside the cost map, {hint}", "bad_waypoint")


def from_map(points: np.ndarray, crs: str | None, info: MapInfo) -> list[list[float]]:
    """Map-CRS points as JSON coordinates in ``crs`` (None = map CRS)."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    if crs is not None and len(p):
        x, y = _transformer(info.grid.crs, crs).transform(p[:, 0], p[:, 1])
        p = np.stack([np.asarray(x, float), np.asarray(y, float)], axis=1)
    return p.tolist()


def _crs_label(crs: str | None, info: MapInfo) -> str | None:
    return info.crs_name if crs is None else crs


def route_feature(result: dict, info: MapInfo, crs: str | None, *, session: str | None = None) -> dict:
    """GeoJSON Feature of a worker's route result."""
    props = {"cost": result["cost"], "length_m": result["length_m"], "planner": result["planner"],
             "map": info.id, "crs": _crs_label(crs, info), "legs": result.get("legs", [])}
    coords = from_map(result["path_xy"], crs, info)
    if len(coords) == 1:  # start == goal: RFC 7946 needs two positions in a LineString
        coords = [coords[0], list(coords[0])]
    if session is not None:
        props.update(session=session, expanded_cells=result.get("expanded_cells"),
                     replans=result.get("replans"))
        props["legs"] = [{"cost": result["cost"], "length_m": result["length_m"]}]
    return {"type": "Feature", "geometry": {"type": "LineString", "coordinates": coords}, "properties": props}
