"""Shared fixtures. Real sample data lives in ../shared/data; tests using it skip when it is absent."""

from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = ROOT.parent / "shared" / "data"


def shared(*parts: str) -> Path:
    """Path of a sample file in ../shared/data, skipping the test when it is absent."""
    p = SHARED_DATA.joinpath(*parts)
    if not p.exists():
        pytest.skip(f"sample data not present: {p} (tests on real data need ../shared/data)")
    return p


def assert_same_cloud(a, b) -> None:
    """Two point clouds hold the same fields, dtypes, values (bit for bit) and CRS."""
    import numpy as np

    for name in ("x", "y", "z", "intensity", "rgb", "return_number", "number_of_returns", "classification"):
        u, v = getattr(a, name), getattr(b, name)
        assert (u is None) == (v is None), name
        if u is not None:
            assert u.dtype == v.dtype and np.array_equal(u, v), name
    assert a.crs == b.crs


@pytest.fixture
def shared_data():
    return shared
