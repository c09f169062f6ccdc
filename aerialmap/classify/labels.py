"""Training labels on the grid: from per-point classes (ASPRS codes in LAS), GeoJSON polygons or a raster.

A label raster is an int16 (rows, cols) array of class indices, ``-1`` where a cell has no label.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..classes import ClassList
from ..errors import InputError, LabelError, MissingPathError
from ..grid import Grid


def majority_per_cell(idx: np.ndarray, point_class: np.ndarray, n_cells: int, n_classes: int) -> np.ndarray:
    """Majority class of the points of each cell (ties: the lower class index); -1 for cells without any.

    Points with a negative class are ignored.
    """
    keep = point_class >= 0
    flat = idx[keep].astype(np.int64) * n_classes + point_class[keep].astype(np.int64)
    votes = np.bincount(flat, minlength=n_cells * n_classes).reshape(n_cells, n_classes)
    out = np.argmax(votes, axis=1).astype(np.int16)
    out[votes.sum(axis=1) == 0] = -1
    return out


def labels_from_point_classes(x: np.ndarray, y: np.ndarray, point_class: np.ndarray, grid: Grid,
                              n_classes: int) -> np.ndarray:
    """Label raster from a class index per point (majority per cell); points outside the grid are ignored."""
    idx = grid.flat_index(x, y)
    inside = idx >= 0
    return majority_per_cell(idx[inside], np.asarray(point_class)[inside], grid.size, n_classes).reshape(grid.shape)


def labels_from_asprs(x: np.ndarray, y: np.ndarray, classification: np.ndarray | None, grid: Grid,
                      classes: ClassList) -> np.ndarray:
    """Label raster from the ASPRS classes stored in a LAS file, mapped through the class list.

    Codes that the class list does not map (e.g. 1 unclassified, 7 noise, 64+) are ignored.
    """
    if classification is None:
        raise LabelError("the point cloud has no classification field; use --labels with polygons or a raster")
    mapped = classes.asprs_lut[np.asarray(classification, dtype=np.int64) & 0xFF]
    if (mapped < 0).all():
        codes = np.unique(classification)[:12].tolist()
        raise LabelError(f"none of the ASPRS codes in the data ({codes}) maps to a class of '{classes.name}'; "
                         f"edit the class list's asprs codes")
    return labels_from_point_classes(x, y, mapped, grid, len(classes.classes))


def labels_from_polygons(path, grid: Grid, class_names: list[str], *, prop: str = "class") -> np.ndarray:
    """Rasterise GeoJSON polygons whose ``prop`` property names a class (later features win on overlap).

    Polygon coordinates must be in the grid's CRS (or the GeoJSON must say its CRS in a ``crs`` member).
    """
    from rasterio.features import rasterize
    from shapely.geometry import shape

    p = Path(path)
    if not p.is_file():
        raise MissingPathError(f"label file not found: {p} (check the path)")
    try:
        gj = json.loads(p.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise InputError(f"{p} is not valid GeoJSON; fix the file") from None
    feats = gj.get("features", [gj] if gj.get("type") == "Feature" else [])
    shapes = []
    for i, f in enumerate(feats):
        name = (f.get("properties") or {}).get(prop)
        if name is None:
            raise LabelError(f"{p}: feature {i} has no '{prop}' property; give each polygon its class name")
        if name not in class_names:
            raise LabelError(f"{p}: feature {i} has class '{name}', not in the class list ({', '.join(class_names)})")
        geom = shape(f["geometry"])
        shapes.append((geom, class_names.index(name)))
    if not shapes:
        raise LabelError(f"{p} holds no polygon features")
    crs_member = (gj.get("crs") or {}).get("properties", {}).get("name")
    if crs_member and grid.crs:
        from pyproj import CRS, Transformer
        from shapely.ops import transform as shp_transform

        src, dst = CRS.from_user_input(crs_member), CRS.from_user_input(grid.crs)
        if src != dst:
            tr = Transformer.from_crs(src, dst, always_xy=True)
            shapes = [(shp_transform(tr.transform, g), v) for g, v in shapes]
    out = rasterize(shapes, out_shape=grid.shape, transform=grid.transform, fill=-1, dtype="int16")
    return out.astype(np.int16)


def labels_from_raster(path, grid: Grid, class_names: list[str]) -> np.ndarray:
    """Label raster from a GeoTIFF of class indices (nodata or values outside the class list = unlabelled),
    resampled (nearest) onto ``grid``."""
    import rasterio
    from rasterio.warp import Resampling, reproject

    p = Path(path)
    if not p.is_file():
        raise MissingPathError(f"label raster not found: {p} (check the path)")
    with rasterio.open(p) as src:
        data = src.read(1)
        nd = src.nodata
        lab = data.astype(np.int32)
        if nd is not None:
            lab[data == nd] = -1
        lab[(lab < 0) | (lab >= len(class_names))] = -1
        out = np.full(grid.shape, -1, dtype=np.int32)
        reproject(lab, out, src_transform=src.transform, src_crs=src.crs or grid.crs, dst_transform=grid.transform,
                  dst_crs=grid.crs or src.crs, resampling=Resampling.nearest, src_nodata=-1, dst_nodata=-1)
    return out.astype(np.int16)
