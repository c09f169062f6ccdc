"""The radius PCA kernel (``radius_features_rows``) against a brute-force NumPy reference.

The kernel scans a band of points ordered by column with masked, vectorised sums and computes the
eigenvalues without acos/cos; these tests check that it still finds exactly the neighbours of the plain
``dx * dx + dy * dy + dz * dz <= r2`` test (counts through ``min_points``, on a lattice full of distances
that round to the radius), that the features match ``numpy.linalg.eigvalsh`` and that the result does not
depend on the strip of rows or the number of threads. No timing here (see scripts/bench_pca.py).
"""

import math

import numba
import numpy as np
import pytest

from aerialmap.features._pca_kernels import (
    _BLOCK,
    _cos_third_acos,
    _eig3,
    _eig3_poly,
    counting_sort,
    radius_features_rows,
)
from aerialmap.grid import Grid


def _sorted(x, y, z, grid):
    idx = grid.flat_index(x, y)
    order, start = counting_sort(idx.astype(np.int64), grid.size)
    return (np.ascontiguousarray(x[order], dtype=np.float64), np.ascontiguousarray(y[order], dtype=np.float64),
            np.ascontiguousarray(z[order], dtype=np.float64), start)


def _kernel(x, y, z, grid, radius, min_points=3, lo=0, hi=None):
    xs, ys, zs, start = _sorted(x, y, z, grid)
    hi = grid.rows if hi is None else hi
    out = np.empty((hi - lo, grid.cols, 3), dtype=np.float32)
    reach = int(np.ceil(radius / grid.cell_size))
    radius_features_rows(xs, ys, zs, start, lo, hi, grid.rows, grid.cols, reach, radius, min_points, out, 0,
                         grid.cell_size, grid.xmin, grid.ymin)
    return out


def _brute(x, y, z, grid, radius, min_points=3):
    """Per-cell mean features and per-point neighbour counts, by a scan of all pairs."""
    r2 = radius * radius
    n = len(x)
    counts = np.zeros(n, dtype=np.int64)
    feats = np.full((n, 3), np.nan)
    for i in range(n):
        dx, dy, dz = x - x[i], y - y[i], z - z[i]
        ball = dx * dx + dy * dy + dz * dz <= r2  # NumPy: no FMA, the same rounding as the kernel's test
        counts[i] = ball.sum()
        if counts[i] < min_points:
            continue
        d = np.stack([dx[ball], dy[ball], dz[ball]], axis=1)
        cov = d.T @ d / counts[i] - np.outer(d.mean(0), d.mean(0))
        l2, l1, l0 = np.clip(np.linalg.eigvalsh(cov), 0, None)
        tot = l0 + l1 + l2
        if tot > 0:
            feats[i] = [l2 / tot, (l0 - l1) / tot, (l1 - l2) / tot]
    idx = grid.flat_index(x, y)
    out = np.full((grid.size, 3), np.nan)
    for c in np.unique(idx):
        f = feats[idx == c]
        f = f[~np.isnan(f[:, 0])]
        if len(f):
            out[c] = f.mean(0)
    return out.reshape(grid.rows, grid.cols, 3), counts


def _bits(a):
    return np.ascontiguousarray(a, dtype=np.float32).view(np.uint32)


def test_cos_third_acos_matches_libm():
    r = np.concatenate([np.linspace(-1, 1, 20001), [-1.0, -1 + 1e-16, 1 - 1e-16, 1.0]])
    err = max(abs(_cos_third_acos(v) - math.cos(math.acos(v) / 3)) for v in r)
    assert err < 4e-15


def test_eig3_poly_matches_eigvalsh_and_closed_form():
    rng = np.random.default_rng(1)
    mats = [np.zeros((3, 3)), np.eye(3) * 0.25, np.diag([1.0, 1.0, 0.0]), np.diag([1.0, 0.0, 0.0]),
            np.diag([2.0, 1.0, 1.0])]
    for _ in range(2000):
        p = rng.normal(size=(int(rng.integers(2, 8)), 3)) * rng.uniform(1e-3, 1, 3)
        mats.append(p.T @ p)
    for a in mats:
        args = (a[0, 0], a[0, 1], a[0, 2], a[1, 1], a[1, 2], a[2, 2])
        ev = np.linalg.eigvalsh(a)[::-1]
        got = np.array(_eig3_poly(*args))
        scale = max(ev[0] - ev[2], abs(ev).max(), 1e-300)
        assert np.abs(got - ev).max() <= 1e-7 * scale
        assert np.abs(got - np.array(_eig3(*args))).max() <= 1e-7 * scale


@pytest.fixture(scope="module")
def mixed_cloud():
    """A sloped plane, a vertical post, duplicated points and scattered points over 4.2 x 3 m."""
    rng = np.random.default_rng(11)
    n = 1200
    x = rng.uniform(100.0, 104.2, n)
    y = rng.uniform(50.0, 53.0, n)
    z = 7 + 0.3 * x + rng.normal(0, 0.03, n)
    post = rng.random(n) < 0.1
    x[post], y[post] = 101.1 + rng.normal(0, 0.02, post.sum()), 51.7 + rng.normal(0, 0.02, post.sum())
    z[post] = 40 + rng.uniform(0, 4, post.sum())
    x[:20], y[:20], z[:20] = x[20], y[20], z[20]  # 21 copies of one point
    grid = Grid.from_bounds(100.0, 50.0, 104.2, 53.0, 0.3)
    return x, y, z, grid


@pytest.mark.parametrize("radius", [0.3, 0.6, 0.95])
def test_radius_kernel_equals_brute_force(mixed_cloud, radius):
    x, y, z, grid = mixed_cloud
    got = _kernel(x, y, z, grid, radius)
    want, _ = _brute(x, y, z, grid, radius)
    assert np.array_equal(np.isnan(got), np.isnan(want))
    assert (~np.isnan(got)).sum() > 50
    np.testing.assert_allclose(got, want, atol=2e-6, equal_nan=True)


@pytest.mark.parametrize("cell, radii", [(0.3, (0.3, 0.6, math.hypot(0.3, 0.3), math.hypot(0.6, 0.3))),
                                         (0.25, (0.25, 0.5, 0.75))])
def test_radius_kernel_counts_exact_on_a_lattice(cell, radii):
    """One point per cell at the cell centres, z on a staircase of one cell: with 0.3 m cells many distances
    round to next to the radius, with 0.25 m cells (exact binary fractions) many equal it exactly. A cell is
    NaN exactly when its point has fewer than ``min_points`` neighbours (or none but itself: a zero
    covariance), and the features match the brute force."""
    rows, cols = 9, 11
    grid = Grid.from_bounds(0.0, 0.0, cols * cell, rows * cell, cell)
    c, r = np.meshgrid(np.arange(cols), np.arange(rows))
    x = (c.ravel() + 0.5) * cell
    y = (r.ravel() + 0.5) * cell
    z = np.where((c.ravel() + r.ravel()) % 3 == 0, cell, 0.0)
    for radius in radii:
        want, counts = _brute(x, y, z, grid, radius, 1)
        np.testing.assert_allclose(_kernel(x, y, z, grid, radius, min_points=1), want, atol=2e-6, equal_nan=True)
        cell_of = grid.flat_index(x, y)
        for k in sorted(set(counts.tolist()) | {int(counts.max()) + 1}):
            got = _kernel(x, y, z, grid, radius, min_points=k)[..., 0].ravel()
            expect_nan = np.ones(grid.size, bool)
            expect_nan[cell_of] = counts < max(k, 2)
            assert np.array_equal(np.isnan(got), expect_nan), (radius, k)


@pytest.mark.parametrize("radius", [0.6, 0.6 - 1e-9, 0.45, 0.6 + 1e-9])
def test_radius_kernel_points_on_column_edges(radius):
    """Points on the column edges of a grid far from the origin and one ulp either side of them, in rows at
    one y and two z, so many pairs lie about one radius apart in x. With the radius a whole number of cells
    (0.6, and 0.6 - 1e-9 within the margin) every point of a cell scans the same run of whole columns; with
    0.45 and 0.6 + 1e-9 each point scans the columns its ball reaches. Both give the brute force's
    neighbours: features, and a cell is NaN at ``min_points = k`` exactly when none of its points has k
    neighbours."""
    cell = 0.3
    grid = Grid.from_bounds(652000.0, 6862000.0, 652000.0 + 12 * cell, 6862000.0 + 6 * cell, cell)
    edges = grid.xmin + np.arange(1, grid.cols) * cell
    xv = np.concatenate([edges, np.nextafter(edges, -np.inf), np.nextafter(edges, np.inf)])
    yv = grid.ymin + (np.arange(grid.rows) + 0.5) * cell
    x, y = (a.ravel() for a in np.meshgrid(xv, yv))
    z = np.where(np.arange(x.size) % 3 == 0, 0.01, 0.0)
    got = _kernel(x, y, z, grid, radius)
    want, counts = _brute(x, y, z, grid, radius)
    assert counts.max() > 3
    assert np.array_equal(np.isnan(got), np.isnan(want))
    np.testing.assert_allclose(got, want, atol=2e-6, equal_nan=True)
    most = np.zeros(grid.size, dtype=np.int64)  # the largest neighbour count of each cell's points
    np.maximum.at(most, grid.flat_index(x, y), counts)
    for k in sorted(set(counts.tolist())):
        nan = np.isnan(_kernel(x, y, z, grid, radius, min_points=k)[..., 0].ravel())
        assert np.array_equal(nan, most < max(k, 2)), k


def test_radius_kernel_across_column_blocks():
    """A strip wider than a band block (``_BLOCK`` columns): block edges change nothing."""
    rng = np.random.default_rng(5)
    n = 2500
    width = (_BLOCK * 2 + 20) * 0.3
    x = rng.uniform(0, width, n)
    y = rng.uniform(0, 1.5, n)
    z = rng.normal(0, 0.2, n) + np.sin(x)
    grid = Grid.from_bounds(0.0, 0.0, width, 1.5, 0.3)
    assert grid.cols > 2 * _BLOCK
    got = _kernel(x, y, z, grid, 0.6)
    want, _ = _brute(x, y, z, grid, 0.6)
    assert np.array_equal(np.isnan(got), np.isnan(want))
    np.testing.assert_allclose(got, want, atol=2e-6, equal_nan=True)


def test_radius_kernel_strips_and_threads_bit_exact(mixed_cloud):
    x, y, z, grid = mixed_cloud
    whole = _kernel(x, y, z, grid, 0.6)
    for lo, hi in ((0, 1), (2, 5), (4, grid.rows), (grid.rows - 1, grid.rows)):
        assert np.array_equal(_bits(_kernel(x, y, z, grid, 0.6, lo=lo, hi=hi)), _bits(whole[lo:hi]))
    n = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        one = _kernel(x, y, z, grid, 0.6)
    finally:
        numba.set_num_threads(n)
    assert np.array_equal(_bits(one), _bits(whole))
