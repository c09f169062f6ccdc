"""Window statistics: mean and std of each per-cell feature over a square window of valid cells."""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from ..errors import InputError


def window_mean_std(raw: np.ndarray, *, size: int = 5, min_valid: int = 3, out_mean: np.ndarray | None = None,
                    out_std: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean and standard deviation of each feature over the ``size`` x ``size`` window of valid cells.

    Parameters
    ----------
    raw : (rows, cols, F) float array
        Per-cell features, NaN where a cell has no value.
    size : int
        Odd window edge in cells (5 in the paper).
    min_valid : int
        A cell with fewer valid cells in its window is invalid (left unclassified).

    Returns
    -------
    mean, std : (rows, cols, F) float32 arrays, NaN where invalid
    valid : (rows, cols) bool array; a cell is valid when at least ``min_valid`` cells of its window hold a
        value of every feature (so small gaps between points are classified from their neighbours).
    """
    if size < 1 or size % 2 == 0:
        raise InputError(f"window size must be an odd positive number of cells, got {size}")
    if raw.ndim != 3:
        raise InputError(f"features must be (rows, cols, F), got shape {raw.shape}")
    rows, cols, nf = raw.shape
    have = ~np.isnan(raw)
    cell_ok = have.all(axis=2)
    cnt_all = ndimage.uniform_filter(cell_ok.astype(np.float64), size=size, mode="constant") * (size * size)
    valid = np.rint(cnt_all) >= min_valid
    # outputs may be views into a larger feature cube (no copy when assembling it)
    mean = np.empty(raw.shape, dtype=np.float32) if out_mean is None else out_mean
    std = np.empty(raw.shape, dtype=np.float32) if out_std is None else out_std
    area = float(size * size)
    counts: list[tuple[np.ndarray, np.ndarray]] = []  # window counts per distinct data mask (usually 1-2)
    for f in range(nf):
        h = have[:, :, f]
        c = next((cc for hh, cc in counts if np.array_equal(hh, h)), None)
        if c is None:
            cnt = np.rint(ndimage.uniform_filter(h.astype(np.float64), size=size, mode="constant") * area)
            c = np.where(cnt > 0, cnt, 1.0)
            counts.append((h, c))
        v = np.where(h, raw[:, :, f], 0.0).astype(np.float64)
        mu = ndimage.uniform_filter(v, size=size, mode="constant")
        mu *= area
        mu /= c
        np.multiply(v, v, out=v)
        var = ndimage.uniform_filter(v, size=size, mode="constant")
        var *= area
        var /= c
        var -= mu * mu
        np.clip(var, 0.0, None, out=var)
        mean[:, :, f] = np.where(valid, mu, np.nan)
        std[:, :, f] = np.where(valid, np.sqrt(var), np.nan)
    return mean, std, valid


def neighbour_mean(values: np.ndarray, valid: np.ndarray, *, size: int = 5, include_centre: bool = False) -> np.ndarray:
    """Mean of ``values`` (rows, cols, K) over the valid cells of each cell's window (context features).

    Cells whose window holds no other valid cell get the cell's own value.
    """
    area = float(size * size)
    v = np.where(valid[:, :, None], values, 0.0).astype(np.float64)
    w = valid.astype(np.float64)
    cnt = ndimage.uniform_filter(w, size=size, mode="constant") * area
    out = np.empty(values.shape, dtype=np.float32)
    if not include_centre:
        cnt = cnt - w
    for k in range(values.shape[2]):
        s = ndimage.uniform_filter(v[:, :, k], size=size, mode="constant") * area
        if not include_centre:
            s = s - v[:, :, k]
        out[:, :, k] = np.where(cnt > 0.5, s / np.where(cnt > 0.5, cnt, 1.0), values[:, :, k])
    return out
