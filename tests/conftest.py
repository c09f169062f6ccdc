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


def iter_points_cloud(path, crs=None):
    """The whole cloud :func:`aerialmap.io.pointcloud.iter_points` reads (its chunks concatenated): what a
    helper-decoded read must equal bit for bit."""
    from aerialmap.io.pointcloud import PointCloud, iter_points

    parts = list(iter_points(path, crs=crs))
    return parts[0] if len(parts) == 1 else PointCloud.concat(parts)


def bad_laz_copies(good: Path) -> tuple[Path, Path, Path]:
    """Three broken files beside the LAZ file ``good``: its points cut short (``cut.laz``), random bytes
    after its first 2000 (``garbage.laz``: lazrs may abort on its chunk table) and no LAS file at all
    (``notlas.laz``)."""
    import numpy as np

    data = good.read_bytes()
    cut, garbage, notlas = (good.parent / f"{n}.laz" for n in ("cut", "garbage", "notlas"))
    cut.write_bytes(data[:len(data) // 2])
    rng = np.random.default_rng(1)
    garbage.write_bytes(data[:2000] + bytes(rng.integers(0, 256, len(data) - 2000, dtype=np.uint8)))
    notlas.write_bytes(b"hello" * 100)
    return cut, garbage, notlas


def assert_errors_of_iter_points(read, paths) -> None:
    """``read(path)`` raises, for each path, the one-line error :func:`iter_points_cloud` raises."""
    from aerialmap.errors import PointCloudError

    for bad in paths:
        with pytest.raises(PointCloudError) as want:
            iter_points_cloud(bad)
        with pytest.raises(PointCloudError) as got:
            read(bad)
        assert str(got.value) == str(want.value) and "\n" not in str(got.value)


def interrupt_script(setup: str, helper: str, stop: str) -> str:
    """A Python script that runs ``setup``, sends Ctrl-C (SIGINT) to its whole process group, and on the
    KeyboardInterrupt checks that the helper process ``helper`` (an expression) outlived the signal, runs
    ``stop`` and prints ``interrupted <helper was alive> <helper stopped>``: run it with
    ``start_new_session=True``."""
    return f"""
import os, signal, sys, time
{setup}
proc = {helper}
time.sleep(0.5)
try:
    os.killpg(os.getpgid(0), signal.SIGINT)
    time.sleep(10)
except KeyboardInterrupt:
    time.sleep(0.5)  # the helper got the SIGINT too: it must still be there, for its owner to stop it
    alive = proc.poll() is None
    {stop}
    print("interrupted", alive, proc.poll() is not None)
"""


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
