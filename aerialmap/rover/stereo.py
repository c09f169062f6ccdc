"""Range features of rover stereo data: 3-D points from a disparity (or height) image, then per patch the
least-squares plane normal and the max - min height (multi-sensor paper).

Camera frame of :func:`points_from_disparity`: x right, y down, z forward (metres), so "up" is ``-y``. The
frame
of :func:`points_from_height` is x east (columns), y north (rows upward), z up.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputError


@dataclass(frozen=True)
class StereoCalibration:
    """Rectified stereo pair: focal length and principal point (pixels), baseline (m), principal-point offset
    between the two cameras (``doffs``, pixels; depth = focal * baseline / (disparity + doffs))."""

    focal: float
    cx: float
    cy: float
    baseline: float
    doffs: float = 0.0


#: Calibration of ``skimage.data.stereo_motorcycle`` (Middlebury 2014, down-sampled 4x; from its docstring).
MOTORCYCLE = StereoCalibration(focal=994.978, cx=311.193, cy=254.877, baseline=0.193001, doffs=31.086)


def points_from_disparity(disparity: np.ndarray, calib: StereoCalibration) -> np.ndarray:
    """Camera-frame 3-D point of every pixel of a disparity image.

    Parameters
    ----------
    disparity : (H, W) array
        Disparity in pixels; non-finite or non-positive total disparity (``d + doffs <= 0``) gives NaN points.
    calib : StereoCalibration

    Returns
    -------
    (H, W, 3) float64 array of (x, y, z) in metres
    """
    d = np.asarray(disparity, dtype=np.float64)
    if d.ndim != 2:
        raise InputError(f"disparity must be a 2-D array, got shape {d.shape}")
    total = d + calib.doffs
    ok = np.isfinite(total) & (total > 0)
    z = np.where(ok, calib.focal * calib.baseline / np.where(ok, total, 1.0), np.nan)
    v, u = np.mgrid[0 : d.shape[0], 0 : d.shape[1]].astype(np.float64)
    x = (u - calib.cx) * z / calib.focal
    y = (v - calib.cy) * z / calib.focal
    return np.stack([x, y, z], axis=-1)


def points_from_height(height: np.ndarray, *, pixel_size: float) -> np.ndarray:
    """Points (x east, y north, z up) of a height image sampled every ``pixel_size`` metres (row 0 north)."""
    h = np.asarray(height, dtype=np.float64)
    if h.ndim != 2:
        raise InputError(f"height image must be 2-D, got shape {h.shape}")
    r, c = np.mgrid[0 : h.shape[0], 0 : h.shape[1]].astype(np.float64)
    return np.stack([c * pixel_size, (h.shape[0] - 1 - r) * pixel_size, h], axis=-1)


def range_features(
    points: np.ndarray, *, patch: int, up: tuple[float, float, float] = (0.0, 0.0, 1.0), min_points: int = 3
) -> np.ndarray:
    """Plane normal and height range of every ``patch x patch`` block of an organised point image.

    The normal is the least-squares (total least squares) plane normal of the block's valid points, i.e. the
    eigenvector of the smallest eigenvalue of their covariance, oriented so that it points along ``up``. The
    height range is ``max - min`` of the points' coordinate along ``up``.

    Parameters
    ----------
    points : (H, W, 3) array
        NaN rows are missing points.
    patch : int
        Block edge in pixels.
    up : 3-tuple
        The vertical direction of the points' frame (``(0, -1, 0)`` for camera frames).
    min_points : int
        Blocks with fewer valid points get NaN features.

    Returns
    -------
    (rows * cols, 5) float64 array
        ``[n_x, n_y, n_z, n . up, height range]`` per block, row-major.
    """
    P = np.asarray(points, dtype=np.float64)
    if P.ndim != 3 or P.shape[2] != 3:
        raise InputError(f"points must be an (H, W, 3) array, got shape {P.shape}")
    w = int(patch)
    if w < 2:
        raise InputError(f"range patch must be at least 2 pixels, got {patch}")
    rows, cols = P.shape[0] // w, P.shape[1] // w
    if rows == 0 or cols == 0:
        raise InputError(f"point image of {P.shape[0]}x{P.shape[1]} is smaller than one {w}x{w} patch")
    u = np.asarray(up, dtype=np.float64)
    u = u / np.linalg.norm(u)
    blocks = P[: rows * w, : cols * w].reshape(rows, w, cols, w, 3).transpose(0, 2, 1, 3, 4)
    blocks = blocks.reshape(rows * cols, w * w, 3)
    valid = np.all(np.isfinite(blocks), axis=2)
    n_valid = valid.sum(axis=1)
    filled = np.where(valid[..., None], blocks, 0.0)
    mean = filled.sum(axis=1) / np.maximum(n_valid, 1)[:, None]
    cen = np.where(valid[..., None], blocks - mean[:, None, :], 0.0)
    cov = np.einsum("nki,nkj->nij", cen, cen) / np.maximum(n_valid, 1)[:, None, None]
    _, vecs = np.linalg.eigh(cov)
    normal = vecs[:, :, 0]
    normal = normal * np.where(normal @ u < 0, -1.0, 1.0)[:, None]
    h = np.where(valid, blocks @ u, np.nan)
    with np.errstate(all="ignore"):
        hr = np.nanmax(np.where(valid, h, -np.inf), axis=1) - np.nanmin(np.where(valid, h, np.inf), axis=1)
    out = np.concatenate([normal, (normal @ u)[:, None], hr[:, None]], axis=1)
    out[n_valid < max(3, min_points)] = np.nan
    return out
