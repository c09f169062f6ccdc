"""numba kernels of the radius-neighbourhood eigenvalue features (see :func:`geometry.pca_radius`)."""

from __future__ import annotations

import math

import numba as nb
import numpy as np

# numba tries TBB first and warns when the installed TBB is too old; OpenMP and workqueue need no extra
# library. Only the order of preference changes (a user's NUMBA_THREADING_LAYER still wins).
if nb.config.THREADING_LAYER == "default":
    nb.config.THREADING_LAYER_PRIORITY = ["omp", "workqueue", "tbb"]


def counting_sort(idx: np.ndarray, n_cells: int):
    """Order of points sorted by cell (stable) and the start offset of every cell (length n_cells + 1).

    The arrays are allocated by numpy (huge pages: see :mod:`aerialmap.features._sort_kernels`)."""
    start = np.zeros(n_cells + 1, dtype=np.int64)
    order = np.empty(idx.size, dtype=np.int32)  # callers keep clouds below 2**31 points
    _counting_sort(idx, n_cells, start, order, np.empty(n_cells, dtype=np.int64))
    return order, start


@nb.njit(cache=True, nogil=True)
def _counting_sort(idx, n_cells, start, order, fill):
    for i in range(idx.size):
        start[idx[i] + 1] += 1
    for c in range(n_cells):
        start[c + 1] += start[c]
    fill[:] = start[:-1]
    for i in range(idx.size):
        c = idx[i]
        order[fill[c]] = i
        fill[c] += 1


@nb.njit(cache=True, inline="always")
def _eig3(a00, a01, a02, a11, a12, a22):
    """Eigenvalues (largest first) of a symmetric 3x3 matrix, closed form (Smith 1961)."""
    p1 = a01 * a01 + a02 * a02 + a12 * a12
    q = (a00 + a11 + a22) / 3.0
    b00, b11, b22 = a00 - q, a11 - q, a22 - q
    p2 = b00 * b00 + b11 * b11 + b22 * b22 + 2.0 * p1
    if p2 <= 1e-300:
        return q, q, q
    p = math.sqrt(p2 / 6.0)
    inv = 1.0 / p
    c00, c11, c22 = b00 * inv, b11 * inv, b22 * inv
    c01, c02, c12 = a01 * inv, a02 * inv, a12 * inv
    det = c00 * (c11 * c22 - c12 * c12) - c01 * (c01 * c22 - c12 * c02) + c02 * (c01 * c12 - c11 * c02)
    r = det / 2.0
    if r <= -1.0:
        phi = math.pi / 3.0
    elif r >= 1.0:
        phi = 0.0
    else:
        phi = math.acos(r) / 3.0
    e0 = q + 2.0 * p * math.cos(phi)
    e2 = q + 2.0 * p * math.cos(phi + 2.0 * math.pi / 3.0)
    e1 = 3.0 * q - e0 - e2
    return e0, e1, e2


# cos(acos(r) / 3) for r in [-1, 1], as a polynomial in u = sqrt(2 (1 + r)) - 1 (the function is analytic in
# u on [-1, 1]): Chebyshev interpolant of degree 16 computed in 40-digit arithmetic, in the power basis;
# largest error 1.1e-15 (about 5 ulp). Replaces the acos and two cos of the closed form.
_C0, _C1, _C2, _C3 = 0.766044443118978, 0.24740906632284043, -0.015509188436481955, 0.002466352815691789
_C4, _C5, _C6, _C7 = -0.0005041246913301313, 0.00011642544451832467, -2.891993360699116e-05, 7.54113105182103e-06
_C8, _C9, _C10, _C11 = -2.035886681257262e-06, 5.639788836689093e-07, -1.5948649112929443e-07, 4.617777441564896e-08
_C12, _C13, _C14 = -1.3456397963049525e-08, 3.6028213343971334e-09, -1.0683273724516248e-09
_C15, _C16 = 5.264174066673318e-10, -1.5966098420242849e-10
_SQRT2 = math.sqrt(2.0)
_SQRT3 = math.sqrt(3.0)


@nb.njit(cache=True, fastmath={"contract"})
def _cos_third_acos(r):
    """``cos(acos(r) / 3)`` for ``r`` in [-1, 1] (the largest root of ``4 c^3 - 3 c = r``), to 1.1e-15."""
    u = math.sqrt(1.0 + r) * _SQRT2 - 1.0
    w = u * u
    ev = ((((((((_C16 * w + _C14) * w + _C12) * w + _C10) * w + _C8) * w + _C6) * w + _C4) * w + _C2) * w + _C0)
    od = (((((((_C15 * w + _C13) * w + _C11) * w + _C9) * w + _C7) * w + _C5) * w + _C3) * w + _C1)
    return ev + u * od


@nb.njit(cache=True, error_model="numpy", inline="always")  # inlined in numba IR: the loop vectorises
def _eig3_poly(a00, a01, a02, a11, a12, a22):
    """Eigenvalues (largest first) of a symmetric 3x3 matrix: the closed form of :func:`_eig3` with
    ``cos(phi)`` from :func:`_cos_third_acos` and ``cos(phi + 2 pi / 3) = -(cos(phi) + sqrt(3) sin(phi)) / 2``;
    no acos or cos calls and no branches, so a loop over many matrices vectorises. The eigenvalues agree with
    :func:`_eig3` to ~1e-15 of their spread."""
    p1 = a01 * a01 + a02 * a02 + a12 * a12
    q = (a00 + a11 + a22) / 3.0
    b00, b11, b22 = a00 - q, a11 - q, a22 - q
    p2 = b00 * b00 + b11 * b11 + b22 * b22 + 2.0 * p1
    flat = p2 <= 1e-300  # a multiple of the identity: three times q
    p = 0.0 if flat else math.sqrt(p2 / 6.0)
    inv = 1.0 / (1.0 if flat else p)
    c00, c11, c22 = b00 * inv, b11 * inv, b22 * inv
    c01, c02, c12 = a01 * inv, a02 * inv, a12 * inv
    det = c00 * (c11 * c22 - c12 * c12) - c01 * (c01 * c22 - c12 * c02) + c02 * (c01 * c12 - c11 * c02)
    r = min(max(det / 2.0, -1.0), 1.0)
    c = _cos_third_acos(r)
    s = math.sqrt(max((1.0 - c) * (1.0 + c), 0.0))
    e0 = q + 2.0 * p * c
    e2 = q - p * (c + _SQRT3 * s)
    e1 = 3.0 * q - e0 - e2
    return e0, e1, e2


@nb.njit(cache=True, error_model="numpy")
def _sums_features(sums, n_pts, min_points, feats):
    """Features of ``n_pts`` points from their ball sums ``sums[:, i]`` (n, x, y, z, xx, xy, xz, yy, yz, zz
    about the point): ``feats[:3, i]`` = ``[l2, l0 - l1, l1 - l2] / (l0 + l1 + l2)``, ``feats[3, i]`` = 1 when
    the point is usable (``n >= min_points`` and a positive trace), else 0. Branch-free (vectorised)."""
    for i in range(n_pts):
        n = sums[0, i]
        inv = 1.0 / max(n, 1.0)
        mx, my, mz = sums[1, i] * inv, sums[2, i] * inv, sums[3, i] * inv
        e0, e1, e2 = _eig3_poly(sums[4, i] * inv - mx * mx, sums[5, i] * inv - mx * my, sums[6, i] * inv - mx * mz,
                                sums[7, i] * inv - my * my, sums[8, i] * inv - my * mz, sums[9, i] * inv - mz * mz)
        e0 = max(e0, 0.0)
        e1 = max(e1, 0.0)
        e2 = max(e2, 0.0)
        tot = e0 + e1 + e2
        ok = (n >= min_points) & (tot > 0.0)
        it = 1.0 / (tot if ok else 1.0)
        feats[0, i] = e2 * it
        feats[1, i] = (e0 - e1) * it
        feats[2, i] = (e1 - e2) * it
        feats[3, i] = 1.0 if ok else 0.0


@nb.njit(cache=True)
def _dist2(dx, dy, dz):
    """Squared distance, rounded as written: compiled without fast-math flags, so the ball test of the
    (fast-math) radius kernel is the plain ``dx * dx + dy * dy + dz * dz <= r2`` (no FMA, no reordering)."""
    return dx * dx + dy * dy + dz * dz


_BLOCK = 128  # grid columns per band block: the block's band (~16 k points at most, 3 x 128 kB) stays in L2


def radius_features_rows(xs, ys, zs, start, row_lo, row_hi, rows, cols, reach, radius, min_points, out, o_pca,
                         cell_size, x0=0.0, y0=0.0):
    """Mean over each cell's points of ``[l2, l0 - l1, l1 - l2] / (l0 + l1 + l2)``, the eigenvalues of the
    covariance of the points within ``radius`` (3-D) of each point, for grid rows ``row_lo .. row_hi - 1``;
    written into ``out`` (row_hi - row_lo, cols, channels) float32 at channel offset ``o_pca``.

    Points are sorted by cell (``start`` offsets); points whose ball holds fewer than ``min_points`` points
    are skipped, cells without a usable point get NaN. ``(x0, y0)`` is the grid's lower-left corner in the
    coordinates of ``xs``, ``ys``.

    Row by row and block of ``_BLOCK`` columns by block, the points of the ``2 reach + 1`` rows around the
    row (and of the block's columns with ``reach`` more on each side) are copied into a band ordered by
    column, then row, then point: the candidates of a point, the band's columns its ball can reach in x
    (at most ``2 reach + 1``), are one contiguous run. The run is scanned without branches (masked sums,
    vectorised by LLVM; the sums are reassociated and use FMA, hence rounding differences of ~1e-16 against
    a sequential scan), but the ball test itself is the plain ``dx * dx + dy * dy + dz * dz <= r2`` in
    float64 (:func:`_dist2`), so the neighbours are exactly those of a scan of the full square of cells.
    When the radius is ``reach`` cells (the default 0.6 m on 0.3 m cells), every point's ball reaches all
    the window's columns, so the points of a cell scan one run computed once per cell: no per-point floors,
    and the run's length (the vector loop's trip count and remainder) repeats from point to point of the
    cell, which the branch predictor learns (same sums; 13-24 % less CPU on one thread, a few % on two
    threads sharing the cores, against per-point runs: scripts/bench_pca.py --against).
    The eigenvalue features of the block's points then come from one vectorised pass
    (:func:`_sums_features`). A point's result depends only on the grid and the points, not on
    ``row_lo``/``row_hi``: strips give the whole grid's values bit for bit.
    """
    # one task per thread (numba splits a prange statically too), each with its own buffers
    n_tasks = max(1, min(nb.get_num_threads(), row_hi - row_lo))
    _radius_features_tasks(xs, ys, zs, start, row_lo, row_hi, rows, cols, reach, float(radius), min_points, out,
                           o_pca, float(cell_size), float(x0), float(y0), n_tasks)


@nb.njit(parallel=True, cache=True, nogil=True, fastmath={"reassoc", "nsz", "contract"}, error_model="numpy")
def _radius_features_tasks(xs, ys, zs, start, row_lo, row_hi, rows, cols, reach, radius, min_points, out, o_pca,
                           cell_size, x0, y0, n_tasks):
    """:func:`radius_features_rows` with the rows split into ``n_tasks`` parallel tasks."""
    r2 = radius * radius
    eps = 1e-6
    inv_cell = 1.0 / cell_size
    # radius = reach cells (the default 0.6 m on 0.3 m cells): from anywhere in its cell, the x extent of a
    # point's ball reaches all 2 reach + 1 columns of the window (the floors below would give c_a and c_b - 1;
    # the margin eps / 2 is far above the rounding of coordinates), so every point of a cell scans the same run
    whole = radius >= reach * cell_size - 0.5 * eps
    n_rows = row_hi - row_lo
    n_blocks = (cols + _BLOCK - 1) // _BLOCK
    n_all = np.uint64(xs.size)
    four = np.uint64(4)
    for task in nb.prange(n_tasks):
        t_lo = row_lo + task * n_rows // n_tasks
        t_hi = row_lo + (task + 1) * n_rows // n_tasks
        # the largest band and the most points of one block of a row, over the task's rows
        cap = 1
        cap_q = 1
        for row in range(t_lo, t_hi):
            r_a = max(0, row - reach)
            r_b = min(rows, row + reach + 1)
            for blk in range(n_blocks):
                b_lo = blk * _BLOCK
                b_hi = min(cols, b_lo + _BLOCK)
                e_lo = max(0, b_lo - reach)
                e_hi = min(cols, b_hi + reach)
                m = 0
                for r in range(r_a, r_b):
                    m += start[r * cols + e_hi] - start[r * cols + e_lo]
                cap = max(cap, m)
                cap_q = max(cap_q, start[row * cols + b_hi] - start[row * cols + b_lo])
        bx = np.empty(cap + 4)  # 4 more: cells are copied 4 points at a time
        by = np.empty(cap + 4)
        bz = np.empty(cap + 4)
        band_col = np.empty(_BLOCK + 2 * reach + 1, dtype=np.uint64)  # offset of each column in the band
        sums = np.empty((10, cap_q))
        feats = np.empty((4, cap_q))
        for row in range(t_lo, t_hi):
            rr = row - row_lo
            r_a = max(0, row - reach)
            r_b = min(rows, row + reach + 1)
            for blk in range(n_blocks):
                b_lo = blk * _BLOCK
                b_hi = min(cols, b_lo + _BLOCK)
                e_lo = max(0, b_lo - reach)
                e_hi = min(cols, b_hi + reach)
                # the band; unsigned indices: numba needs no negative-index wraparound, loads stay contiguous
                k = np.uint64(0)
                for col in range(e_lo, e_hi):
                    band_col[col - e_lo] = k
                    for r in range(r_a, r_b):
                        j0 = np.uint64(start[r * cols + col])
                        cnt = np.uint64(start[r * cols + col + 1]) - j0
                        if j0 + four <= n_all:  # copy 4 points whatever the count (no branch to mispredict)
                            for u in range(4):
                                bx[k + np.uint64(u)] = xs[j0 + np.uint64(u)]
                            for u in range(4):
                                by[k + np.uint64(u)] = ys[j0 + np.uint64(u)]
                            for u in range(4):
                                bz[k + np.uint64(u)] = zs[j0 + np.uint64(u)]
                            for u in range(four, cnt):
                                bx[k + u] = xs[j0 + u]
                                by[k + u] = ys[j0 + u]
                                bz[k + u] = zs[j0 + u]
                        else:
                            for u in range(np.uint64(0), cnt):
                                bx[k + u] = xs[j0 + u]
                                by[k + u] = ys[j0 + u]
                                bz[k + u] = zs[j0 + u]
                        k += cnt
                band_col[e_hi - e_lo] = k
                # ball sums of the block's points
                p0 = start[row * cols + b_lo]
                for col in range(b_lo, b_hi):
                    cell = row * cols + col
                    c_a = max(0, col - reach)
                    c_b = min(cols, col + reach + 1)
                    j_a = band_col[c_a - e_lo]  # the run of the whole window, shared by the cell's points
                    j_b = band_col[c_b - e_lo]
                    for i in range(start[cell], start[cell + 1]):
                        px, py, pz = xs[i], ys[i], zs[i]
                        j0, j1 = j_a, j_b
                        if not whole:  # only the columns the ball's x extent reaches
                            lo = max(c_a, int(math.floor((px - x0 - radius - eps) * inv_cell))) - e_lo
                            hi = min(c_b - 1, int(math.floor((px - x0 + radius + eps) * inv_cell))) - e_lo
                            j0 = band_col[lo]
                            j1 = band_col[hi + 1]
                        n = 0
                        sx = sy = sz = 0.0
                        sxx = sxy = sxz = syy = syz = szz = 0.0
                        for j in range(j0, j1):
                            dx = bx[j] - px
                            dy = by[j] - py
                            dz = bz[j] - pz
                            inside = _dist2(dx, dy, dz) <= r2
                            n += 1 if inside else 0
                            sx = sx + dx if inside else sx
                            sy = sy + dy if inside else sy
                            sz = sz + dz if inside else sz
                            sxx = sxx + dx * dx if inside else sxx
                            sxy = sxy + dx * dy if inside else sxy
                            sxz = sxz + dx * dz if inside else sxz
                            syy = syy + dy * dy if inside else syy
                            syz = syz + dy * dz if inside else syz
                            szz = szz + dz * dz if inside else szz
                        t = i - p0
                        sums[0, t] = n
                        sums[1, t] = sx
                        sums[2, t] = sy
                        sums[3, t] = sz
                        sums[4, t] = sxx
                        sums[5, t] = sxy
                        sums[6, t] = sxz
                        sums[7, t] = syy
                        sums[8, t] = syz
                        sums[9, t] = szz
                _sums_features(sums, start[row * cols + b_hi] - p0, float(min_points), feats)
                # per-cell means, in point order
                for col in range(b_lo, b_hi):
                    cell = row * cols + col
                    acc0 = 0.0
                    acc1 = 0.0
                    acc2 = 0.0
                    used = 0
                    for i in range(start[cell], start[cell + 1]):
                        t = i - p0
                        if feats[3, t] != 0.0:
                            acc0 += feats[0, t]
                            acc1 += feats[1, t]
                            acc2 += feats[2, t]
                            used += 1
                    if used == 0:
                        out[rr, col, o_pca] = np.nan
                        out[rr, col, o_pca + 1] = np.nan
                        out[rr, col, o_pca + 2] = np.nan
                    else:
                        out[rr, col, o_pca] = acc0 / used
                        out[rr, col, o_pca + 1] = acc1 / used
                        out[rr, col, o_pca + 2] = acc2 / used


@nb.njit(parallel=True, cache=True, nogil=True)
def cell_moments(xs, ys, zs, start, rows, cols, cell_size, x0, y0, out, row_lo=0):
    """Per-cell moment sums of the points, about each cell's own reference point, for the grid rows
    ``row_lo .. row_lo + out.shape[0] - 1``.

    ``out`` (n_rows, cols, 13) float64 receives per cell: the reference (centre x, centre y, z of the cell's
    first point), then n, sums of u, v, w and of uu, uv, uw, vv, vw, ww with (u, v, w) the offsets of the
    points from the reference. Local offsets keep the sums small and exact-ish, and independent of where
    the grid starts.
    """
    for rr in nb.prange(out.shape[0]):
        r = row_lo + rr
        cy = y0 + (rows - r - 0.5) * cell_size
        for c in range(cols):
            cell = r * cols + c
            a, b = start[cell], start[cell + 1]
            cx = x0 + (c + 0.5) * cell_size
            zr = zs[a] if b > a else 0.0
            out[rr, c, 0] = cx
            out[rr, c, 1] = cy
            out[rr, c, 2] = zr
            su = sv = sw = suu = suv = suw = svv = svw = sww = 0.0
            for i in range(a, b):
                u = xs[i] - cx
                v = ys[i] - cy
                w = zs[i] - zr
                su += u
                sv += v
                sw += w
                suu += u * u
                suv += u * v
                suw += u * w
                svv += v * v
                svw += v * w
                sww += w * w
            out[rr, c, 3] = b - a
            out[rr, c, 4] = su
            out[rr, c, 5] = sv
            out[rr, c, 6] = sw
            out[rr, c, 7] = suu
            out[rr, c, 8] = suv
            out[rr, c, 9] = suw
            out[rr, c, 10] = svv
            out[rr, c, 11] = svw
            out[rr, c, 12] = sww


@nb.njit(parallel=True, cache=True, nogil=True)
def moment_features(mom, half, min_points, out, row_lo=0):
    """Eigenvalue features of the points of each cell's ``2 half + 1`` square window from :func:`cell_moments`,
    for the rows ``row_lo .. row_lo + out.shape[0] - 1`` of ``mom`` (which holds the rows around them).

    Each neighbour's sums are moved to the centre cell's reference exactly (``sum (u + d)^2 = sum u^2 +
    2 d sum u + n d^2``), then the covariance of the window follows. Cells without points, or whose window
    holds fewer than ``min_points`` points, get NaN. ``out`` is (rows, cols, 3) float32.
    """
    rows, cols = mom.shape[0], mom.shape[1]
    for rr in nb.prange(out.shape[0]):
        r = row_lo + rr
        for c in range(cols):
            if mom[r, c, 3] == 0:
                out[rr, c, 0] = np.nan
                out[rr, c, 1] = np.nan
                out[rr, c, 2] = np.nan
                continue
            rx, ry, rz = mom[r, c, 0], mom[r, c, 1], mom[r, c, 2]
            n = su = sv = sw = suu = suv = suw = svv = svw = sww = 0.0
            for wr in range(max(0, r - half), min(rows, r + half + 1)):
                for cc in range(max(0, c - half), min(cols, c + half + 1)):
                    m = mom[wr, cc, 3]
                    if m == 0:
                        continue
                    dx = mom[wr, cc, 0] - rx
                    dy = mom[wr, cc, 1] - ry
                    dz = mom[wr, cc, 2] - rz
                    a, b, g = mom[wr, cc, 4], mom[wr, cc, 5], mom[wr, cc, 6]
                    n += m
                    su += a + m * dx
                    sv += b + m * dy
                    sw += g + m * dz
                    suu += mom[wr, cc, 7] + 2 * dx * a + m * dx * dx
                    suv += mom[wr, cc, 8] + dx * b + dy * a + m * dx * dy
                    suw += mom[wr, cc, 9] + dx * g + dz * a + m * dx * dz
                    svv += mom[wr, cc, 10] + 2 * dy * b + m * dy * dy
                    svw += mom[wr, cc, 11] + dy * g + dz * b + m * dy * dz
                    sww += mom[wr, cc, 12] + 2 * dz * g + m * dz * dz
            if n < min_points:
                out[rr, c, 0] = np.nan
                out[rr, c, 1] = np.nan
                out[rr, c, 2] = np.nan
                continue
            inv = 1.0 / n
            mx, my, mz = su * inv, sv * inv, sw * inv
            e0, e1, e2 = _eig3(suu * inv - mx * mx, suv * inv - mx * my, suw * inv - mx * mz,
                               svv * inv - my * my, svw * inv - my * mz, sww * inv - mz * mz)
            e0 = max(e0, 0.0)
            e1 = max(e1, 0.0)
            e2 = max(e2, 0.0)
            tot = e0 + e1 + e2
            if tot <= 0.0:
                tot = 1.0
            out[rr, c, 0] = e2 / tot
            out[rr, c, 1] = (e0 - e1) / tot
            out[rr, c, 2] = (e1 - e2) / tot
