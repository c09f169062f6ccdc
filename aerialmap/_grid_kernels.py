"""numba kernel of the lattice index beside :class:`aerialmap.grid.Grid`: the one flat-cell-index pass every
stage uses for large point sets (``Grid.flat_index``; the ground filter's rasters with 32-bit indices)."""

from __future__ import annotations

import math

import numba as nb
import numpy as np

# numba tries TBB first and warns when the installed TBB is too old; OpenMP and workqueue need no extra
# library. Only the order of preference changes (a user's NUMBA_THREADING_LAYER still wins).
if nb.config.THREADING_LAYER == "default":
    nb.config.THREADING_LAYER_PRIORITY = ["omp", "workqueue", "tbb"]


@nb.njit(parallel=True, cache=True, nogil=True)
def flat_cell_index(x, y, cell, row0, col0, rows, cols, out):
    """:meth:`aerialmap.grid.Grid.flat_index` in one pass into ``out`` (int64, or int32 for grids below
    2**31 cells): ``floor(y / cell)`` and ``floor(x / cell)`` on the global lattice, -1 outside the grid (no
    temporaries of the points' size)."""
    n = x.shape[0]
    for i in nb.prange(n):
        r = row0 - np.int64(math.floor(y[i] / cell))
        c = np.int64(math.floor(x[i] / cell)) - col0
        out[i] = r * cols + c if (r >= 0 and r < rows and c >= 0 and c < cols) else -1
