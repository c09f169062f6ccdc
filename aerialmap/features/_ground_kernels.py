"""numba kernels of the ground filter: raster loops that numpy would do with many full-array passes.

The heavy kernels run in parallel (``prange``) over pieces whose arithmetic is independent: points (one
result each), raster rows, and runs of points sorted by cell that share no cell (:func:`cell_blocks`:
each cell's sums and minima are taken over the same points in the same order as in one serial pass).
Every result is therefore the same bit for bit whatever the number of threads. The kernels of the gap
fills (Jacobi relaxation, thin-plate solves) are :mod:`aerialmap.features._fill_kernels`.
"""

from __future__ import annotations

import numba
import numpy as np

# as in _pca_kernels: OpenMP before TBB (an old TBB warns); a user's NUMBA_THREADING_LAYER still wins.
# OpenMP also lets this filter's kernels run in a thread beside other parallel kernels (the PCA).
if numba.config.THREADING_LAYER == "default":
    numba.config.THREADING_LAYER_PRIORITY = ["omp", "workqueue", "tbb"]

MIN_BLOCK_POINTS = 65_536  # runs of fewer points are not worth a thread
# No loop fusion, and at most one prange loop per function whose results reach the next loop only
# through memory written in place: numba 0.68 reordered two such loops of one function (a Jacobi sweep,
# now in _fill_kernels, then read its output buffer before it was written). Such passes are functions
# of their own here, called in sequence from a serial function.
PARALLEL = {"fusion": False}


@numba.njit(cache=True, nogil=True, parallel=PARALLEL)
def point_bounds(x: np.ndarray, y: np.ndarray, z: np.ndarray, n_chunks: int) -> tuple[bool, np.ndarray]:
    """Whether every coordinate is finite, and ``(xmin, ymin, xmax, ymax, zmin, zmax)``: one pass over the
    points in ``n_chunks`` parallel chunks (minima and maxima are exact in any order)."""
    n = x.shape[0]
    part = np.empty((n_chunks, 7))
    for c in numba.prange(n_chunks):
        xmn = np.inf
        xmx = -np.inf
        ymn = np.inf
        ymx = -np.inf
        zmn = np.inf
        zmx = -np.inf
        bad = 0.0  # v - v is 0 for a finite v, NaN for inf or NaN
        for i in range(c * n // n_chunks, (c + 1) * n // n_chunks):
            xi = x[i]
            yi = y[i]
            zi = z[i]
            bad += (xi - xi) + (yi - yi) + (zi - zi)
            xmn = min(xmn, xi)
            xmx = max(xmx, xi)
            ymn = min(ymn, yi)
            ymx = max(ymx, yi)
            zmn = min(zmn, zi)
            zmx = max(zmx, zi)
        part[c, 0] = xmn
        part[c, 1] = ymn
        part[c, 2] = xmx
        part[c, 3] = ymx
        part[c, 4] = zmn
        part[c, 5] = zmx
        part[c, 6] = bad
    out = np.empty(6)
    out[0] = out[1] = out[4] = np.inf
    out[2] = out[3] = out[5] = -np.inf
    finite = True
    for c in range(n_chunks):
        finite = finite and part[c, 6] == 0.0
        for k in (0, 1, 4):
            out[k] = min(out[k], part[c, k])
        for k in (2, 3, 5):
            out[k] = max(out[k], part[c, k])
    return finite, out


@numba.njit(cache=True, nogil=True, parallel=PARALLEL)
def _run_cell_ranges(idx: np.ndarray, cuts: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """Smallest and largest (wrapped) cell index of each run ``cuts[b]:cuts[b + 1]``."""
    nb = cuts.shape[0] - 1
    lo_cell = np.empty(nb, dtype=np.int64)
    hi_cell = np.empty(nb, dtype=np.int64)
    for b in numba.prange(nb):
        mn = size
        mx = -1
        for i in range(cuts[b], cuts[b + 1]):
            j = idx[i]
            if j < 0:
                j += size
            mn = min(mn, j)
            mx = max(mx, j)
        lo_cell[b] = mn
        hi_cell[b] = mx
    return lo_cell, hi_cell


@numba.njit(cache=True, nogil=True)
def cell_blocks(idx: np.ndarray, size: int, cols: int, n_blocks: int, min_points: int) -> np.ndarray:
    """Boundaries of at most ``n_blocks`` consecutive runs of points that share no cell.

    ``idx`` is the flat cell index of each point (row-major, ``size`` cells, ``cols`` per row; a negative
    index counts as ``idx + size``, as numba's indexing wraps it). The runs are cut where the raster row
    of consecutive points changes near ``k n / n_blocks``, and a cut is kept only when every cell before it
    is below every cell after it, so a per-cell reduction over the points of one run sees all of that
    cell's points in their order. Points sorted by a finer row-major lattice give ``n_blocks`` runs;
    other orders may give fewer (one: the serial pass); runs hold at least about ``min_points`` points.
    Returns ``(m + 1,)`` int64 offsets, ``m >= 1``.
    """
    n = idx.shape[0]
    nb = max(1, min(n_blocks, n // max(min_points, 1)))
    cuts = np.empty(nb + 1, dtype=np.int64)
    cuts[0] = 0
    cuts[nb] = n
    for k in range(1, nb):
        p = max(k * n // nb, cuts[k - 1])
        while 0 < p < n:
            a = idx[p - 1]
            b = idx[p]
            if a < 0:
                a += size
            if b < 0:
                b += size
            if a // cols != b // cols:
                break
            p += 1
        cuts[k] = p
    lo_cell, hi_cell = _run_cell_ranges(idx, cuts, size)
    # keep cut k when the largest cell of runs < k is below the smallest cell of runs >= k
    suffix_min = np.empty(nb + 1, dtype=np.int64)
    suffix_min[nb] = size
    for b in range(nb - 1, -1, -1):
        suffix_min[b] = min(suffix_min[b + 1], lo_cell[b])
    out = np.empty(nb + 1, dtype=np.int64)
    out[0] = 0
    m = 1
    prefix_max = -1
    for k in range(1, nb):
        prefix_max = max(prefix_max, hi_cell[k - 1])
        if prefix_max < suffix_min[k] and out[m - 1] < cuts[k] < n:
            out[m] = cuts[k]
            m += 1
    out[m] = n
    return out[:m + 1].copy()


@numba.njit(cache=True, nogil=True)
def cell_runs(idx: np.ndarray, blocks: np.ndarray, max_runs: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The runs of consecutive points with one cell index, within each run of points of ``blocks``.

    Returns ``(run_ptr, run_cell, run_blocks)``: run ``r`` is points ``run_ptr[r]:run_ptr[r + 1]``, all in
    cell ``run_cell[r]`` (int32); the runs of ``blocks[b]:blocks[b + 1]`` are ``run_blocks[b]:run_blocks[b
    + 1]``. Three empty arrays when there would be more than ``max_runs`` runs (points not sorted by cell:
    the list would cost more memory than scanning ``idx`` costs time).
    """
    nb = blocks.shape[0] - 1
    counts = _count_runs(idx, blocks)
    run_blocks = np.zeros(nb + 1, dtype=np.int64)
    for b in range(nb):
        run_blocks[b + 1] = run_blocks[b] + counts[b]
    total = run_blocks[nb]
    if total > max_runs:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int32), np.zeros(0, dtype=np.int64)
    run_ptr = np.empty(total + 1, dtype=np.int64)
    run_cell = np.empty(total, dtype=np.int32)
    _list_runs(idx, blocks, run_blocks, run_ptr, run_cell)
    run_ptr[total] = blocks[nb]
    return run_ptr, run_cell, run_blocks


@numba.njit(cache=True, nogil=True, parallel=PARALLEL)
def _count_runs(idx: np.ndarray, blocks: np.ndarray) -> np.ndarray:
    nb = blocks.shape[0] - 1
    counts = np.zeros(nb, dtype=np.int64)
    for b in numba.prange(nb):
        a = idx[blocks[b]:blocks[b + 1]]  # a slice: indices from 0 need no wraparound test, so this vectorises
        k = 0
        for i in range(1, a.shape[0]):
            k += a[i] != a[i - 1]
        counts[b] = k + (a.shape[0] > 0)
    return counts


@numba.njit(cache=True, nogil=True, parallel=PARALLEL)
def _list_runs(idx: np.ndarray, blocks: np.ndarray, run_blocks: np.ndarray, run_ptr: np.ndarray,
               run_cell: np.ndarray) -> None:
    for b in numba.prange(blocks.shape[0] - 1):
        k = run_blocks[b]
        lo = blocks[b]
        a = idx[lo:blocks[b + 1]]
        for i in range(a.shape[0]):
            if i == 0 or a[i] != a[i - 1]:
                run_ptr[k] = lo + i
                run_cell[k] = a[i]
                k += 1


@numba.njit(cache=True, nogil=True, parallel=PARALLEL)
def third_lowest(zmin: np.ndarray, half: int) -> np.ndarray:
    """Third-lowest finite value in the ``(2 half + 1)^2`` window of each finite cell (``inf`` otherwise).

    Empty cells are ``+inf`` in ``zmin`` and never count; the cell itself does.
    """
    rows, cols = zmin.shape
    out = np.full((rows, cols), np.inf)
    for r in numba.prange(rows):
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
def _corners(rows: int, cols: int, fr: float, fc: float):
    """The four cells around fractional position ``(fr, fc)`` (clamped to the raster) and the fractions
    within them: ``(r0, c0, r1, c1, tr, tc)``."""
    fr = min(max(fr, 0.0), rows - 1.0)
    fc = min(max(fc, 0.0), cols - 1.0)
    r0 = min(int(fr), max(rows - 2, 0))
    c0 = min(int(fc), max(cols - 2, 0))
    return r0, c0, min(r0 + 1, rows - 1), min(c0 + 1, cols - 1), fr - r0, fc - c0


@numba.njit(cache=True, nogil=True, inline="always")
def _surface_tol_at(surface_tol: np.ndarray, rows: int, cols: int, fr: float, fc: float):
    """The surface and the tolerance of a (rows, cols, 2) raster at fractional position ``(fr, fc)``,
    bilinear by the four corner weights (the one interpolation of the refinement's point tests)."""
    r0, c0, r1, c1, tr, tc = _corners(rows, cols, fr, fc)
    w00 = (1.0 - tr) * (1.0 - tc)
    w01 = (1.0 - tr) * tc
    w10 = tr * (1.0 - tc)
    w11 = tr * tc
    s = (w00 * surface_tol[r0, c0, 0] + w01 * surface_tol[r0, c1, 0]
         + w10 * surface_tol[r1, c0, 0] + w11 * surface_tol[r1, c1, 0])
    t = (w00 * surface_tol[r0, c0, 1] + w01 * surface_tol[r0, c1, 1]
         + w10 * surface_tol[r1, c0, 1] + w11 * surface_tol[r1, c1, 1])
    return s, t


@numba.njit(cache=True, nogil=True, inline="always")
def _bilinear_at(raster: np.ndarray, fr: float, fc: float) -> float:
    rows, cols = raster.shape
    r0, c0, r1, c1, tr, tc = _corners(rows, cols, fr, fc)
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


@numba.njit(cache=True, nogil=True, parallel=PARALLEL)
def height_above(raster: np.ndarray, x: np.ndarray, y: np.ndarray, z: np.ndarray, col_origin: float,
                 row_origin: float, inv_cell: float, out: np.ndarray) -> np.ndarray:
    """``z - bilinear(raster)`` at every point into ``out`` (float64 or float32), in one pass."""
    n = x.shape[0]
    for i in numba.prange(n):
        out[i] = z[i] - _bilinear_at(raster, row_origin - y[i] * inv_cell, x[i] * inv_cell - col_origin)
    return out


@numba.njit(cache=True, nogil=True, parallel=PARALLEL)
def square_bounds(surface_tol: np.ndarray) -> np.ndarray:
    """Per bilinear square: min and max of the surface and of the tolerance over its corners.

    Square ``(a, b)`` of the ``(rows + 1, cols + 1)`` result has the corners at rows ``a - 1, a`` and
    columns ``b - 1, b`` of ``surface_tol`` (those that exist), i.e. the cells whose centres surround the
    north-west (``a = r``), south-west (``a = r + 1``), ... quarter of cell ``(r, c)``. Returns
    ``(rows + 1, cols + 1, 4)``: surface min, surface max, tolerance min, tolerance max.
    """
    rows, cols = surface_tol.shape[0], surface_tol.shape[1]
    out = np.empty((rows + 1, cols + 1, 4))
    for a in numba.prange(rows + 1):
        ra = max(a - 1, 0)
        rb = min(a, rows - 1)
        for b in range(cols + 1):
            ca = max(b - 1, 0)
            cb = min(b, cols - 1)
            smin = np.inf
            smax = -np.inf
            tmin = np.inf
            tmax = -np.inf
            for r in range(ra, rb + 1):
                for c in range(ca, cb + 1):
                    v = surface_tol[r, c, 0]
                    t = surface_tol[r, c, 1]
                    smin = min(smin, v)
                    smax = max(smax, v)
                    tmin = min(tmin, t)
                    tmax = max(tmax, t)
            out[a, b, 0] = smin
            out[a, b, 1] = smax
            out[a, b, 2] = tmin
            out[a, b, 3] = tmax
    return out


@numba.njit(cache=True, nogil=True, parallel=PARALLEL)
def _retest_cells(bnd: np.ndarray, below: float, margin: float, idx_exact: bool, sums: np.ndarray,
                  bands: np.ndarray, slack: np.ndarray, drift: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per cell, the bounds of :func:`square_bounds` over the four squares around its centre as
    thresholds on z (accepted within ``[thr 0, thr 1]``, rejected outside ``[thr 2, thr 3]``), and whether
    its points must be tested again: not when the z ranges of its last pass (``bands``, see
    :func:`near_surface_sums`) put every accepted point inside the first interval and every rejected one
    outside the second, nor when (``slack`` and ``drift`` of the cells' size) the cell's slack exceeds its
    drift (see :func:`near_surface_sums`); a cell not tested has its slack lowered by its drift. The sums,
    bands and slack of the cells to test are reset to those of no point."""
    rows = bnd.shape[0] - 1
    cols = bnd.shape[1] - 1
    tracked = slack.shape[0] == rows * cols
    thr = np.empty((rows * cols if idx_exact else 0, 4))
    retest = np.ones(rows * cols, dtype=np.bool_)
    for jr in numba.prange(rows):
        for jc in range(cols):
            j = jr * cols + jc
            if idx_exact:
                smin = min(min(bnd[jr, jc, 0], bnd[jr, jc + 1, 0]), min(bnd[jr + 1, jc, 0], bnd[jr + 1, jc + 1, 0]))
                smax = max(max(bnd[jr, jc, 1], bnd[jr, jc + 1, 1]), max(bnd[jr + 1, jc, 1], bnd[jr + 1, jc + 1, 1]))
                tmin = min(min(bnd[jr, jc, 2], bnd[jr, jc + 1, 2]), min(bnd[jr + 1, jc, 2], bnd[jr + 1, jc + 1, 2]))
                tmax = max(max(bnd[jr, jc, 3], bnd[jr, jc + 1, 3]), max(bnd[jr + 1, jc, 3], bnd[jr + 1, jc + 1, 3]))
                acc_lo = (smax - below * tmin) + 3.0 * margin
                acc_hi = (smin + tmin) - 3.0 * margin
                rej_lo = (smin - below * tmax) - 3.0 * margin
                rej_hi = (smax + tmax) + 3.0 * margin
                thr[j, 0] = acc_lo
                thr[j, 1] = acc_hi
                thr[j, 2] = rej_lo
                thr[j, 3] = rej_hi
                # NaN bands (no pass yet) compare false: tested
                if ((bands[j, 0] >= acc_lo and bands[j, 1] <= acc_hi and bands[j, 2] > rej_hi
                     and bands[j, 3] < rej_lo) or (tracked and slack[j] > drift[j])):
                    retest[j] = False
                    if tracked:  # (no inf - inf: an empty cell's slack is inf)
                        slack[j] = slack[j] - drift[j] if drift[j] < np.inf else -np.inf
                    continue
            sums[j, 0] = 0.0
            sums[j, 1] = 0.0
            sums[j, 2] = 0.0
            sums[j, 3] = 0.0
            bands[j, 0] = np.inf
            bands[j, 1] = -np.inf
            bands[j, 2] = np.inf
            bands[j, 3] = -np.inf
            if tracked:
                slack[j] = np.inf
    return thr, retest


def near_surface_state(size: int) -> tuple[np.ndarray, np.ndarray]:
    """The ``sums`` and ``bands`` of :func:`near_surface_sums` before its first pass over ``size`` cells."""
    return np.zeros((size, 4)), np.full((size, 4), np.nan)


@numba.njit(cache=True, nogil=True)
def cell_drift(surface_tol: np.ndarray, last: np.ndarray, below: float, margin: float) -> np.ndarray:
    """Per cell, a bound on how much the distance of a point of it to the decision bounds of
    :func:`near_surface_sums` may move from the pass on ``last`` to the pass on ``surface_tol`` (both
    ``(rows, cols, 2)``, the same ``below``): the largest change of the surface plus ``below`` (at least 1)
    times the largest change of the tolerance over the 3 x 3 cells around it (their corners hold every
    bilinear value at its points), plus ``margin`` (a bound on the rounding of both passes' values)."""
    ds, dt = _abs_changes(surface_tol, last)
    return _max3_drift(ds, dt, max(below, 1.0), margin)


@numba.njit(cache=True, nogil=True, parallel=PARALLEL)
def _abs_changes(surface_tol: np.ndarray, last: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    rows, cols = surface_tol.shape[0], surface_tol.shape[1]
    ds = np.empty((rows, cols))
    dt = np.empty((rows, cols))
    for r in numba.prange(rows):
        for c in range(cols):
            ds[r, c] = abs(surface_tol[r, c, 0] - last[r, c, 0])
            dt[r, c] = abs(surface_tol[r, c, 1] - last[r, c, 1])
    return ds, dt


@numba.njit(cache=True, nogil=True, parallel=PARALLEL)
def _max3_drift(ds: np.ndarray, dt: np.ndarray, w: float, margin: float) -> np.ndarray:
    rows, cols = ds.shape
    out = np.empty(rows * cols)
    for r in numba.prange(rows):
        for c in range(cols):
            a = 0.0
            b = 0.0
            for rr in range(max(r - 1, 0), min(r + 2, rows)):
                for cc in range(max(c - 1, 0), min(c + 2, cols)):
                    a = max(a, ds[rr, cc])
                    b = max(b, dt[rr, cc])
            out[r * cols + c] = (a + w * b) + margin
    return out


@numba.njit(cache=True, nogil=True)
def near_surface_sums(surface_tol: np.ndarray, x: np.ndarray, y: np.ndarray, z: np.ndarray,
                      keep: np.ndarray, idx: np.ndarray, col_origin: float, row_origin: float,
                      inv_cell: float, below: float, margin: float, idx_exact: bool,
                      ground: np.ndarray, blocks: np.ndarray, runs: tuple, sums: np.ndarray,
                      bands: np.ndarray, slack=None, drift=None) -> int:
    """Points kept and within the tolerance of the surface, both bilinear at the point, and their sums.

    Parameters
    ----------
    surface_tol : (rows, cols, 2) float64
        Surface elevation and tolerance per cell.
    x, y, z, keep, idx : (n,) arrays
        Points, which of them may be ground, and their flat cell index (inside the raster).
    col_origin, row_origin, inv_cell : float
        Fractional cell position of a point: ``(row_origin - y * inv_cell, x * inv_cell - col_origin)``.
    below : float
        A point is accepted from ``below`` times the tolerance under the surface to the tolerance above it.
    margin : float
        Bound on the rounding of the bilinear values (metres, e.g. ``1e-9`` of the largest magnitude of
        z, surface and ``(1 + below)`` tolerance): within it of a bound, a point is tested exactly.
    idx_exact : bool
        ``idx`` is the flat cell index (:meth:`Grid.flat_index`) of these ``x, y`` on the raster's
        lattice and the lattice's cell numbers are far below 2**40, so each point lies within one cell of
        its cell's centre: its square is then one of its cell's four without checking.
    ground : (n,) bool or (0,) bool
        Receives the accepted points (all others left as they are); an empty array skips this.
    blocks : (m + 1,) int64
        Runs of points that share no cell (:func:`cell_blocks` of ``idx``), processed in parallel.
    runs : tuple
        :func:`cell_runs` of ``idx`` and ``blocks`` (possibly empty: the runs are then found by scanning
        ``idx``).
    sums : (rows * cols, 4) float64
        In and out: per cell over the accepted points, in point order: count, sum of z, sums of the row
        and column offsets from the cell centre (in cells).
    bands : (rows * cols, 4) float64
        In and out: per cell, the lowest and highest z of its accepted points, the lowest z of the
        rejected points that lay above the band and the highest of those below it.

    ``sums`` and ``bands`` come from :func:`near_surface_state` before the first pass and from the
    previous pass over the same points, ``keep``, ``idx`` and raster shape after it (any surface, any
    ``below``).
    slack, drift : (rows * cols,) float64, optional
        In and out, with ``idx_exact``: per cell, the least distance (in z, less the drifts since) of a
        decision of its last test from the bounds that decided it (``-inf`` before any pass), and the
        drift of this pass from the last (:func:`cell_drift`, ``inf`` when ``below`` changed). A cell whose
        slack exceeds its drift keeps every decision too (its slack lowered by the drift). Not when
        ``ground`` is recorded (the flags of the cells not tested are taken from their bands): the slacks
        are then reset to ``-inf``.

    Returns
    -------
    int
        The number of cells whose points were tested.

    Notes
    -----
    The bilinear value at a point is a convex combination of the four corners of its square, so most
    points are decided from bounds without interpolating: first those of the 3 x 3 cells around the
    point's cell (from ``z`` alone), then those of its square (:func:`square_bounds`). Only points within
    ``margin`` of a bound are interpolated, with exactly the arithmetic of :func:`bilinear`, so the result
    equals testing every point exactly. A cell whose accepted points of the last pass all lie within the
    first bounds and whose rejected points all lie outside them (``bands``, with ``idx_exact``) keeps
    every decision, so its sums and bands are those of the last pass and its points are not read
    (only their ``z`` when recording ``ground``: the accepted points are those within the bounds). The
    other cells are tested again from zero. A cell's sums stay in registers over each run of consecutive
    points in it (the same additions in the same order as straight into the array). The runs of
    ``blocks`` share no cell, so each cell's sums are the same additions in the same order as in one
    serial pass.
    """
    if slack is None or drift is None or not idx_exact:
        sl = np.empty(0)
        dr = np.empty(0)
    elif ground.shape[0] == x.shape[0]:  # recording: the slacks are not used, nor kept up to date
        slack[:] = -np.inf
        sl = np.empty(0)
        dr = np.empty(0)
    else:
        sl = slack
        dr = drift
    bnd = square_bounds(surface_tol)
    thr, retest = _retest_cells(bnd, below, margin, idx_exact, sums, bands, sl, dr)
    _near_surface_runs(surface_tol, bnd, thr, retest, x, y, z, keep, idx, col_origin, row_origin, inv_cell,
                       below, margin, idx_exact, ground, blocks, runs[0], runs[1], runs[2], sums, bands, sl)
    n_tested = 0
    for j in range(retest.shape[0]):
        n_tested += retest[j]
    return n_tested


@numba.njit(cache=True, nogil=True, parallel=PARALLEL)
def _near_surface_runs(surface_tol: np.ndarray, bnd: np.ndarray, thr: np.ndarray, retest: np.ndarray,
                       x: np.ndarray, y: np.ndarray, z: np.ndarray, keep: np.ndarray, idx: np.ndarray,
                       col_origin: float, row_origin: float, inv_cell: float, below: float, margin: float,
                       idx_exact: bool, ground: np.ndarray, blocks: np.ndarray, run_ptr: np.ndarray,
                       run_cell: np.ndarray, run_blocks: np.ndarray, sums: np.ndarray,
                       bands: np.ndarray, slack: np.ndarray) -> None:
    """The point tests of :func:`near_surface_sums`, the runs of ``blocks`` in parallel."""
    n = x.shape[0]
    rows, cols = surface_tol.shape[0], surface_tol.shape[1]
    tracked = slack.shape[0] == rows * cols
    record = ground.shape[0] == n
    listed = run_ptr.shape[0] > 0
    for blk in numba.prange(blocks.shape[0] - 1):
        end = blocks[blk + 1]
        i = blocks[blk]
        r = run_blocks[blk] if listed else 0
        while i < end:
            if listed:  # the run from the list, else found by scanning idx
                j = run_cell[r]
                stop = run_ptr[r + 1]
                r += 1
            else:
                j = idx[i]
                stop = i + 1
                while stop < end and idx[np.uint64(stop)] == j:
                    stop += 1
            if not retest[j]:
                if record:  # every decision as in the last pass: accepted = within the sure bounds
                    acc_lo = thr[j, 0]
                    acc_hi = thr[j, 1]
                    for p in range(np.uint64(i), np.uint64(stop)):
                        if keep[p] and acc_lo <= z[p] <= acc_hi:
                            ground[p] = True
                i = stop
                continue
            jr = j // cols  # one integer division per run of points in a cell
            jc = j - jr * cols
            fjr = float(jr)
            fjc = float(jc)
            a0 = sums[j, 0]
            a1 = sums[j, 1]
            a2 = sums[j, 2]
            a3 = sums[j, 3]
            lo_a = bands[j, 0]
            hi_a = bands[j, 1]
            up = bands[j, 2]
            dn = bands[j, 3]
            sl = slack[j] if tracked else np.inf  # the least slack of a decision (see near_surface_sums)
            acc_lo = np.inf  # the sure intervals stay empty without idx_exact
            acc_hi = -np.inf
            rej_lo = -np.inf
            rej_hi = np.inf
            if idx_exact:
                acc_lo = thr[j, 0]
                acc_hi = thr[j, 1]
                rej_lo = thr[j, 2]
                rej_hi = thr[j, 3]
            # an unsigned index: no test for negative indices on every load (~25 % of this loop's time)
            for p in range(np.uint64(i), np.uint64(stop)):
                if not keep[p]:
                    continue
                zi = z[p]
                if zi > rej_hi:
                    up = min(up, zi)
                    sl = min(sl, zi - rej_hi)
                    continue
                if zi < rej_lo:
                    dn = max(dn, zi)
                    sl = min(sl, rej_lo - zi)
                    continue
                fr_raw = row_origin - y[p] * inv_cell
                fc_raw = x[p] * inv_cell - col_origin
                sure = False
                acc = False
                high = False
                if acc_lo <= zi <= acc_hi:
                    sure = True
                    acc = True
                    sl = min(sl, min(zi - acc_lo, acc_hi - zi))
                elif fjr - 1.0 <= fr_raw < fjr + 1.0 and fjc - 1.0 <= fc_raw < fjc + 1.0:
                    # the point's square: the quarter of its cell it lies in
                    qa = jr + 1 if fr_raw >= fjr else jr
                    qb = jc + 1 if fc_raw >= fjc else jc
                    lo_d = zi - bnd[qa, qb, 1]
                    hi_d = zi - bnd[qa, qb, 0]
                    tmin = bnd[qa, qb, 2]
                    tmax = bnd[qa, qb, 3]
                    if hi_d <= tmin - margin and lo_d >= -below * tmin + margin:
                        sure = True
                        acc = True
                        sl = min(sl, min((tmin - margin) - hi_d, lo_d - (-below * tmin + margin)))
                    elif lo_d > tmax + margin:
                        sure = True
                        high = True
                        sl = min(sl, lo_d - (tmax + margin))
                    elif hi_d < -below * tmax - margin:
                        sure = True
                        sl = min(sl, (-below * tmax - margin) - hi_d)
                if not sure:
                    s, t = _surface_tol_at(surface_tol, rows, cols, fr_raw, fc_raw)
                    d = zi - s
                    acc = d <= t and d >= -below * t
                    high = d > t
                    if acc:
                        sl = min(sl, min(t - d, d + below * t))
                    elif high:
                        sl = min(sl, d - t)
                    else:
                        sl = min(sl, -below * t - d)
                if acc:
                    if record:
                        ground[p] = True
                    a0 += 1.0
                    a1 += zi
                    a2 += fr_raw - jr
                    a3 += fc_raw - jc
                    lo_a = min(lo_a, zi)
                    hi_a = max(hi_a, zi)
                elif high:
                    up = min(up, zi)
                else:
                    dn = max(dn, zi)
            sums[j, 0] = a0
            sums[j, 1] = a1
            sums[j, 2] = a2
            sums[j, 3] = a3
            bands[j, 0] = lo_a
            bands[j, 1] = hi_a
            bands[j, 2] = up
            bands[j, 3] = dn
            if tracked:
                slack[j] = sl
            i = stop


@numba.njit(cache=True, nogil=True, parallel=PARALLEL)
def resample_separable(raster: np.ndarray, r0: np.ndarray, r1: np.ndarray, tr: np.ndarray, c0: np.ndarray,
                       c1: np.ndarray, tc: np.ndarray) -> np.ndarray:
    """Bilinear resampling with per-row and per-column indices and weights (one output allocation)."""
    rows, cols = r0.shape[0], c0.shape[0]
    out = np.empty((rows, cols))
    for i in numba.prange(rows):
        a = raster[r0[i]]
        b = raster[r1[i]]
        t = tr[i]
        for j in range(cols):
            top = a[c0[j]] + (a[c1[j]] - a[c0[j]]) * tc[j]
            bot = b[c0[j]] + (b[c1[j]] - b[c0[j]]) * tc[j]
            out[i, j] = top + (bot - top) * t
    return out


@numba.njit(cache=True, nogil=True, parallel=PARALLEL)
def _running_max_rows(a: np.ndarray, r: int, out: np.ndarray, n_chunks: int) -> None:
    """``out[i, j]`` = max of ``a[i, j - r .. j + r]`` (the columns that exist): van Herk / Gil-Werman,
    three comparisons per cell whatever ``r``. Rows in parallel (``n_chunks`` chunks of rows)."""
    rows = a.shape[0]
    for chunk in numba.prange(n_chunks):
        _running_max_chunk(a, r, out, chunk * rows // n_chunks, (chunk + 1) * rows // n_chunks)


@numba.njit(cache=True, nogil=True)
def _running_max_chunk(a: np.ndarray, r: int, out: np.ndarray, i0: int, i1: int) -> None:
    cols = a.shape[1]
    w = 2 * r + 1
    m = cols + 2 * r
    nb = (m + w - 1) // w
    g = np.empty(nb * w)  # prefix maxima within blocks of w of the row padded by r cells of -inf
    h = np.empty(nb * w)  # suffix maxima within the blocks
    for i in range(i0, i1):
        for k in range(nb * w):
            j = k - r
            g[k] = a[i, j] if 0 <= j < cols else -np.inf
        for b0 in range(0, nb * w, w):
            h[b0 + w - 1] = g[b0 + w - 1]
            for k in range(b0 + w - 2, b0 - 1, -1):
                h[k] = max(g[k], h[k + 1])
            for k in range(b0 + 1, b0 + w):
                g[k] = max(g[k], g[k - 1])
        for j in range(cols):
            out[i, j] = max(h[j], g[j + w - 1])


@numba.njit(cache=True, nogil=True)
def _min3(a: np.ndarray) -> np.ndarray:
    """Minimum over the 3 x 3 window of each cell (the cells that exist), rows then columns."""
    return _min3_cols(_min3_rows(a))


@numba.njit(cache=True, nogil=True, parallel=PARALLEL)
def _min3_rows(a: np.ndarray) -> np.ndarray:
    rows, cols = a.shape
    t = np.empty((rows, cols))
    for i in numba.prange(rows):
        for j in range(cols):
            v = a[i, j]
            if j > 0:
                v = min(v, a[i, j - 1])
            if j < cols - 1:
                v = min(v, a[i, j + 1])
            t[i, j] = v
    return t


@numba.njit(cache=True, nogil=True, parallel=PARALLEL)
def _min3_cols(t: np.ndarray) -> np.ndarray:
    rows, cols = t.shape
    out = np.empty((rows, cols))
    for i in numba.prange(rows):
        for j in range(cols):
            v = t[i, j]
            if i > 0:
                v = min(v, t[i - 1, j])
            if i < rows - 1:
                v = min(v, t[i + 1, j])
            out[i, j] = v
    return out


@numba.njit(cache=True, nogil=True)
def opening_objects(z: np.ndarray, thresholds: np.ndarray, n_threads: int) -> np.ndarray:
    """Cells lowered by more than ``thresholds[r - 1]`` from the opening at ``r - 1`` to the one at ``r``.

    The opening at ``r`` is the maximum over the ``(2 r + 1)^2`` window of the minimum over that window
    (windows clipped at the raster's edge, as scipy's ``grey_opening(mode="nearest")``; the opening at 0 is
    ``z``), for ``r = 1 .. len(thresholds)``. The erosion at ``r`` is the one at ``r - 1`` eroded by
    3 x 3; the dilation runs along rows, then columns, with van Herk's running maximum. Minima and maxima
    are exact, so this equals the direct windows bit for bit. ``z`` must be finite. Rows (and columns)
    in parallel, in up to ``n_threads`` chunks: the same result for any count.
    """
    rows, cols = z.shape
    n_chunks = max(1, min(n_threads, rows, cols))
    objects = np.zeros((rows, cols), dtype=np.bool_)
    last = z.copy()
    ero = z
    tmp = np.empty((rows, cols))
    cur_t = np.empty((cols, rows))  # the opening, transposed (parallel kernels read and write C order)
    for k in range(thresholds.shape[0]):
        r = k + 1
        ero = _min3(ero)
        _running_max_rows(ero, r, tmp, n_chunks)
        _running_max_rows(np.ascontiguousarray(tmp.T), r, cur_t, n_chunks)
        _mark_lowered(last, cur_t, thresholds[k], objects)
    return objects


@numba.njit(cache=True, nogil=True, parallel=PARALLEL)
def _mark_lowered(last: np.ndarray, cur_t: np.ndarray, thr: float, objects: np.ndarray) -> None:
    """``objects |= last - cur > thr`` and ``last = cur`` (``cur_t`` is ``cur`` transposed)."""
    rows, cols = last.shape
    for i in numba.prange(rows):
        for j in range(cols):
            if last[i, j] - cur_t[j, i] > thr:
                objects[i, j] = True
            last[i, j] = cur_t[j, i]


@numba.njit(cache=True, nogil=True, parallel=PARALLEL)
def cell_minimum_of(idx: np.ndarray, z: np.ndarray, size: int, blocks: np.ndarray) -> np.ndarray:
    """Minimum of ``z`` per flat cell index (``+inf`` for empty cells); ``np.minimum.at`` in one pass, the
    runs of :func:`cell_blocks` in parallel. (The cell index is a pass of its own: fused with this one it
    no longer vectorises and costs more.)"""
    out = np.full(size, np.inf)
    for b in numba.prange(blocks.shape[0] - 1):
        for i in range(blocks[b], blocks[b + 1]):
            j = idx[i]
            if z[i] < out[j]:
                out[j] = z[i]
    return out


@numba.njit(cache=True, nogil=True)
def flag_below_minimum(idx: np.ndarray, z: np.ndarray, ref: np.ndarray, margin: float, flags: np.ndarray,
                       size: int, blocks: np.ndarray) -> tuple[int, np.ndarray]:
    """Set ``flags[i]`` for points more than ``margin`` below their cell's ``ref``; returns how many were
    newly set and the minimum of ``z`` per cell over the points left unflagged (``+inf`` where none). The
    runs of :func:`cell_blocks` in parallel."""
    counts, zmin = _flag_below_runs(idx, z, ref, margin, flags, size, blocks)
    n_new = 0
    for b in range(counts.shape[0]):
        n_new += counts[b]
    return n_new, zmin


@numba.njit(cache=True, nogil=True, parallel=PARALLEL)
def _flag_below_runs(idx: np.ndarray, z: np.ndarray, ref: np.ndarray, margin: float, flags: np.ndarray,
                     size: int, blocks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    nb = blocks.shape[0] - 1
    counts = np.zeros(nb, dtype=np.int64)
    zmin = np.full(size, np.inf)
    for b in numba.prange(nb):
        n_new = 0
        for i in range(blocks[b], blocks[b + 1]):
            j = idx[i]
            if not flags[i] and z[i] < ref[j] - margin:
                flags[i] = True
                n_new += 1
            if not flags[i] and z[i] < zmin[j]:
                zmin[j] = z[i]
        counts[b] = n_new
    return counts, zmin


@numba.njit(cache=True, nogil=True, parallel=PARALLEL)
def gradients(a: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``np.gradient`` of a raster along rows and columns, for ``spacing`` and for spacing 1, in one pass.

    Returns ``(d/drow, d/dcol)`` with ``spacing`` then with 1: central differences ``(a[i + 1] - a[i - 1])
    / (2 h)`` inside, one-sided ``(a[1] - a[0]) / h`` at the edges (numpy's arithmetic, bit for bit); zero
    along an axis shorter than 2 cells.
    """
    rows, cols = a.shape
    two_h = 2.0 * spacing
    gr = np.zeros((rows, cols))
    gc = np.zeros((rows, cols))
    gr1 = np.zeros((rows, cols))
    gc1 = np.zeros((rows, cols))
    if rows > 1:
        for i in numba.prange(rows):
            lo = max(i - 1, 0)
            hi = min(i + 1, rows - 1)
            central = 0 < i < rows - 1
            for j in range(cols):
                d = a[hi, j] - a[lo, j]
                if central:
                    gr[i, j] = d / two_h
                    gr1[i, j] = d / 2.0
                else:
                    gr[i, j] = d / spacing
                    gr1[i, j] = d / 1.0
    if cols > 1:
        for i in numba.prange(rows):
            for j in range(cols):
                lo = max(j - 1, 0)
                hi = min(j + 1, cols - 1)
                d = a[i, hi] - a[i, lo]
                if 0 < j < cols - 1:
                    gc[i, j] = d / two_h
                    gc1[i, j] = d / 2.0
                else:
                    gc[i, j] = d / spacing
                    gc1[i, j] = d / 1.0
    return gr, gc, gr1, gc1


@numba.njit(cache=True, nogil=True)
def below_surface_sums(surface_tol: np.ndarray, x: np.ndarray, y: np.ndarray, z: np.ndarray,
                       keep: np.ndarray, idx: np.ndarray, col_origin: float, row_origin: float,
                       inv_cell: float, blocks: np.ndarray, margin: float = -1.0,
                       idx_exact: bool = False, runs=None) -> tuple[np.ndarray, np.ndarray]:
    """Per cell, the sum of squares and the count of ``d = z - surface`` (both bilinear at the point) over
    the kept points that lie under the surface and within its tolerance (``-tol <= d < 0``): the ground's
    own noise, measured where no vegetation reaches (nothing but noise lies under the ground).

    ``surface_tol`` is ``(rows, cols, 2)`` as in :func:`near_surface_sums`; the runs of ``blocks``
    (:func:`cell_blocks`) in parallel, each cell's sums in point order (the same bits for any thread count).
    With ``margin >= 0`` (a bound on the rounding of a bilinear value) and ``idx_exact`` (a point lies
    within half a cell of its cell ``idx``'s centre), a point whose ``z`` lies above the highest surface
    corner of the 3 x 3 cells around its cell, or below their lowest surface minus their largest
    tolerance, by more than ``margin``, is surely outside and not interpolated: the same sums. ``runs``
    (:func:`cell_runs` of ``idx`` and ``blocks``; by default none) lets the pass take each run's cell once
    instead of reading ``idx`` at every point.

    Each run of ``blocks`` is read in two steps without data-dependent branches (a mispredicted branch
    per point cost more than the interpolation): the points within their cell's bounds are listed, a
    chunk at a time, then interpolated and added with their decision as a factor (``+0.0`` to a sum of
    squares that is never ``-0.0``, and ``0.0`` to a count: the same bits as not adding them).
    """
    if margin >= 0.0 and idx_exact:
        lo, hi = _cell_bounds3(surface_tol)
    else:
        lo = np.empty(0)
        hi = np.empty(0)
    if runs is None:
        run_ptr = np.zeros(0, dtype=np.int64)
        run_cell = np.zeros(0, dtype=np.int32)
        run_blocks = np.zeros(0, dtype=np.int64)
    else:
        run_ptr, run_cell, run_blocks = runs
    return _below_surface_runs(surface_tol, x, y, z, keep, idx, col_origin, row_origin, inv_cell, blocks,
                               lo, hi, max(margin, 0.0), run_ptr, run_cell, run_blocks)


@numba.njit(cache=True, nogil=True, parallel=PARALLEL)
def _cell_bounds3(surface_tol: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per cell, over the 3 x 3 cells around it (clamped): min(surface) - max(tol) and max(surface)."""
    rows, cols = surface_tol.shape[0], surface_tol.shape[1]
    lo = np.empty(rows * cols)
    hi = np.empty(rows * cols)
    for r in numba.prange(rows):
        for c in range(cols):
            smin = np.inf
            smax = -np.inf
            tmax = -np.inf
            for rr in range(max(r - 1, 0), min(r + 2, rows)):
                for cc in range(max(c - 1, 0), min(c + 2, cols)):
                    v = surface_tol[rr, cc, 0]
                    smin = min(smin, v)
                    smax = max(smax, v)
                    tmax = max(tmax, surface_tol[rr, cc, 1])
            lo[r * cols + c] = smin - tmax
            hi[r * cols + c] = smax
    return lo, hi


BELOW_CHUNK = 4096  # candidate points listed before they are interpolated (per thread: 64 KiB)


@numba.njit(cache=True, nogil=True, parallel=PARALLEL)
def _below_surface_runs(surface_tol: np.ndarray, x: np.ndarray, y: np.ndarray, z: np.ndarray,
                        keep: np.ndarray, idx: np.ndarray, col_origin: float, row_origin: float,
                        inv_cell: float, blocks: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                        margin: float, run_ptr: np.ndarray, run_cell: np.ndarray,
                        run_blocks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    rows, cols = surface_tol.shape[0], surface_tol.shape[1]
    size = rows * cols
    s2 = np.zeros(size)
    cnt = np.zeros(size)
    bounded = lo.shape[0] == size
    listed = run_ptr.shape[0] > 0
    for b in numba.prange(blocks.shape[0] - 1):
        cand = np.empty(BELOW_CHUNK, dtype=np.uint64)  # points to interpolate, and their cells
        cand_cell = np.empty(BELOW_CHUNK, dtype=np.int64)
        n = 0
        if listed:
            for r in range(run_blocks[b], run_blocks[b + 1]):
                j = np.int64(run_cell[r])
                if j < 0:
                    j += size
                zlo = lo[j] - margin if bounded else -np.inf
                zhi = hi[j] + margin if bounded else np.inf
                for p in range(np.uint64(run_ptr[r]), np.uint64(run_ptr[r + 1])):
                    zi = z[p]
                    cand[n] = p
                    cand_cell[n] = j
                    n += keep[p] & (zlo <= zi) & (zi <= zhi)
                    if n == BELOW_CHUNK:
                        _below_add(surface_tol, x, y, z, col_origin, row_origin, inv_cell, cand, cand_cell, n,
                                   s2, cnt)
                        n = 0
        else:
            for p in range(np.uint64(blocks[b]), np.uint64(blocks[b + 1])):
                j = np.int64(idx[p])
                if j < 0:
                    j += size
                zi = z[p]
                zlo = lo[j] - margin if bounded else -np.inf
                zhi = hi[j] + margin if bounded else np.inf
                cand[n] = p
                cand_cell[n] = j
                n += keep[p] & (zlo <= zi) & (zi <= zhi)
                if n == BELOW_CHUNK:
                    _below_add(surface_tol, x, y, z, col_origin, row_origin, inv_cell, cand, cand_cell, n, s2, cnt)
                    n = 0
        _below_add(surface_tol, x, y, z, col_origin, row_origin, inv_cell, cand, cand_cell, n, s2, cnt)
    return s2, cnt


@numba.njit(cache=True, nogil=True)
def _below_add(surface_tol: np.ndarray, x: np.ndarray, y: np.ndarray, z: np.ndarray, col_origin: float,
               row_origin: float, inv_cell: float, cand: np.ndarray, cand_cell: np.ndarray, n: int,
               s2: np.ndarray, cnt: np.ndarray) -> None:
    """The test and the sums of the listed points ``cand[:n]`` (in point order), as one serial pass."""
    rows, cols = surface_tol.shape[0], surface_tol.shape[1]
    for q in range(n):
        p = cand[q]
        j = cand_cell[q]
        fr = row_origin - y[p] * inv_cell
        fc = x[p] * inv_cell - col_origin
        s, t = _surface_tol_at(surface_tol, rows, cols, fr, fc)
        d = z[p] - s
        m = np.float64(-t <= d) * np.float64(d < 0.0)  # 1.0 or 0.0
        dm = d * m  # d or +-0.0 (d is finite): its square is d * d or +0.0
        s2[j] += dm * dm
        cnt[j] += m


@numba.njit(cache=True, nogil=True, parallel=PARALLEL)
def box_sum_rows(a: np.ndarray, half: int) -> np.ndarray:
    """Sum over ``2 * half + 1`` cells along each row (zero outside), each in the order ``-half .. half``:
    a cell's value depends only on the cells around it, not on where the raster starts."""
    rows, cols = a.shape
    out = np.zeros((rows, cols))
    for r in numba.prange(rows):
        for c in range(cols):
            acc = 0.0
            for d in range(-half, half + 1):
                k = c + d
                if 0 <= k < cols:
                    acc += a[r, k]
            out[r, c] = acc
    return out
