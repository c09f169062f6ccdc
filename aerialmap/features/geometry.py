"""Eigenvalue features of the local 3-D neighbourhood: scatter (l2), linear (l0 - l1), surface (l1 - l2).

Eigenvalues ``l0 >= l1 >= l2`` of the covariance of the points around each place are normalised by their
sum, so the features do not depend on the neighbourhood's size or the survey's density. Two ways:

* ``moments`` (O(N)): per-cell sums of 1, x, y, z and their products (one compiled pass over the points
  sorted by cell), summed over a square window of cells; each cell's covariance follows from the sums. No
  neighbour search. Sums are taken about each cell's own reference point and moved exactly to the window's
  centre, so they stay well conditioned and do not depend on the grid's origin.
* ``radius`` (default): per-point covariance of the points within a 3-D radius, averaged per cell, as in
  the paper; a compiled (numba) search over the points of the neighbouring cells, in parallel over blocks of rows.
* ``open3d``: the same through open3d's KD-tree (the reference implementation; slower).
"""

from __future__ import annotations

import numpy as np

from ..errors import InputError
from ..grid import Grid

PCA_NAMES = ("scatter", "linear", "surface")


def _eig_features(cov: np.ndarray) -> np.ndarray:
    """(n, 3, 3) covariances -> (n, 3) [l2, l0 - l1, l1 - l2] / (l0 + l1 + l2)."""
    ev = np.linalg.eigvalsh(cov)  # ascending: l2, l1, l0
    ev = np.clip(ev, 0.0, None)
    tot = ev.sum(axis=1)
    tot = np.where(tot > 0, tot, 1.0)
    l2, l1, l0 = ev[:, 0], ev[:, 1], ev[:, 2]
    return np.stack([l2 / tot, (l0 - l1) / tot, (l1 - l2) / tot], axis=1).astype(np.float32)


def pca_moments(x: np.ndarray, y: np.ndarray, z: np.ndarray, idx: np.ndarray | None, grid: Grid, *,
                radius_m: float = 0.6, min_points: int = 4, start: np.ndarray | None = None) -> np.ndarray:
    """Per-cell eigenvalue features from moment sums over the cells within ``radius_m`` (square window).

    Parameters
    ----------
    x, y, z : (n,) arrays
        Point coordinates.
    idx : (n,) int array
        Flat cell index of each point in ``grid`` (from :meth:`Grid.bin_points`).
    grid : Grid
        The feature grid.
    radius_m : float
        Half-width of the window in metres (rounded to whole cells, at least one cell).
    min_points : int
        Cells whose window holds fewer points get NaN.
    start : (grid.size + 1,) int array, optional
        When the points are already sorted by cell: the offset of every cell's points (``idx`` unused).

    Returns
    -------
    (rows, cols, 3) float32 array with NaN for cells without points or too few neighbours.
    """
    from ._pca_kernels import cell_moments, counting_sort, moment_features

    half = max(1, int(round(radius_m / grid.cell_size)))
    out = np.empty(grid.shape + (3,), dtype=np.float32)
    if len(x) == 0:
        out[:] = np.nan
        return out
    if start is None:
        order, start = counting_sort(np.asarray(idx, dtype=np.int64), grid.size)
        xs = np.ascontiguousarray(np.asarray(x, dtype=np.float64)[order])
        ys = np.ascontiguousarray(np.asarray(y, dtype=np.float64)[order])
        zs = np.ascontiguousarray(np.asarray(z, dtype=np.float64)[order])
    else:  # already sorted by cell
        xs, ys, zs = (np.ascontiguousarray(a, dtype=np.float64) for a in (x, y, z))
    # strips of rows (with the window's halo): the 13 sums per cell never exist for the whole grid
    step = max(1, 262_144 // max(1, grid.cols))
    for lo in range(0, grid.rows, step):
        hi = min(grid.rows, lo + step)
        lo2, hi2 = max(0, lo - half), min(grid.rows, hi + half)
        mom = np.empty((hi2 - lo2, grid.cols, 13))
        cell_moments(xs, ys, zs, start, grid.rows, grid.cols, float(grid.cell_size), float(grid.xmin),
                     float(grid.ymin), mom, lo2)
        moment_features(mom, half, float(min_points), out[lo:hi], lo - lo2)
    return out


def pca_radius(x: np.ndarray, y: np.ndarray, z: np.ndarray, idx: np.ndarray, grid: Grid, *,
               radius_m: float = 0.6, min_points: int = 3) -> np.ndarray:
    """Per-cell mean of per-point eigenvalue features of the points within ``radius_m`` (3-D ball).

    Points whose ball holds fewer than ``min_points`` points are ignored; a cell with no usable point gets
    NaN. Exact: every point within the radius is used (no neighbour cap).
    """
    from ._pca_kernels import counting_sort, radius_features_rows

    if radius_m <= 0:
        raise InputError(f"PCA radius must be positive, got {radius_m}")
    out = np.empty((grid.rows, grid.cols, 3), dtype=np.float32)
    if len(x) == 0:
        out[:] = np.nan
        return out
    order, start = counting_sort(np.asarray(idx, dtype=np.int64), grid.size)
    xs, ys, zs = (np.ascontiguousarray(np.asarray(a, dtype=np.float64)[order]) for a in (x, y, z))
    reach = int(np.ceil(radius_m / grid.cell_size))
    radius_features_rows(xs, ys, zs, start, 0, grid.rows, grid.rows, grid.cols, reach, float(radius_m),
                         int(min_points), out, 0, float(grid.cell_size), float(grid.xmin), float(grid.ymin))
    return out


def pca_open3d(x: np.ndarray, y: np.ndarray, z: np.ndarray, idx: np.ndarray, grid: Grid, *,
               radius_m: float = 0.6, max_nn: int = 1000) -> np.ndarray:
    """Per-cell mean of per-point eigenvalue features of the points within ``radius_m`` (open3d).

    Points with fewer than 3 points in their ball are ignored (open3d marks them with an identity
    covariance); a cell with no usable point gets NaN. ``max_nn`` caps the neighbours (open3d's hybrid search).
    """
    import open3d as o3d

    if radius_m <= 0:
        raise InputError(f"PCA radius must be positive, got {radius_m}")
    n = len(x)
    out = np.full((grid.size, 3), np.nan, dtype=np.float32)
    if n == 0:
        return out.reshape(grid.rows, grid.cols, 3)
    origin = np.array([x.min(), y.min(), z.min()])
    pts = np.column_stack([x - origin[0], y - origin[1], z - origin[2]])
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    tree = o3d.geometry.KDTreeFlann(pcd)
    del tree
    covs = np.asarray(o3d.geometry.PointCloud.estimate_point_covariances(
        pcd, o3d.geometry.KDTreeSearchParamHybrid(radius=radius_m, max_nn=max_nn)))
    feats = _eig_features(covs)
    # open3d gives points with fewer than 3 neighbours an identity covariance: no shape to speak of, drop them
    usable = ~np.all(covs.reshape(n, 9) == np.eye(3).ravel(), axis=1) & covs.reshape(n, 9).any(axis=1)
    cnt = np.bincount(idx[usable], minlength=grid.size).astype(np.float64)
    for j in range(3):
        s = np.bincount(idx[usable], weights=feats[usable, j], minlength=grid.size)
        with np.errstate(invalid="ignore", divide="ignore"):
            out[:, j] = np.where(cnt > 0, s / np.where(cnt > 0, cnt, 1), np.nan)
    return out.reshape(grid.rows, grid.cols, 3)
