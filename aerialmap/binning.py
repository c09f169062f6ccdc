"""Streaming binning: per-cell statistics of a point cloud given chunk by chunk (files larger than memory).

Only the per-cell accumulators (a few arrays of the grid's size) are held; points pass through once. The
chunks come from :func:`aerialmap.io.pointcloud.iter_points` (this module opens no file).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from .grid import Grid
from .io.pointcloud import PointCloud


@dataclass
class CellStats:
    """Per-cell counts and elevation statistics on ``grid`` (NaN where a cell has no point)."""

    grid: Grid
    count: np.ndarray  # int64
    zmin: np.ndarray
    zmax: np.ndarray
    zmean: np.ndarray


def accumulate_cells(chunks: Iterable[PointCloud], grid: Grid) -> CellStats:
    """Bin the points of every chunk into ``grid``; points outside the grid are skipped.

    The result does not depend on how the points are split into chunks.
    """
    n = grid.size
    count = np.zeros(n, dtype=np.int64)
    zsum = np.zeros(n, dtype=np.float64)
    zmin = np.full(n, np.inf)
    zmax = np.full(n, -np.inf)
    for ch in chunks:
        idx = grid.flat_index(ch.x, ch.y)
        keep = idx >= 0
        idx, z = idx[keep], ch.z[keep]
        count += np.bincount(idx, minlength=n)
        zsum += np.bincount(idx, weights=z, minlength=n)
        np.minimum.at(zmin, idx, z)
        np.maximum.at(zmax, idx, z)
    has = count > 0
    with np.errstate(invalid="ignore", divide="ignore"):
        zmean = np.where(has, zsum / np.maximum(count, 1), np.nan)
    shape = grid.shape
    return CellStats(grid, count.reshape(shape), np.where(has, zmin, np.nan).reshape(shape),
                     np.where(has, zmax, np.nan).reshape(shape), zmean.reshape(shape))
