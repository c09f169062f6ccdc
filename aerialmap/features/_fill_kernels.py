"""numba kernels of the ground filter's gap fills (:mod:`aerialmap.features.ground_fill`).

Jacobi sweeps of the harmonic fill (:func:`jacobi_relax`) and the thin-plate fill's banded Cholesky
solves (:func:`thin_plate_blocks`; with the factors kept between calls, :func:`thin_plate_layout` and
:func:`thin_plate_blocks_stored`). They run in parallel (``prange``) over pieces whose arithmetic is
independent: the cells of a sweep (each reads only the previous sweep's values) and the blocks (gaps) of
the thin-plate fill, shared out among tasks with their own scratch. Every result is therefore the same
bit for bit whatever the number of threads.
"""

from __future__ import annotations

import numba
import numpy as np

from . import _pca_kernels  # noqa: F401  (sets numba's threading layer preference)

# As in _ground_kernels: no loop fusion, and at most one prange loop per function whose results reach
# the next loop only through memory written in place: numba 0.68 reordered two such loops of one
# function (a Jacobi sweep then read its output buffer before it was written). Such passes are functions
# of their own here (_jacobi_new, _thin_plate_tasks), called from a serial function.
PARALLEL = {"fusion": False}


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
        Sweeps; each reads the previous sweep's values only (order independent): the new values of a
        sweep are computed in parallel, then written back.
    """
    rc = unknown_rc
    k = rc.shape[0]
    new = np.empty(k)
    for _ in range(iterations):
        _jacobi_new(values, rc, new)  # in parallel
        for i in range(k):
            values[rc[i, 0], rc[i, 1]] = new[i]


@numba.njit(cache=True, nogil=True, parallel=PARALLEL)
def _jacobi_new(values: np.ndarray, rc: np.ndarray, new: np.ndarray) -> None:
    rows, cols = values.shape
    for i in numba.prange(rc.shape[0]):
        r = rc[i, 0]
        c = rc[i, 1]
        v = values[r, c]
        up = values[r - 1, c] if r > 0 else v
        dn = values[r + 1, c] if r < rows - 1 else v
        lf = values[r, c - 1] if c > 0 else v
        rt = values[r, c + 1] if c < cols - 1 else v
        new[i] = 0.25 * (up + dn + lf + rt)


@numba.njit(cache=True, nogil=True, inline="always")
def _lap_row(k: int, r: int, c: int, rows: int, cols: int, cell: np.ndarray, coef: np.ndarray) -> int:
    """Row ``k`` (cell ``(r, c)``) of the 5-point Laplacian with edge replication, duplicates merged;
    returns its length."""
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
def _cholesky_band(ab: np.ndarray, bw: int) -> None:
    """In place: banded Cholesky factor of the symmetric matrix whose lower band is ``ab[i, k] = A[i, i - k]``.

    ``ab[i, k]`` becomes ``L[i, i - k]``. Each entry is ``(A[i, j] - sum_p L[i, p] L[j, p]) / L[j, j]``
    with the sum taken term by term in increasing ``p``; four entries of a row are summed side by side
    (independent chains: the same operations in the same order as one at a time, bit for bit, ~3 x
    faster), the terms on entries of the same group added after them in order.
    """
    n = ab.shape[0]
    for i in range(n):
        lo = max(i - bw, 0)
        j = lo
        while j + 3 < i:
            s0 = ab[i, i - j]
            s1 = ab[i, i - j - 1]
            s2 = ab[i, i - j - 2]
            s3 = ab[i, i - j - 3]
            for p in range(lo, j):
                lip = ab[i, i - p]
                s0 -= lip * ab[j, j - p]
                s1 -= lip * ab[j + 1, j + 1 - p]
                s2 -= lip * ab[j + 2, j + 2 - p]
                s3 -= lip * ab[j + 3, j + 3 - p]
            v0 = s0 / ab[j, 0]
            ab[i, i - j] = v0
            s1 -= v0 * ab[j + 1, 1]
            v1 = s1 / ab[j + 1, 0]
            ab[i, i - j - 1] = v1
            s2 -= v0 * ab[j + 2, 2]
            s2 -= v1 * ab[j + 2, 1]
            v2 = s2 / ab[j + 2, 0]
            ab[i, i - j - 2] = v2
            s3 -= v0 * ab[j + 3, 3]
            s3 -= v1 * ab[j + 3, 2]
            s3 -= v2 * ab[j + 3, 1]
            ab[i, i - j - 3] = s3 / ab[j + 3, 0]
            j += 4
        while j < i:
            s = ab[i, i - j]
            for p in range(lo, j):
                s -= ab[i, i - p] * ab[j, j - p]
            ab[i, i - j] = s / ab[j, 0]
            j += 1
        s = ab[i, 0]
        for p in range(lo, i):
            s -= ab[i, i - p] * ab[i, i - p]
        ab[i, 0] = np.sqrt(s)


@numba.njit(cache=True, nogil=True)
def thin_plate_blocks(values: np.ndarray, cells: np.ndarray, block_ptr: np.ndarray, n_threads: int) -> None:
    """In place: each block of cells takes the thin-plate (biharmonic) fill, the other cells held fixed.

    The cells of block ``b`` are ``cells[block_ptr[b]:block_ptr[b + 1]]`` (flat indices into ``values``),
    in the order they are eliminated. They minimise the sum of squared 5-point Laplacians of the raster
    (edge replication) with every other cell held at its value before the call: ``(L^T L) u = 0`` on the
    block, solved by a banded Cholesky factorisation in the given order. Blocks read only the input
    values, so the result depends neither on the order of the blocks nor on the raster beyond them; two
    parts of a block that share no stencil get exactly the values they would get apart. The blocks are
    shared out among ``n_threads`` tasks run in parallel (largest first, each to the least loaded task;
    each task with its own scratch), which changes no value.
    """
    empty = np.zeros(0, dtype=np.int64)
    _thin_plate_tasks(values, cells, block_ptr, n_threads, 0, empty, np.zeros(0))


@numba.njit(cache=True, nogil=True)
def thin_plate_layout(values: np.ndarray, cells: np.ndarray, block_ptr: np.ndarray, n_threads: int) -> np.ndarray:
    """Where the factor of each block of :func:`thin_plate_blocks` starts in one flat array, for
    :func:`thin_plate_blocks_stored`: ``(blocks + 1,)`` int64 offsets (block ``b`` of ``n`` cells and
    bandwidth ``bw`` takes ``n (bw + 1)`` entries). The factors depend only on the cells and the raster's
    shape, not on its values."""
    n_blk = block_ptr.shape[0] - 1
    bws = np.zeros(n_blk, dtype=np.int64)
    _thin_plate_tasks(values, cells, block_ptr, n_threads, 1, bws, np.zeros(0))
    ab_ptr = np.zeros(n_blk + 1, dtype=np.int64)
    for b in range(n_blk):
        ab_ptr[b + 1] = ab_ptr[b] + (block_ptr[b + 1] - block_ptr[b]) * (bws[b] + 1)
    return ab_ptr


@numba.njit(cache=True, nogil=True)
def thin_plate_blocks_stored(values: np.ndarray, cells: np.ndarray, block_ptr: np.ndarray, n_threads: int,
                             ab_ptr: np.ndarray, factors: np.ndarray, factored: bool) -> None:
    """:func:`thin_plate_blocks` with the blocks' Cholesky factors kept in ``factors`` (zeros, laid out by
    :func:`thin_plate_layout`): computed there when not ``factored``, else read from there (the same
    cells and raster shape), so only the right-hand sides and the two triangular solves are computed
    again. The same values bit for bit."""
    _thin_plate_tasks(values, cells, block_ptr, n_threads, 3 if factored else 2, ab_ptr, factors)


@numba.njit(cache=True, nogil=True, parallel=PARALLEL)
def _thin_plate_tasks(values: np.ndarray, cells: np.ndarray, block_ptr: np.ndarray, n_threads: int, mode: int,
                      ab_ptr: np.ndarray, factors: np.ndarray) -> None:
    """The blocks of :func:`thin_plate_blocks` in parallel tasks. ``mode`` 0: factor each block and solve;
    1: only write each block's bandwidth to ``ab_ptr``; 2: factor into ``factors`` (at ``ab_ptr``) and
    solve; 3: solve with the factors in ``factors``."""
    rows, cols = values.shape
    flat_src = values.copy().ravel()
    flat_out = values.ravel()
    n_blk = block_ptr.shape[0] - 1
    nt = max(1, min(n_threads, n_blk))
    # share the blocks out: a block's work grows about as its cells squared (bandwidth ~ its short side)
    cost = np.empty(n_blk)
    for bb in range(n_blk):
        size_b = block_ptr[bb + 1] - block_ptr[bb]
        cost[bb] = float(size_b) * float(size_b)
    by_cost = np.argsort(-cost)
    owner = np.empty(n_blk, dtype=np.int64)
    load = np.zeros(nt)
    for q in range(n_blk):
        bb = by_cost[q]
        tt = np.argmin(load)
        owner[bb] = tt
        load[tt] += cost[bb]
    scratch = np.full((nt, values.size), -1, dtype=np.int64)
    for task in numba.prange(nt):
        local = scratch[task]
        cell_k = np.empty(5, dtype=np.int64)
        coef_k = np.empty(5)
        cand = np.empty(5, dtype=np.int64)
        cand_r = np.empty(5, dtype=np.int64)
        cand_c = np.empty(5, dtype=np.int64)
        for b in range(n_blk):
            if owner[b] != task:
                continue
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
                c = i - r * cols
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
            if mode == 1:
                ab_ptr[b] = bw
                for li in range(n):
                    local[cells[lo + li]] = -1
                continue
            if mode >= 2:
                ab = factors[ab_ptr[b]:ab_ptr[b + 1]].reshape((n, bw + 1))
            else:
                ab = np.zeros((n, bw + 1))
            build = mode != 3
            rhs = np.zeros(n)
            for li in range(n):
                i = cells[lo + li]
                r = i // cols
                c = i - r * cols
                # the Laplacian rows that hold cell i: its own and its neighbours' (distinct)
                nc = 0
                for t in range(5):
                    kr = r
                    kc = c
                    if t == 1 and r > 0:
                        kr = r - 1
                    elif t == 2 and r < rows - 1:
                        kr = r + 1
                    elif t == 3 and c > 0:
                        kc = c - 1
                    elif t == 4 and c < cols - 1:
                        kc = c + 1
                    k = kr * cols + kc
                    dup = False
                    for q in range(nc):
                        if cand[q] == k:
                            dup = True
                            break
                    if not dup:
                        cand[nc] = k
                        cand_r[nc] = kr
                        cand_c[nc] = kc
                        nc += 1
                for q in range(nc):
                    m = _lap_row(cand[q], cand_r[q], cand_c[q], rows, cols, cell_k, coef_k)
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
                            if build and lj <= li:
                                ab[li, li - lj] += a_ki * coef_k[p]
                        else:
                            rhs[li] -= a_ki * coef_k[p] * flat_src[j]
            # banded Cholesky, ab[i, k] = L[i, i - k]; then L y = rhs, L^T u = y
            if build:
                _cholesky_band(ab, bw)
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
