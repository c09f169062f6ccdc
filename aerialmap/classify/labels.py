"""Training labels on the grid from per-point classes (ASPRS codes in LAS): a pure stage.

A label raster is an int16 (rows, cols) array of class indices, ``-1`` where a cell has no label. Label
files (GeoJSON polygons, label GeoTIFFs) are read onto the grid by :mod:`aerialmap.io.labels`.
"""

from __future__ import annotations

import numpy as np

from ..classes import ClassList
from ..errors import LabelError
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
