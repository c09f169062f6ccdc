"""Window statistics: mean and std of each per-cell feature over a square window of valid cells.

The work is done by the compiled kernels of :mod:`._cell_kernels` (float64 sums, parallel over rows), which
compute a range of rows from the rows around it, bit for bit as the whole grid would.
"""

from __future__ import annotations

import numpy as np

from ..errors import InputError
from ._cell_kernels import window_features


def _check_window(size: int) -> int:
    if size < 1 or size % 2 == 0:
        raise InputError(f"window size must be an odd positive number of cells, got {size}")
    return size // 2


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
    out_mean, out_std : (rows, cols, F) float32 arrays, optional
        Where to write the results (e.g. views into a larger feature cube).

    Returns
    -------
    mean, std : (rows, cols, F) float32 arrays, NaN where invalid
    valid : (rows, cols) bool array; a cell is valid when at least ``min_valid`` cells of its window hold a
        value of every feature (so small gaps between points are classified from their neighbours).
    """
    half = _check_window(size)
    if raw.ndim != 3:
        raise InputError(f"features must be (rows, cols, F), got shape {raw.shape}")
    rows, cols, nf = raw.shape
    raw32 = np.ascontiguousarray(raw, dtype=np.float32)
    out = np.empty((rows, cols, 2 * nf), dtype=np.float32)
    valid = np.empty((rows, cols), dtype=np.bool_)
    window_features(raw32, half, float(min_valid), 0, rows, out, 0, nf, -1, valid)
    mean = out[:, :, :nf] if out_mean is None else out_mean
    std = out[:, :, nf:] if out_std is None else out_std
    if out_mean is not None:
        out_mean[...] = out[:, :, :nf]
    if out_std is not None:
        out_std[...] = out[:, :, nf:]
    return mean, std, valid


def neighbour_mean(values: np.ndarray, valid: np.ndarray, *, size: int = 5, include_centre: bool = False) -> np.ndarray:
    """Mean of ``values`` (rows, cols, K) over the valid cells of each cell's window (context features).

    Cells whose window holds no other valid cell get the cell's own value.
    """
    from ..classify._chain_kernels import neighbour_mean as _neighbour_mean_kernel

    half = _check_window(size)
    v = np.ascontiguousarray(values, dtype=np.float32)
    out = np.empty(v.shape, dtype=np.float32)
    _neighbour_mean_kernel(v, np.ascontiguousarray(valid, dtype=np.bool_), half, bool(include_centre), 0,
                           v.shape[0], out)
    return out
