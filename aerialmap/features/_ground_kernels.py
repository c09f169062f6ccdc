"""numba kernels of the ground filter: raster loops that numpy would do with many full-array passes."""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True, nogil=True)
def jacobi_relax(values: np.ndarray, unknown_rc: np.ndarray, iterations: int) -> None:
    """In place: ``iterations`` Jacobi sweeps of the 4-neighbour mean over the listed cells.

    Parameters
    ----------
    values : (rows, cols) float64
        Raster; only the cells in ``unknown_rc`` change. A neighbour outside the raster counts as the cell
        itself (edge replication).
    unknown_rc : (k, 2) int64
        ``(row, col)`` of the cells to relax.
    iterations : int
        Sweeps; each reads the previous sweep's values only (order independent).
    """
    rows, cols = values.shape
    k = unknown_rc.shape[0]
    new = np.empty(k)
    for _ in range(iterations):
        for i in range(k):
            r = unknown_rc[i, 0]
            c = unknown_rc[i, 1]
            v = values[r, c]
            up = values[r - 1, c] if r > 0 else v
            dn = values[r + 1, c] if r < rows - 1 else v
            lf = values[r, c - 1] if c > 0 else v
            rt = values[r, c + 1] if c < cols - 1 else v
            new[i] = 0.25 * (up + dn + lf + rt)
        for i in range(k):
            values[unknown_rc[i, 0], unknown_rc[i, 1]] = new[i]


@numba.njit(cache=True, nogil=True)
def third_lowest(zmin: np.ndarray, half: int) -> np.ndarray:
    """Third-lowest finite value in the ``(2 half + 1)^2`` window of each finite cell (``inf`` otherwise).

    Empty cells are ``+inf`` in ``zmin`` and never count; the cell itself does.
    """
    rows, cols = zmin.shape
    out = np.full((rows, cols), np.inf)
    for r in range(rows):
        for c in range(cols):
            if not np.isfinite(zmin[r, c]):
                continue
            a = np.inf
            b = np.inf
            t = np.inf
            for rr in range(max(r - half, 0), min(r + half + 1, rows)):
                for cc in range(max(c - half, 0), min(c + half + 1, cols)):
                    v = zmin[rr, cc]
                    if v < t:
                        if v < b:
                            t = b
                            if v < a:
                                b = a
                                a = v
                            else:
                                b = v
                        else:
                            t = v
            out[r, c] = t
    return out


@numba.njit(cache=True, nogil=True, inline="always")
def _bilinear_at(raster: np.ndarray, fr: float, fc: float) -> float:
    rows, cols = raster.shape
    fr = min(max(fr, 0.0), rows - 1.0)
    fc = min(max(fc, 0.0), cols - 1.0)
    r0 = min(int(fr), max(rows - 2, 0))
    c0 = min(int(fc), max(cols - 2, 0))
    r1 = min(r0 + 1, rows - 1)
    c1 = min(c0 + 1, cols - 1)
    tr = fr - r0
    tc = fc - c0
    top = raster[r0, c0] + (raster[r0, c1] - raster[r0, c0]) * tc
    bot = raster[r1, c0] + (raster[r1, c1] - raster[r1, c0]) * tc
    return top + (bot - top) * tr


@numba.njit(cache=True, nogil=True)
def bilinear(raster: np.ndarray, x: np.ndarray, y: np.ndarray, col_origin: float, row_origin: float,
             inv_cell: float) -> np.ndarray:
    """Bilinear values of a raster (values at cell centres) at points, clamped at the outer centres.

    The fractional cell position of a point is ``(row_origin - y * inv_cell, x * inv_cell - col_origin)``.
    """
    n = x.shape[0]
    out = np.empty(n)
    for i in range(n):
        out[i] = _bilinear_at(raster, row_origin - y[i] * inv_cell, x[i] * inv_cell - col_origin)
    return out


@numba.njit(cache=True, nogil=True)
def height_above(raster: np.ndarray, x: np.ndarray, y: np.ndarray, z: np.ndarray, col_origin: float,
                 row_origin: float, inv_cell: float, out: np.ndarray) -> np.ndarray:
    """``z - bilinear(raster)`` at every point into ``out`` (float64 or float32), in one pass."""
    n = x.shape[0]
    for i in range(n):
        out[i] = z[i] - _bilinear_at(raster, row_origin - y[i] * inv_cell, x[i] * inv_cell - col_origin)
    return out


@numba.njit(cache=True, nogil=True)
def near_surface_sums(surface_tol: np.ndarray, x: np.ndarray, y: np.ndarray, z: np.ndarray,
                      keep: np.ndarray, idx: np.ndarray, col_origin: float, row_origin: float,
                      inv_cell: float, below: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Points kept and within the tolerance of the surface, both bilinear at the point, and their sums.

    Parameters
    ----------
    surface_tol : (rows, cols, 2) float64
        Surface elevation and tolerance per cell, interleaved so one point touches few cache lines.
    x, y, z, keep, idx : (n,) arrays
        Points, which of them may be ground, and their flat cell index.
    col_origin, row_origin, inv_cell : float
        Fractional cell position of a point: ``(row_origin - y * inv_cell, x * inv_cell - col_origin)``.
    below : float
        A point is accepted from ``below`` times the tolerance under the surface to the tolerance above it.

    Returns
    -------
    ground : (n,) bool
    sums : (rows * cols, 4) float64
        Per cell over the ground points: count, sum of z, sums of the row and column offsets from the
        cell centre (in cells).
    """
    n = x.shape[0]
    rows, cols = surface_tol.shape[0], surface_tol.shape[1]
    out = np.zeros(n, dtype=np.bool_)
    sums = np.zeros((rows * cols, 4))
    for i in range(n):
        if not keep[i]:
            continue
        fr_raw = row_origin - y[i] * inv_cell
        fc_raw = x[i] * inv_cell - col_origin
        fr = min(max(fr_raw, 0.0), rows - 1.0)
        fc = min(max(fc_raw, 0.0), cols - 1.0)
        r0 = min(int(fr), max(rows - 2, 0))
        c0 = min(int(fc), max(cols - 2, 0))
        r1 = min(r0 + 1, rows - 1)
        c1 = min(c0 + 1, cols - 1)
        tr = fr - r0
        tc = fc - c0
        w00 = (1.0 - tr) * (1.0 - tc)
        w01 = (1.0 - tr) * tc
        w10 = tr * (1.0 - tc)
        w11 = tr * tc
        s = (w00 * surface_tol[r0, c0, 0] + w01 * surface_tol[r0, c1, 0] + w10 * surface_tol[r1, c0, 0]
             + w11 * surface_tol[r1, c1, 0])
        t = (w00 * surface_tol[r0, c0, 1] + w01 * surface_tol[r0, c1, 1] + w10 * surface_tol[r1, c0, 1]
             + w11 * surface_tol[r1, c1, 1])
        d = z[i] - s
        if d <= t and d >= -below * t:
            j = idx[i]
            jr = j // cols  # one integer division per point (the column follows from it)
            out[i] = True
            sums[j, 0] += 1.0
            sums[j, 1] += z[i]
            sums[j, 2] += fr_raw - jr
            sums[j, 3] += fc_raw - (j - jr * cols)
    return out, sums


@numba.njit(cache=True, nogil=True)
def cell_index(x: np.ndarray, y: np.ndarray, cell: float, col0: int, row0: int, rows: int,
               cols: int) -> np.ndarray:
    """Flat row-major cell index of each point in a lattice grid (as :meth:`Grid.flat_index`, -1 outside)."""
    n = x.shape[0]
    out = np.empty(n, dtype=np.int32)  # rasters stay below 2**31 cells (MAX_RASTER_CELLS)
    for i in range(n):
        c = int(np.floor(x[i] / cell)) - col0
        r = row0 - int(np.floor(y[i] / cell))
        out[i] = r * cols + c if (0 <= r < rows and 0 <= c < cols) else -1
    return out


@numba.njit(cache=True, nogil=True)
def resample_separable(raster: np.ndarray, r0: np.ndarray, r1: np.ndarray, tr: np.ndarray, c0: np.ndarray,
                       c1: np.ndarray, tc: np.ndarray) -> np.ndarray:
    """Bilinear resampling with per-row and per-column indices and weights (one output allocation)."""
    rows, cols = r0.shape[0], c0.shape[0]
    out = np.empty((rows, cols))
    for i in range(rows):
        a = raster[r0[i]]
        b = raster[r1[i]]
        t = tr[i]
        for j in range(cols):
            top = a[c0[j]] + (a[c1[j]] - a[c0[j]]) * tc[j]
            bot = b[c0[j]] + (b[c1[j]] - b[c0[j]]) * tc[j]
            out[i, j] = top + (bot - top) * t
    return out


@numba.njit(cache=True, nogil=True, inline="always")
def _lap_row(k: int, rows: int, cols: int, cell: np.ndarray, coef: np.ndarray) -> int:
    """Row ``k`` of the 5-point Laplacian with edge replication, duplicates merged; returns its length."""
    r = k // cols
    c = k % cols
    cell[0] = k
    coef[0] = -4.0
    m = 1
    for t in range(4):
        if t == 0:
            j = (r - 1) * cols + c if r > 0 else k
        elif t == 1:
            j = (r + 1) * cols + c if r < rows - 1 else k
        elif t == 2:
            j = k - 1 if c > 0 else k
        else:
            j = k + 1 if c < cols - 1 else k
        found = False
        for q in range(m):
            if cell[q] == j:
                coef[q] += 1.0
                found = True
                break
        if not found:
            cell[m] = j
            coef[m] = 1.0
            m += 1
    return m


@numba.njit(cache=True, nogil=True)
def thin_plate_blocks(values: np.ndarray, cells: np.ndarray, block_ptr: np.ndarray) -> None:
    """In place: each block of cells takes the thin-plate (biharmonic) fill, the other cells held fixed.

    The cells of block ``b`` are ``cells[block_ptr[b]:block_ptr[b + 1]]`` (flat indices into ``values``),
    in the order they are eliminated. They minimise the sum of squared 5-point Laplacians of the raster
    (edge replication) with every other cell held at its value before the call: ``(L^T L) u = 0`` on the
    block, solved by a banded Cholesky factorisation in the given order. Blocks read only the input
    values, so the result depends neither on the order of the blocks nor on the raster beyond them; two
    parts of a block that share no stencil get exactly the values they would get apart.
    """
    rows, cols = values.shape
    flat_src = values.copy().ravel()
    flat_out = values.ravel()
    local = np.full(values.size, -1, dtype=np.int64)
    cell_k = np.empty(5, dtype=np.int64)
    coef_k = np.empty(5)
    cand = np.empty(5, dtype=np.int64)
    for b in range(block_ptr.shape[0] - 1):
        lo = block_ptr[b]
        n = block_ptr[b + 1] - lo
        if n == 0:
            continue
        for li in range(n):
            local[cells[lo + li]] = li
        # bandwidth: the largest distance in elimination order between two cells of one stencil
        bw = 0
        for li in range(n):
            i = cells[lo + li]
            r = i // cols
            c = i % cols
            for dr in range(-2, 3):
                for dc in range(-2, 3):
                    if abs(dr) + abs(dc) > 2:
                        continue
                    rr = r + dr
                    cc = c + dc
                    if 0 <= rr < rows and 0 <= cc < cols:
                        lj = local[rr * cols + cc]
                        if lj >= 0 and abs(lj - li) > bw:
                            bw = abs(lj - li)
        ab = np.zeros((n, bw + 1))
        rhs = np.zeros(n)
        for li in range(n):
            i = cells[lo + li]
            r = i // cols
            c = i % cols
            # the Laplacian rows that hold cell i: its own and its neighbours' (distinct)
            nc = 0
            for t in range(5):
                if t == 0:
                    k = i
                elif t == 1:
                    k = i - cols if r > 0 else i
                elif t == 2:
                    k = i + cols if r < rows - 1 else i
                elif t == 3:
                    k = i - 1 if c > 0 else i
                else:
                    k = i + 1 if c < cols - 1 else i
                dup = False
                for q in range(nc):
                    if cand[q] == k:
                        dup = True
                        break
                if not dup:
                    cand[nc] = k
                    nc += 1
            for q in range(nc):
                m = _lap_row(cand[q], rows, cols, cell_k, coef_k)
                a_ki = 0.0
                for p in range(m):
                    if cell_k[p] == i:
                        a_ki = coef_k[p]
                if a_ki == 0.0:
                    continue
                for p in range(m):
                    j = cell_k[p]
                    lj = local[j]
                    if lj >= 0:
                        if lj <= li:
                            ab[li, li - lj] += a_ki * coef_k[p]
                    else:
                        rhs[li] -= a_ki * coef_k[p] * flat_src[j]
        # banded Cholesky, ab[i, k] = L[i, i - k]; then L y = rhs, L^T u = y
        for i in range(n):
            for k in range(min(i, bw), 0, -1):
                j = i - k
                s = ab[i, k]
                for p in range(max(i - bw, 0), j):
                    s -= ab[i, i - p] * ab[j, j - p]
                ab[i, k] = s / ab[j, 0]
            s = ab[i, 0]
            for p in range(max(i - bw, 0), i):
                s -= ab[i, i - p] * ab[i, i - p]
            ab[i, 0] = np.sqrt(s)
        for i in range(n):
            s = rhs[i]
            for p in range(max(i - bw, 0), i):
                s -= ab[i, i - p] * rhs[p]
            rhs[i] = s / ab[i, 0]
        for i in range(n - 1, -1, -1):
            s = rhs[i]
            for p in range(i + 1, min(i + bw, n - 1) + 1):
                s -= ab[p, p - i] * rhs[p]
            rhs[i] = s / ab[i, 0]
        for li in range(n):
            flat_out[cells[lo + li]] = rhs[li]
            local[cells[lo + li]] = -1


@numba.njit(cache=True, nogil=True)
def kept_cell_minimum(idx: np.ndarray, z: np.ndarray, keep: np.ndarray, size: int) -> np.ndarray:
    """Minimum of ``z`` over the kept points of every flat cell (``+inf`` for cells without one); no
    point-sized temporaries (``cell_minimum(idx[keep], z[keep])`` in one pass)."""
    out = np.full(size, np.inf)
    for i in range(idx.shape[0]):
        if keep[i] and z[i] < out[idx[i]]:
            out[idx[i]] = z[i]
    return out


@numba.njit(cache=True, nogil=True)
def flag_below(idx: np.ndarray, z: np.ndarray, keep: np.ndarray, ref: np.ndarray, margin: float,
               flags: np.ndarray) -> int:
    """Set ``flags[i]`` for kept points more than ``margin`` below their cell's ``ref``; returns how many
    were newly set."""
    n_new = 0
    for i in range(idx.shape[0]):
        if keep[i] and not flags[i] and z[i] < ref[idx[i]] - margin:
            flags[i] = True
            n_new += 1
    return n_new
