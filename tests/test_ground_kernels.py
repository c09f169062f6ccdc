"""The ground filter's compiled kernels against plain numpy / scipy references, bit for bit."""

from __future__ import annotations

import numba
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import ndimage

from aerialmap.features._fill_kernels import _cholesky_band, thin_plate_blocks
from aerialmap.features._ground_kernels import (
    BELOW_CHUNK,
    below_surface_sums,
    bilinear,
    cell_blocks,
    cell_drift,
    cell_minimum_of,
    cell_runs,
    flag_below_minimum,
    gradients,
    near_surface_state,
    near_surface_sums,
    opening_objects,
    point_bounds,
)
from aerialmap.features.ground_fill import _FillCache, fill_gaps, fill_gaps_biharmonic

shapes = st.tuples(st.integers(1, 30), st.integers(1, 30))


def _raster(shape, seed: int, *, ties: bool = False) -> np.ndarray:
    rng = np.random.default_rng(seed)
    a = 100.0 + rng.normal(0.0, 1.0, shape).cumsum(axis=seed % 2)
    return np.round(a, 1) if ties else a


# ---------------------------------------------------------------------------------------------- rasters
@settings(max_examples=60, deadline=None)
@given(shapes, st.integers(1, 14), st.integers(0, 10_000), st.booleans())
def test_opening_objects_equals_scipy_openings(shape, n_win, seed, ties):
    z = _raster(shape, seed, ties=ties)
    rng = np.random.default_rng(seed)
    thresholds = rng.uniform(-0.2, 1.0) * np.arange(1, n_win + 1) * 0.2 + rng.uniform(0.0, 0.1)
    ref = np.zeros(shape, dtype=bool)
    last = z
    for r in range(1, n_win + 1):
        cur = ndimage.grey_opening(z, size=(2 * r + 1, 2 * r + 1), mode="nearest")
        ref |= (last - cur) > thresholds[r - 1]
        last = cur
    assert np.array_equal(opening_objects(z, thresholds, 1), ref)
    assert np.array_equal(opening_objects(z, thresholds, 3), ref)


@settings(max_examples=60, deadline=None)
@given(shapes, st.sampled_from([1.0, 1.5, 0.3, 2.0]), st.integers(0, 10_000))
def test_gradients_equal_numpy(shape, spacing, seed):
    a = _raster(shape, seed)
    gr, gc, gr1, gc1 = gradients(a, spacing)
    for axis, got, h in ((0, gr, spacing), (1, gc, spacing), (0, gr1, 1.0), (1, gc1, 1.0)):
        want = np.gradient(a, h, axis=axis) if a.shape[axis] > 1 else np.zeros(a.shape)
        assert np.array_equal(got, want)


def _cholesky_reference(ab: np.ndarray, bw: int) -> np.ndarray:
    """The banded Cholesky one entry at a time (the loop the kernel interleaves), in Python floats."""
    ab = ab.copy()
    for i in range(ab.shape[0]):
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
    return ab


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 40), st.integers(0, 12), st.integers(0, 10_000))
def test_cholesky_band_equals_the_entry_by_entry_loop(n, bw, seed):
    rng = np.random.default_rng(seed)
    bw = min(bw, n - 1)
    m = rng.normal(size=(n, n))
    full = m @ m.T + n * np.eye(n)
    band = np.abs(np.subtract.outer(np.arange(n), np.arange(n))) <= bw
    full = np.where(band, full, 0.0) + 2 * bw * n * np.eye(n)  # diagonally dominant: positive definite
    ab = np.zeros((n, bw + 1))
    for i in range(n):
        for k in range(min(i, bw) + 1):
            ab[i, k] = full[i, i - k]
    got = ab.copy()
    _cholesky_band(got, bw)
    assert np.array_equal(got, _cholesky_reference(ab, bw))


def test_thin_plate_blocks_of_a_plane_are_the_plane():
    r, c = np.mgrid[0:20, 0:30]
    truth = 3.0 + 0.2 * r - 0.1 * c
    values = truth.copy()
    cells = np.flatnonzero(((r - 10) ** 2 + (c - 12) ** 2 < 30).ravel())
    values.ravel()[cells] = 0.0
    thin_plate_blocks(values, cells.astype(np.int64), np.array([0, cells.size], dtype=np.int64), 2)
    np.testing.assert_allclose(values, truth, atol=1e-9)


@settings(max_examples=30, deadline=None)
@given(st.tuples(st.integers(2, 40), st.integers(2, 40)), st.integers(0, 10_000))
def test_fill_cache_equals_the_fills(shape, seed):
    rng = np.random.default_rng(seed)
    cache = _FillCache()
    masks = [rng.random(shape) < 0.6, rng.random(shape) < 0.8]
    for step in range(5):
        known = masks[min(step // 2, 1)].copy()
        known.flat[0] = True
        values = _raster(shape, seed + step)
        for shift in (0, 12):
            want = fill_gaps(values, known, iterations=5)
            assert np.array_equal(cache.harmonic(values, known, 5), want)
            both = fill_gaps_biharmonic(want, known, reach=4, origin=(7, -3), shift=shift)
            assert np.array_equal(cache.biharmonic(want, known, reach=4, origin=(7, -3), shift=shift), both)
            # the harmonic fill only where the thin-plate fill reads or keeps it, factors kept: the same bits
            assert np.array_equal(cache.rebuild(values, known, 5, reach=4, origin=(7, -3), shift=shift), both)


@pytest.mark.parametrize("factor_entries", [16, 0])
def test_fill_cache_rebuild_equals_the_fills_with_windowed_gaps(monkeypatch, factor_entries):
    # a gap solved in windows (their plan depends on the shift) with cells beyond the thin-plate reach,
    # small gaps solved whole, a mask that changes once; thin-plate factors kept (16) or not (0)
    import aerialmap.features.ground_fill as ground_fill

    monkeypatch.setattr(ground_fill, "THIN_PLATE_FACTOR_ENTRIES", factor_entries)
    rng = np.random.default_rng(11)
    shape = (110, 130)
    known = rng.random(shape) < 0.5
    known[10:100, 20:120] = False
    cache = _FillCache()
    for step in range(5):
        if step == 3:
            known = known.copy()
            known[50, 60] = True
        values = _raster(shape, step)
        for shift in (0, 12):
            want = fill_gaps_biharmonic(fill_gaps(values, known, iterations=30), known, reach=8, origin=(5, 9),
                                        shift=shift)
            got = cache.rebuild(values, known, 30, reach=8, origin=(5, 9), shift=shift)
            assert np.array_equal(got, want)


# ---------------------------------------------------------------------------------------------- points
def cell_index(x, y, cell, col0, row0, rows, cols):
    """The ground filter's 32-bit flat cell index (the lattice kernel beside Grid)."""
    from aerialmap._grid_kernels import flat_cell_index

    out = np.empty(len(x), dtype=np.int32)
    flat_cell_index(np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64), float(cell), row0, col0,
                    rows, cols, out)
    return out


def _points(n: int, shape, seed: int, cell: float):
    """Points on a lattice grid, some exactly on cell edges and centres, in random or cell order."""
    rng = np.random.default_rng(seed)
    rows, cols = shape
    col0, row0 = 1000, 4000  # lattice origin (cells)
    x = (col0 + rng.uniform(0, cols, n)) * cell
    y = (row0 - rng.uniform(0, rows, n)) * cell + cell
    k = n // 4
    x[:k] = (col0 + rng.integers(0, cols, k) + rng.choice([0.0, 0.5], k)) * cell
    y[:k] = (row0 - rng.integers(0, rows, k) + rng.choice([0.0, 0.5], k)) * cell
    idx = cell_index(x, y, cell, col0, row0, rows, cols)
    ok = idx >= 0
    x, y, idx = x[ok], y[ok], idx[ok]
    if seed % 2:
        order = np.argsort(idx, kind="stable")
        x, y, idx = x[order], y[order], idx[order]
    return x, y, idx, col0, row0


def _near_surface_reference(surface_tol, x, y, z, keep, idx, col_origin, row_origin, inv_cell, below):
    """Bilinear at every point (numpy, the kernels' arithmetic), the test, and the sums in point order."""
    rows, cols = surface_tol.shape[:2]
    fr_raw = row_origin - y * inv_cell
    fc_raw = x * inv_cell - col_origin
    s, t = _surface_tol_at_points(surface_tol, x, y, col_origin, row_origin, inv_cell)
    d = z - s
    ground = keep & (d <= t) & (d >= -below * t)
    sums = np.zeros((rows * cols, 4))
    j = idx[ground]
    jr = j // cols
    np.add.at(sums[:, 0], j, 1.0)
    np.add.at(sums[:, 1], j, z[ground])
    np.add.at(sums[:, 2], j, fr_raw[ground] - jr)
    np.add.at(sums[:, 3], j, fc_raw[ground] - (j - jr * cols))
    return ground, sums


def _sums_once(st_, x, y, z, keep, idx, args, below, margin, idx_exact, ground, blocks, *, listed=True):
    """One pass of :func:`near_surface_sums` from the state before any pass."""
    sums, bands = near_surface_state(st_.shape[0] * st_.shape[1])
    runs = cell_runs(idx, blocks, idx.size if listed else -1)
    near_surface_sums(st_, x, y, z, keep, idx, *args, below, margin, idx_exact, ground, blocks, runs, sums, bands)
    return sums


def _surface_case(shape, n, seed, below):
    cell = 1.5
    rng = np.random.default_rng(seed)
    x, y, idx, col0, row0 = _points(n, shape, seed, cell)
    surface = _raster(shape, seed, ties=seed % 3 == 0)
    tol = 0.3 + np.abs(rng.normal(0.0, 0.1, shape))
    # elevations around the surface, some right at the band's edges (decided by interpolating)
    s = bilinear(surface, x, y, col0 + 0.5, row0 + 0.5, 1.0 / cell)
    t = bilinear(tol, x, y, col0 + 0.5, row0 + 0.5, 1.0 / cell)
    z = s + rng.uniform(-3.0, 3.0, x.size) * t
    edge = rng.random(x.size) < 0.2
    z[edge] = (s + rng.choice([1.0, -below], x.size) * t)[edge]
    keep = rng.random(x.size) < 0.9
    args = (col0 + 0.5, row0 + 0.5, 1.0 / cell)
    return rng, x, y, z, keep, idx, surface, tol, args


def _margin(z, surface, tol, below):
    return 1e-9 * (1.0 + np.abs(z).max(initial=0.0) + np.abs(surface).max() + (1.0 + below) * tol.max())


@settings(max_examples=80, deadline=None)
@given(shapes, st.integers(1, 400), st.integers(0, 10_000), st.sampled_from([1.0, 2.0]), st.booleans())
def test_near_surface_sums_equal_testing_every_point(shape, n, seed, below, idx_exact):
    rng, x, y, z, keep, idx, surface, tol, args = _surface_case(shape, n, seed, below)
    st_ = np.stack([surface, tol], axis=-1)
    margin = _margin(z, surface, tol, below)
    ground = np.zeros(x.size, dtype=bool)
    one = np.array([0, x.size], dtype=np.int64)
    sums = _sums_once(st_, x, y, z, keep, idx, args, below, margin, idx_exact, ground, one)
    ref_ground, ref_sums = _near_surface_reference(st_, x, y, z, keep, idx, *args, below)
    assert np.array_equal(ground, ref_ground)
    assert np.array_equal(sums, ref_sums)
    for listed in (True, False):  # runs listed or found by scanning
        assert np.array_equal(_sums_once(st_, x, y, z, keep, idx, args, below, margin, idx_exact,
                                         np.zeros(0, dtype=bool), one, listed=listed), ref_sums)
    # in parallel over runs of points that share no cell: the same bits
    many = cell_blocks(idx, shape[0] * shape[1], shape[1], 5, 1)
    ground2 = np.zeros(x.size, dtype=bool)
    assert np.array_equal(_sums_once(st_, x, y, z, keep, idx, args, below, margin, idx_exact, ground2, many),
                          ref_sums)
    assert np.array_equal(ground2, ref_ground)


@settings(max_examples=80, deadline=None)
@given(shapes, st.integers(1, 400), st.integers(0, 10_000), st.booleans(), st.booleans(), st.booleans())
def test_near_surface_sums_over_passes_equal_testing_every_point(shape, n, seed, listed, many_blocks, tracked):
    # passes over the same points with surfaces that move a little, a lot or not at all: the cells not
    # tested again keep the sums and decisions of the last pass, which must equal testing every point;
    # tracked: also the cells whose least slack exceeds the drift of the surface and band since their test
    # (as _refine passes them)
    rng, x, y, z, keep, idx, surface, tol, args = _surface_case(shape, n, seed, 1.0)
    size = shape[0] * shape[1]
    blocks = cell_blocks(idx, size, shape[1], 5 if many_blocks else 1, 1)
    runs = cell_runs(idx, blocks, idx.size if listed else -1)
    sums, bands = near_surface_state(size)
    slack = np.full(size, -np.inf)
    last = None
    tested = []
    for step in range(8):
        below = 2.0 if step >= 5 else 1.0
        if step in (1, 4, 6):  # a small change of some cells
            pick = rng.random(shape) < 0.3
            surface = surface + pick * rng.normal(0.0, 0.05, shape)
            tol = tol + pick * np.abs(rng.normal(0.0, 0.01, shape))
        elif step == 2:  # a large change
            surface = surface + rng.normal(0.0, 1.0, shape)
        elif step == 7:  # a tiny change everywhere
            surface = surface + rng.normal(0.0, 1e-6, shape)
        st_ = np.stack([surface, tol], axis=-1)
        margin = _margin(z, surface, tol, below)
        record = step % 2 == 1
        ground = np.zeros(x.size if record else 0, dtype=bool)
        extra = ()
        if tracked:  # a pass that records the flags does not use the slacks and resets them
            drift = (cell_drift(st_, last[0], below, 2.0 * (margin + last[2])) if last is not None and last[1] == below
                     else np.full(size, np.inf))
            extra = (slack, drift)
        tested.append(near_surface_sums(st_, x, y, z, keep, idx, *args, below, margin, True, ground, blocks,
                                        runs, sums, bands, *extra))
        last = (st_, below, margin)
        ref_ground, ref_sums = _near_surface_reference(st_, x, y, z, keep, idx, *args, below)
        assert np.array_equal(sums, ref_sums)
        if record:
            assert np.array_equal(ground, ref_ground)
    assert tested[0] == size and tested[3] <= size


def test_near_surface_slack_skips_the_cells_a_small_drift_cannot_change():
    # a slope of 0.1 m per cell, ground points within 1 cm of it in a band of 5 cm, grass 0.25 m over it:
    # the 3 x 3 bounds of a cell span 0.2 m, more than the band, so they vouch for no cell; the slack (4 cm
    # at least) does: drifts of 1 mm of half the columns leave no cell to test, one of 5 cm all of them
    rng = np.random.default_rng(3)
    shape = (10, 12)
    size = shape[0] * shape[1]
    x, y, idx, col0, row0 = _points(3000, shape, 1, 1.5)
    args = (col0 + 0.5, row0 + 0.5, 1.0 / 1.5)
    surface = 10.0 + 0.1 * np.indices(shape)[1]
    tol = np.full(shape, 0.05)
    s, _ = _surface_tol_at_points(np.stack([surface, tol], axis=-1), x, y, *args)
    z = s + np.where(rng.random(x.size) < 0.7, rng.uniform(-0.01, 0.01, x.size), 0.25)
    keep = np.ones(x.size, dtype=bool)
    blocks = np.array([0, x.size], dtype=np.int64)
    runs = cell_runs(idx, blocks, x.size)
    sums, bands = near_surface_state(size)
    slack = np.full(size, -np.inf)
    odd = np.indices(shape)[1] % 2
    last = None
    for change, want in ((0.0, size), (0.001, 0), (0.001, 0), (0.05, size)):
        surface = surface + change * odd
        st_ = np.stack([surface, tol], axis=-1)
        drift = cell_drift(st_, last, 1.0, 2e-8) if last is not None else np.full(size, np.inf)
        got = near_surface_sums(st_, x, y, z, keep, idx, *args, 1.0, 1e-8, True, np.zeros(0, dtype=bool),
                                blocks, runs, sums, bands, slack, drift)
        last = st_
        assert got == want
        assert np.array_equal(sums, _near_surface_reference(st_, x, y, z, keep, idx, *args, 1.0)[1])
    plain = near_surface_state(size)  # without the slack: every cell tested in each pass
    for change in (0.0, 0.001):
        st_ = np.stack([10.0 + 0.1 * np.indices(shape)[1] + change * odd, tol], axis=-1)
        got = near_surface_sums(st_, x, y, z, keep, idx, *args, 1.0, 1e-8, True, np.zeros(0, dtype=bool),
                                blocks, runs, *plain)
    assert got == size


def test_near_surface_sums_retest_only_the_cells_whose_decisions_may_change():
    # a flat surface, ground points 5 cm from it and roof points 5 m above: every decision is sure, so a
    # second pass on the same surface tests no cell, nor does raising one cell by 0.1 m; raising it by
    # 0.3 m in all puts the ground points of its 3 x 3 cells outside their sure bounds: those are retested
    rng = np.random.default_rng(0)
    shape = (10, 12)
    x, y, idx, col0, row0 = _points(3000, shape, 1, 1.5)
    z = 10.0 + np.where(rng.random(x.size) < 0.7, rng.uniform(-0.05, 0.05, x.size), 5.0)
    keep = np.ones(x.size, dtype=bool)
    args = (col0 + 0.5, row0 + 0.5, 1.0 / 1.5)
    blocks = np.array([0, x.size], dtype=np.int64)
    runs = cell_runs(idx, blocks, x.size)
    assert runs[0].size > 1
    sums, bands = near_surface_state(shape[0] * shape[1])
    surface = np.full(shape, 10.0)
    tol = np.full(shape, 0.3)
    for surface_change, want_tested in ((0.0, 120), (0.0, 0), (0.1, 0), (0.2, 9)):
        surface[4, 5] += surface_change
        st_ = np.stack([surface, tol], axis=-1)
        ground = np.zeros(x.size, dtype=bool)
        got = near_surface_sums(st_, x, y, z, keep, idx, *args, 1.0, 1e-8, True, ground, blocks, runs, sums,
                                bands)
        ref_ground, ref_sums = _near_surface_reference(st_, x, y, z, keep, idx, *args, 1.0)
        assert got == want_tested
        assert np.array_equal(ground, ref_ground) and np.array_equal(sums, ref_sums)


def _surface_tol_at_points(surface_tol, x, y, col_origin, row_origin, inv_cell):
    """Surface and tolerance, bilinear at the points with the kernels' arithmetic (numpy)."""
    rows, cols = surface_tol.shape[:2]
    fr = np.minimum(np.maximum(row_origin - y * inv_cell, 0.0), rows - 1.0)
    fc = np.minimum(np.maximum(x * inv_cell - col_origin, 0.0), cols - 1.0)
    r0 = np.minimum(fr.astype(np.int64), max(rows - 2, 0))
    c0 = np.minimum(fc.astype(np.int64), max(cols - 2, 0))
    r1 = np.minimum(r0 + 1, rows - 1)
    c1 = np.minimum(c0 + 1, cols - 1)
    tr = fr - r0
    tc = fc - c0
    w00, w01, w10, w11 = (1.0 - tr) * (1.0 - tc), (1.0 - tr) * tc, tr * (1.0 - tc), tr * tc
    s = (w00 * surface_tol[r0, c0, 0] + w01 * surface_tol[r0, c1, 0] + w10 * surface_tol[r1, c0, 0]
         + w11 * surface_tol[r1, c1, 0])
    t = (w00 * surface_tol[r0, c0, 1] + w01 * surface_tol[r0, c1, 1] + w10 * surface_tol[r1, c0, 1]
         + w11 * surface_tol[r1, c1, 1])
    return s, t


def _below_surface_reference(surface_tol, x, y, z, keep, idx, col_origin, row_origin, inv_cell):
    """The noise sums of every point (no bounds), in point order."""
    s, t = _surface_tol_at_points(surface_tol, x, y, col_origin, row_origin, inv_cell)
    d = z - s
    sel = keep & (d >= -t) & (d < 0.0)
    size = surface_tol.shape[0] * surface_tol.shape[1]
    s2 = np.zeros(size)
    cnt = np.zeros(size)
    np.add.at(s2, idx[sel], d[sel] * d[sel])  # unbuffered: in point order, as one serial pass
    np.add.at(cnt, idx[sel], 1.0)
    return s2, cnt


@settings(max_examples=80, deadline=None)
@given(shapes, st.integers(1, 400), st.integers(0, 10_000))
def test_below_surface_sums_equal_the_sums_of_every_point(shape, n, seed):
    # points in cell order or not (seed), on cell edges and centres, some exactly on the surface (d = 0,
    # not counted) or at its tolerance below (d = -t, counted), some dropped (keep), empty cells: every
    # path (bounds or not, runs listed or found from idx, one run or several) gives the reference's bits
    rng, x, y, z, keep, idx, surface, tol, args = _surface_case(shape, n, seed, 1.0)
    st_ = np.stack([surface, tol], axis=-1)
    s, t = _surface_tol_at_points(st_, x, y, *args)
    on = rng.random(x.size) < 0.1
    z[on] = s[on]  # d = 0 exactly: not under the surface
    low = rng.random(x.size) < 0.1
    z[low] = (s - t)[low]  # d = -t up to one rounding
    ref = _below_surface_reference(st_, x, y, z, keep, idx, *args)
    size = shape[0] * shape[1]
    margin = _margin(z, surface, tol, 1.0)
    for blocks in (np.array([0, x.size], dtype=np.int64), cell_blocks(idx, size, shape[1], 5, 1)):
        for runs in (None, cell_runs(idx, blocks, idx.size), cell_runs(idx, blocks, -1)):  # listed, none, empty
            for bounds in ((-1.0, False), (margin, True), (margin, False)):
                got = below_surface_sums(st_, x, y, z, keep, idx, *args, blocks, *bounds, runs)
                assert np.array_equal(got[0], ref[0]) and np.array_equal(got[1], ref[1])


@pytest.mark.skipif(numba.config.NUMBA_NUM_THREADS < 2, reason="needs 2 numba threads")
@pytest.mark.parametrize("listed", [True, False])
def test_below_surface_sums_same_bits_with_1_and_2_threads_over_many_chunks(listed):
    # more candidate points per run of blocks than one chunk lists: the chunks flush in point order
    shape = (40, 50)
    rng, x, y, z, keep, idx, surface, tol, args = _surface_case(shape, 60_000, 1, 1.0)  # sorted by cell
    size = shape[0] * shape[1]
    st_ = np.stack([surface, tol], axis=-1)
    ref = _below_surface_reference(st_, x, y, z, keep, idx, *args)
    assert ref[1].sum() > 2 * BELOW_CHUNK
    blocks = cell_blocks(idx, size, shape[1], 2, 1000)
    assert blocks.size == 3
    runs = cell_runs(idx, blocks, idx.size if listed else -1)
    margin = _margin(z, surface, tol, 1.0)
    for k in (1, 2):
        got = _with_threads(k, lambda: below_surface_sums(st_, x, y, z, keep, idx, *args, blocks, margin, True, runs))
        assert np.array_equal(got[0], ref[0]) and np.array_equal(got[1], ref[1])


@pytest.mark.parametrize("n_chunks", [1, 3, 64])
def test_point_bounds_equal_numpy_and_find_every_non_finite_value(n_chunks):
    rng = np.random.default_rng(7)
    x, y, z = (rng.normal(0.0, 1e3, 1000) for _ in range(3))
    finite, b = point_bounds(x, y, z, n_chunks)
    assert finite and b.tolist() == [x.min(), y.min(), x.max(), y.max(), z.min(), z.max()]
    for a in (x, y, z):
        for bad in (np.nan, np.inf, -np.inf):
            for at in (0, 517, 999):
                keep = a[at]
                a[at] = bad
                assert not point_bounds(x, y, z, n_chunks)[0]
                a[at] = keep


def test_cell_runs_list_the_runs_of_each_block():
    idx = np.array([0, 0, 1, 1, 1, 5, 5, 6, 9, 9], dtype=np.int32)
    blocks = np.array([0, 4, 10], dtype=np.int64)
    run_ptr, run_cell, run_blocks = cell_runs(idx, blocks, 10)
    assert run_ptr.tolist() == [0, 2, 4, 5, 7, 8, 10]  # the run of cell 1 is cut where a block starts
    assert run_cell.tolist() == [0, 1, 1, 5, 6, 9]
    assert run_blocks.tolist() == [0, 2, 6]
    assert all(a.size == 0 for a in cell_runs(idx, blocks, 5))  # more runs than allowed: none listed


@settings(max_examples=60, deadline=None)
@given(shapes, st.integers(1, 300), st.integers(0, 10_000))
def test_cell_minimum_and_low_flags_equal_numpy(shape, n, seed):
    cell = 1.5
    rng = np.random.default_rng(seed)
    x, y, idx, col0, row0 = _points(n, shape, seed, cell)
    z = np.round(rng.uniform(5.0, 15.0, x.size), 1)  # ties, no signed zeros
    one = np.array([0, x.size], dtype=np.int64)
    zmin = cell_minimum_of(idx, z, shape[0] * shape[1], one)
    want = np.full(shape[0] * shape[1], np.inf)
    np.minimum.at(want, idx, z)
    assert np.array_equal(zmin, want)
    ref = np.where(rng.random(want.size) < 0.5, want + rng.uniform(0.0, 3.0, want.size), -np.inf)
    flags = rng.random(x.size) < 0.1
    before = flags.copy()
    n_new, kept_min = flag_below_minimum(idx, z, ref, 1.0, flags, want.size, one)
    want_flags = before | (z < ref[idx] - 1.0)
    assert np.array_equal(flags, want_flags)
    assert n_new == int((want_flags & ~before).sum())
    want_min = np.full(want.size, np.inf)
    np.minimum.at(want_min, idx[~want_flags], z[~want_flags])
    assert np.array_equal(kept_min, want_min)
    many = cell_blocks(idx, want.size, shape[1], 4, 1)
    assert np.array_equal(cell_minimum_of(idx, z, want.size, many), want)
    flags2 = before.copy()
    n2, kept2 = flag_below_minimum(idx, z, ref, 1.0, flags2, want.size, many)
    assert n2 == n_new and np.array_equal(flags2, want_flags) and np.array_equal(kept2, want_min)


@settings(max_examples=100, deadline=None)
@given(shapes, st.integers(0, 500), st.integers(0, 10_000), st.integers(1, 8), st.integers(1, 50))
def test_cell_blocks_share_no_cell(shape, n, seed, n_blocks, min_points):
    rng = np.random.default_rng(seed)
    size = shape[0] * shape[1]
    idx = rng.integers(-1, size, n).astype(np.int32)
    if seed % 3:
        idx.sort()
        if seed % 3 == 2 and n > 2:  # a few points out of order, as rounding puts them near cell edges
            k = rng.integers(0, n, 3)
            idx[k] = idx[np.minimum(k + 2, n - 1)]
    b = cell_blocks(idx, size, shape[1], n_blocks, min_points)
    assert b[0] == 0 and b[-1] == n and b.size >= 2
    assert n == 0 or np.all(np.diff(b) > 0)
    assert b.size - 1 <= max(1, n_blocks)
    wrapped = np.where(idx < 0, idx + size, idx)
    run = np.searchsorted(b, np.arange(n), side="right") - 1
    for j in np.unique(wrapped):
        assert np.unique(run[wrapped == j]).size == 1


def test_cell_blocks_of_sorted_points_are_as_many_as_asked():
    idx = np.repeat(np.arange(100 * 50, dtype=np.int32), 3)  # 100 rows of 50 cells, 3 points each
    for k in (1, 2, 3, 7):
        b = cell_blocks(idx, 100 * 50, 50, k, 10)
        assert b.size == k + 1 and np.all(np.diff(b) > 0)
        assert np.all(idx[b[1:-1]] % 50 == 0)  # cut where a row of cells starts
    assert cell_blocks(idx[::-1].copy(), 100 * 50, 50, 4, 10).tolist() == [0, idx.size]  # not sorted: one run


def _with_threads(k: int, fn):
    prev = numba.get_num_threads()
    numba.set_num_threads(k)
    try:
        return fn()
    finally:
        numba.set_num_threads(prev)


@pytest.mark.skipif(numba.config.NUMBA_NUM_THREADS < 2, reason="needs 2 numba threads")
@pytest.mark.parametrize("sort", [True, False])
def test_ground_filter_same_bits_with_1_and_2_threads(sort):
    from aerialmap.features.ground import GroundConfig, ground_model, ground_surface, height_above_ground
    from aerialmap.grid import Grid

    # a rolling terrain with boxes and gaps; enough points for several runs of MIN_BLOCK_POINTS
    rng = np.random.default_rng(5)
    n = 400_000
    x = rng.uniform(0.0, 300.0, n)
    y = rng.uniform(0.0, 300.0, n)
    z = 100.0 + 5.0 * np.sin(x / 40.0) + 3.0 * np.cos(y / 25.0) + rng.normal(0.0, 0.05, n)
    box = ((x % 60.0) < 20.0) & ((y % 70.0) < 25.0)
    z[box] += 8.0
    z[rng.random(n) < 0.001] -= 10.0  # low outliers
    gap = (np.hypot(x - 150.0, y - 150.0) < 30.0) | ((x > 200.0) & (x < 215.0))  # thin-plate gaps
    x, y, z = x[~gap], y[~gap], z[~gap]
    grid = Grid.from_bounds(0.0, 0.0, 300.0 - 1e-9, 300.0 - 1e-9, 0.3)
    if sort:
        order = np.argsort(grid.flat_index(x, y), kind="stable")
        x, y, z = x[order], y[order], z[order]
    cfg = GroundConfig()

    def run():
        dtm = ground_surface(x, y, z, grid, cfg)
        m = ground_model(x, y, z, cfg)
        return dtm, height_above_ground(x, y, z, dtm, grid, dtype=np.float32), m.dtm, m.ground, m.low_outlier

    one = _with_threads(1, run)
    two = _with_threads(2, run)
    assert one[4].any() and one[3].any() and not one[3].all()
    for a, b in zip(one, two, strict=True):
        assert a.dtype == b.dtype and np.array_equal(a, b)


@pytest.mark.skipif(numba.config.NUMBA_NUM_THREADS < 2, reason="needs 2 numba threads")
def test_raster_kernels_same_bits_with_1_and_2_threads():
    rng = np.random.default_rng(3)
    z = np.cumsum(rng.normal(0.0, 0.3, (97, 131)), axis=1) + rng.normal(0.0, 0.2, (97, 131))
    known = rng.random(z.shape) < 0.3
    known[20:60, 30:90] = False  # a gap solved in windows
    thresholds = 0.15 * 1.5 * np.arange(1, 9) + 0.05

    def run():
        filled = fill_gaps(z, known, iterations=30)
        objects = opening_objects(z, thresholds, numba.get_num_threads())
        return filled, fill_gaps_biharmonic(filled, known, reach=8), objects, *gradients(z, 1.5)

    for a, b in zip(_with_threads(1, run), _with_threads(2, run), strict=True):
        assert np.array_equal(a, b)


def test_near_surface_sums_checks_every_point_without_exact_cell_indices():
    # a point at z = 0 far below a surface at 10 m: rejected whichever path decides it
    st_ = np.stack([np.full((3, 3), 10.0), np.full((3, 3), 0.3)], axis=-1)
    x = np.array([1.6, 2.0])
    y = np.array([-1.6, -2.0])
    z = np.array([0.0, 10.1])
    idx = cell_index(x, y, 1.0, 0, 0, 3, 3)
    for exact in (False, True):
        ground = np.zeros(2, dtype=bool)
        sums = _sums_once(st_, x, y, z, np.ones(2, dtype=bool), idx, (0.5, 0.5, 1.0), 1.0, 1e-8, exact, ground,
                          np.array([0, 2], dtype=np.int64))
        assert ground.tolist() == [False, True]
        assert sums[:, 0].sum() == 1.0 and sums[:, 1].sum() == 10.1
