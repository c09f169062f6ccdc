import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from aerialmap.errors import InputError
from aerialmap.grid import Grid


def test_from_bounds_hand_checked():
    g = Grid.from_bounds(10.0, 20.0, 10.9, 20.5, cell_size=0.5)
    # x: floor(10/0.5)=20 .. floor(10.9/0.5)=21 -> 2 cols; y: floor(20/0.5)=40 .. floor(20.5/0.5)=41 -> 2 rows
    assert (g.col0, g.row0, g.rows, g.cols) == (20, 41, 2, 2)
    assert g.bounds == (10.0, 20.0, 11.0, 21.0)
    assert g.transform.c == 10.0 and g.transform.f == 21.0 and g.transform.e == -0.5
    r, c = g.world_to_cell(np.array([10.1, 10.6]), np.array([20.9, 20.1]))
    assert r.tolist() == [0, 1] and c.tolist() == [0, 1]


def test_neighbouring_grids_share_lattice():
    a = Grid.from_bounds(0.05, 0.05, 49.9, 49.9, 0.3)
    b = Grid.from_bounds(50.0, 0.1, 99.9, 49.9, 0.3)
    u = a.union(b)
    sa, sb = a.window_in(u), b.window_in(u)
    assert sa[1].stop <= sb[1].start + 1  # columns adjacent or overlapping by the shared edge cell only
    ra, ca = a.world_to_cell(np.array([30.0]), np.array([30.0]))
    ru, cu = u.world_to_cell(np.array([30.0]), np.array([30.0]))
    assert ru[0] == ra[0] + sa[0].start and cu[0] == ca[0] + sa[1].start


def test_invalid_cell_size():
    with pytest.raises(InputError, match="cell size"):
        Grid.from_bounds(0, 0, 1, 1, cell_size=0)


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 500), st.floats(0.05, 5.0), st.floats(-1e5, 1e5), st.floats(-1e5, 1e5), st.integers(0, 2**31))
def test_binning_keeps_every_point(n, cell, x0, y0, seed):
    rng = np.random.default_rng(seed)
    x = x0 + rng.uniform(0, 50, n)
    y = y0 + rng.uniform(0, 50, n)
    g = Grid.from_points(x, y, cell)
    idx = g.bin_points(x, y)
    counts = np.bincount(idx, minlength=g.size)
    assert counts.sum() == n and idx.min() >= 0 and idx.max() < g.size


@settings(max_examples=60, deadline=None)
@given(st.integers(-10**6, 10**6), st.integers(-10**6, 10**6), st.integers(1, 300), st.integers(1, 300),
       st.sampled_from([0.1, 0.25, 0.3, 1.0, 2.5]))
def test_world_cell_round_trip(col0, row0, rows, cols, cell):
    g = Grid(col0, row0, rows, cols, cell)
    rr, cc = np.meshgrid(np.arange(rows), np.arange(cols), indexing="ij")
    x, y = g.cell_to_world(rr, cc)
    r2, c2 = g.world_to_cell(x, y)
    assert np.array_equal(r2, rr) and np.array_equal(c2, cc)
    g2 = Grid.from_transform(g.transform, g.shape)
    assert (g2.col0, g2.row0, g2.rows, g2.cols) == (g.col0, g.row0, g.rows, g.cols)
