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

def random_las(path, *, fmt: int = 7, n: int = 30_000, seed: int = 0, crs: int | None = 2154,
               scan_flags: bool = True) -> Path:
    """A LAS/LAZ file (by its suffix) of ``n`` random points of point format ``fmt`` in an 80 m square:
    coordinates, intensity, classes, returns, colour and GPS time where the format has them, the scan
    direction flag with ``scan_flags``, and an EPSG ``crs`` (or none)."""
    import laspy
    import numpy as np

    rng = np.random.default_rng(seed)
    las = laspy.LasData(laspy.LasHeader(point_format=fmt, version="1.4" if fmt >= 6 else "1.2"))
    las.header.scales = [0.001] * 3
    las.header.offsets = [700000, 6600000, 0]
    if crs:
        import pyproj

        las.header.add_crs(pyproj.CRS.from_epsg(crs))
    las.x = 700000 + rng.uniform(0, 80, n)
    las.y = 6600000 + rng.uniform(0, 80, n)
    las.z = rng.uniform(100, 130, n)
    las.intensity = rng.integers(0, 60000, n).astype(np.uint16)
    las.classification = rng.choice([1, 2, 3, 5, 6], n).astype(np.uint8)
    n_ret = rng.integers(1, (15 if fmt >= 6 else 7) + 1, n).astype(np.uint8)
    las.number_of_returns = n_ret
    las.return_number = (rng.integers(0, 2**16, n) % n_ret + 1).astype(np.uint8)
    if scan_flags:
        las.scan_direction_flag = rng.integers(0, 2, n).astype(bool)
    if "red" in las.point_format.dimension_names:
        las.red, las.green, las.blue = rng.integers(0, 65536, (3, n)).astype(np.uint16)
    if "gps_time" in las.point_format.dimension_names:
        las.gps_time = rng.uniform(0, 1e6, n)
    las.write(str(path))
    return Path(path)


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
