"""The parallel gathers that put point arrays into cell order equal numpy's fancy indexing."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from aerialmap.features._sort_kernels import gather


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31), n=st.integers(0, 3000), m=st.integers(0, 3000),
       dtype=st.sampled_from([np.float64, np.float32, np.uint16, np.uint8]))
def test_gathers_equal_fancy_indexing(seed, n, m, dtype):
    rng = np.random.default_rng(seed)
    a = (rng.random(n) * 200).astype(dtype)
    rows = (rng.random((n, 3)) * 200).astype(dtype)
    order = rng.integers(0, n, m if n else 0).astype(np.int32)
    got = gather(a, order)
    assert got.dtype == a.dtype and np.array_equal(got, a[order])
    got = gather(rows, order)
    assert got.dtype == rows.dtype and got.shape == (order.size, 3) and np.array_equal(got, rows[order])
