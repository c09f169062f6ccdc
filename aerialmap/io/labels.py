"""Label files read onto a grid: GeoJSON polygons (rasterised) and label GeoTIFFs (resampled).

A label raster is an int16 (rows, cols) array of class indices, ``-1`` where a cell has no label (the
same as :mod:`aerialmap.classify.labels` makes from the points' own classes).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..errors import InputError, LabelError, MissingPathError
from ..grid import Grid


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
