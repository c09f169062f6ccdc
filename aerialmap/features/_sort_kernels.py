"""numba gathers of point arrays into cell order, on every core (numpy's fancy indexing is serial, and
for rows of a 2-D array several times slower)."""

from __future__ import annotations

import numba as nb
import numpy as np

from . import _pca_kernels  # noqa: F401  (sets numba's threading layer preference)


@nb.njit(parallel=True, cache=True, nogil=True)
def gather(a: np.ndarray, order: np.ndarray) -> np.ndarray:
    """``a[order]`` for a 1-D array, on every core."""
    out = np.empty(order.size, dtype=a.dtype)
    for i in nb.prange(order.size):
        out[i] = a[order[i]]
    return out


@nb.njit(parallel=True, cache=True, nogil=True)
def gather_rows(a: np.ndarray, order: np.ndarray) -> np.ndarray:
    """``a[order]`` for a 2-D array (rows gathered), on every core."""
    out = np.empty((order.size, a.shape[1]), dtype=a.dtype)
    for i in nb.prange(order.size):
        for j in range(a.shape[1]):
            out[i, j] = a[order[i], j]
    return out
