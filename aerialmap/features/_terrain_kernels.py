"""numba kernel of the geometry layer: per-cell counts of returns by height above ground, over sorted points.

Points are sorted by cell (``start`` offsets from :func:`aerialmap.features._pca_kernels.counting_sort`), so
one pass over each cell's points gives its counts; rows run in parallel and every cell is written by one
task only, so a strip of rows computes exactly what the whole grid computes for those rows.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from . import _pca_kernels  # noqa: F401  (sets numba's threading layer preference)


@nb.njit(parallel=True, cache=True)
def height_counts(start, hag, rn, nr, row_lo, row_hi, cols, edges, depth, out, at_count, at_above, at_top, at_deep,
                  at_last):
    """Per cell of rows ``row_lo .. row_hi - 1``: the number of returns (``out[..., at_count]``), the number
    at or above every edge (``out[..., at_above + k]`` for ``edges[k]``, ascending) and the highest height
    above ground (``out[..., at_top]``, NaN for an empty cell) and the number of returns at or above the first
    edge lying ``depth`` or more below that top (``out[..., at_deep]``) and the number of returns at or above
    the first edge that are the last (or only) return of their pulse (``out[..., at_last]``; NaN when ``rn``
    and ``nr``, the return numbers and numbers of returns, are empty). Points with a NaN height are
    skipped."""
    n_e = edges.size
    nan = np.float32(np.nan)
    has_returns = rn.size > 0
    for r in nb.prange(row_lo, row_hi):
        for c in range(cols):
            cell = r * cols + c
            n = 0
            top = -np.inf
            for k in range(n_e):
                out[r - row_lo, c, at_above + k] = 0.0
            for i in range(start[cell], start[cell + 1]):
                h = hag[i]
                if h != h:
                    continue
                n += 1
                if h > top:
                    top = h
                for k in range(n_e):
                    if h < edges[k]:
                        break
                    out[r - row_lo, c, at_above + k] += 1.0
            deep = 0
            last = 0
            if n > 0:
                lim = top - depth
                for i in range(start[cell], start[cell + 1]):
                    h = hag[i]
                    if h >= edges[0]:
                        if h <= lim:
                            deep += 1
                        if has_returns and rn[i] >= nr[i]:
                            last += 1
            out[r - row_lo, c, at_count] = n
            out[r - row_lo, c, at_top] = top if n > 0 else nan
            out[r - row_lo, c, at_deep] = deep
            out[r - row_lo, c, at_last] = last if has_returns else nan
