"""numba kernels of the radius-neighbourhood eigenvalue features (see :func:`geometry.pca_radius`)."""

from __future__ import annotations

import math

import numba as nb
import numpy as np

# numba tries TBB first and warns when the installed TBB is too old; OpenMP and workqueue need no extra
# library. Only the order of preference changes (a user's NUMBA_THREADING_LAYER still wins).
if nb.config.THREADING_LAYER == "default":
    nb.config.THREADING_LAYER_PRIORITY = ["omp", "workqueue", "tbb"]


@nb.njit(cache=True, nogil=True)
def counting_sort(idx: np.ndarray, n_cells: int):
    """Order of points sorted by cell (stable) and the start offset of every cell (length n_cells + 1)."""
    start = np.zeros(n_cells + 1, dtype=np.int64)
    for i in range(idx.size):
        start[idx[i] + 1] += 1
    for c in range(n_cells):
        start[c + 1] += start[c]
    fill = start[:-1].copy()
    order = np.empty(idx.size, dtype=np.int32)  # callers keep clouds below 2**31 points
    for i in range(idx.size):
        c = idx[i]
        order[fill[c]] = i
        fill[c] += 1
    return order, start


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


@nb.njit(parallel=True, cache=True, nogil=True)
def radius_features_rows(xs, ys, zs, start, row_lo, row_hi, rows, cols, reach, radius, min_points, out, o_pca,
                         cell_size, x0=0.0, y0=0.0):
    """Mean over each cell's points of ``[l2, l0 - l1, l1 - l2] / (l0 + l1 + l2)``, the eigenvalues of the
    covariance of the points within ``radius`` (3-D) of each point, for grid rows ``row_lo .. row_hi - 1``;
    written into ``out`` (row_hi - row_lo, cols, channels) float32 at channel offset ``o_pca``.

    Points are sorted by cell (``start`` offsets); points whose ball holds fewer than ``min_points`` points
    are skipped, cells without a usable point get NaN. ``(x0, y0)`` is the grid's lower-left corner in the
    coordinates of ``xs``, ``ys``. For every point and neighbouring row, only the cells the ball's
    horizontal chord can reach are scanned (one contiguous run of the sorted points); the chord is widened
    by a micrometre so that rounding never drops a cell. The points accumulated, and their order, are those
    of the full ``2 reach + 1`` square of cells: the result is that of a plain scan, with about a third
    fewer distance tests.
    """
    r2 = radius * radius
    eps = 1e-6
    inv_cell = 1.0 / cell_size
    for rr in nb.prange(row_hi - row_lo):
        row = row_lo + rr
        r_a = max(0, row - reach)
        r_b = min(rows, row + reach + 1)
        for col in range(cols):
            cell = row * cols + col
            a, b = start[cell], start[cell + 1]
            c_a = max(0, col - reach)
            c_b = min(cols, col + reach + 1)
            acc0 = 0.0
            acc1 = 0.0
            acc2 = 0.0
            used = 0
            for i in range(a, b):
                px, py, pz = xs[i], ys[i], zs[i]
                n = 0
                sx = sy = sz = 0.0
                sxx = sxy = sxz = syy = syz = szz = 0.0
                for r in range(r_a, r_b):
                    # the row's band of y (rows count from the top) and the point's distance to it
                    y_lo = (rows - r - 1) * cell_size
                    y_hi = y_lo + cell_size
                    qy = py - y0
                    dy = y_lo - qy if qy < y_lo else (qy - y_hi if qy > y_hi else 0.0)
                    dy = max(dy - eps, 0.0)
                    if dy > radius:
                        continue
                    w = math.sqrt(r2 - dy * dy) + eps
                    lo = max(c_a, int(math.floor((px - x0 - w) * inv_cell)))
                    hi = min(c_b - 1, int(math.floor((px - x0 + w) * inv_cell)))
                    if hi < lo:
                        continue
                    j0 = start[r * cols + lo]
                    j1 = start[r * cols + hi + 1]
                    for j in range(j0, j1):
                        dx = xs[j] - px
                        dy2 = ys[j] - py
                        dz = zs[j] - pz
                        if dx * dx + dy2 * dy2 + dz * dz <= r2:
                            n += 1
                            sx += dx
                            sy += dy2
                            sz += dz
                            sxx += dx * dx
                            sxy += dx * dy2
                            sxz += dx * dz
                            syy += dy2 * dy2
                            syz += dy2 * dz
                            szz += dz * dz
                if n < min_points:
                    continue
                inv = 1.0 / n
                mx, my, mz = sx * inv, sy * inv, sz * inv
                e0, e1, e2 = _eig3(sxx * inv - mx * mx, sxy * inv - mx * my, sxz * inv - mx * mz,
                                   syy * inv - my * my, syz * inv - my * mz, szz * inv - mz * mz)
                e0 = max(e0, 0.0)
                e1 = max(e1, 0.0)
                e2 = max(e2, 0.0)
                tot = e0 + e1 + e2
                if tot <= 0.0:
                    continue
                acc0 += e2 / tot
                acc1 += (e0 - e1) / tot
                acc2 += (e1 - e2) / tot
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
