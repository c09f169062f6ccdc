"""DecodePool: long-lived helper processes decode small LAZ files for the batch's point stores; the cloud
must be the one iter_points gives, bit for bit, its errors the same, and a store written with the pool the
same bytes as one written without."""

import os
import signal

import pytest
from conftest import assert_errors_of_iter_points, assert_same_cloud, bad_laz_copies, iter_points_cloud, random_las

from aerialmap.batch.tiles import STORE_FILE, STORE_SIDECAR, Tile, write_store
from aerialmap.io import pointcloud
from aerialmap.io.pointcloud import DecodePool


def _write(path, fmt=7, n=30_000, seed=0, crs=2154):
    return random_las(path, fmt=fmt, n=n, seed=seed, crs=crs, scan_flags=False)


@pytest.fixture
def pool():
    with DecodePool(2) as p:
        assert p.size == 2  # memfd and the lazrs wheel are there on Linux
        yield p


def test_pool_read_equals_iter_points(tmp_path, pool):
    # formats 3 (LAS 1.2), 7 and 8 (layered LAS 1.4); sizes growing, so the shared memory grows; a CRS given
    for i, (fmt, n) in enumerate([(3, 5_000), (7, 30_000), (8, 90_000), (7, 70_000)]):
        p = _write(tmp_path / f"f{i}.laz", fmt=fmt, n=n, seed=i)
        assert_same_cloud(pool.read(p), iter_points_cloud(p))
    assert_same_cloud(pool.read(p, crs="EPSG:2154"), iter_points_cloud(p, crs="EPSG:2154"))
    assert pool.helped == 5


def test_pool_errors_are_iter_points_errors(tmp_path, pool):
    good = _write(tmp_path / "good.laz", n=60_000)
    assert_errors_of_iter_points(pool.read, bad_laz_copies(good))  # the helper fails: iter_points' errors
    assert_same_cloud(pool.read(good), iter_points_cloud(good))  # the helpers still serve after a bad file
    assert pool.helped >= 1


def test_dead_helper_falls_back(tmp_path, pool):
    p = _write(tmp_path / "a.laz")
    for h in pool._all:
        os.kill(h.proc.pid, signal.SIGKILL)
        h.proc.wait()
    assert_same_cloud(pool.read(p), iter_points_cloud(p))
    assert pool.helped == 0


def test_helpers_off_by_environment(tmp_path, monkeypatch):
    monkeypatch.setenv("AERIALMAP_READ_HELPER", "0")
    p = _write(tmp_path / "a.laz")
    with DecodePool(2) as off:
        assert off.size == 0
        assert_same_cloud(off.read(p), iter_points_cloud(p))


def test_large_and_las_files_read_here(tmp_path, pool, monkeypatch):
    monkeypatch.setattr(pointcloud, "POOL_MAX_POINTS", 10_000)
    big = _write(tmp_path / "big.laz", n=20_000)
    las = _write(tmp_path / "plain.las", n=5_000)
    assert_same_cloud(pool.read(big), iter_points_cloud(big))
    assert_same_cloud(pool.read(las), iter_points_cloud(las))
    assert pool.helped == 0


def test_store_with_pool_same_bytes(tmp_path, pool):
    files = [_write(tmp_path / "t.laz", fmt=8, n=50_000, seed=3), _write(tmp_path / "nocrs.laz", n=9_000, crs=None)]
    data = files[0].read_bytes()
    (tmp_path / "cut.laz").write_bytes(data[:len(data) // 3])
    files.append(tmp_path / "cut.laz")
    for f in files:
        box = (700000, 6600000, 700080, 6600080)
        tile = Tile(name=f.stem, path=f, count=50_000, bounds=box, footprint=box, fingerprint="x")
        a = write_store(tile, tmp_path / "plain" / f.stem, crs=None, cell_size=0.5, key="k")
        b = write_store(tile, tmp_path / "pooled" / f.stem, crs=None, cell_size=0.5, key="k", pool=pool)
        assert a == b
        for name in (STORE_SIDECAR, STORE_FILE):
            pa, pb = tmp_path / "plain" / f.stem / name, tmp_path / "pooled" / f.stem / name
            assert pa.exists() == pb.exists()
            if pa.exists():
                assert pa.read_bytes() == pb.read_bytes()
    assert not b["ok"] and "cut.laz" in b["error"]
    assert pool.helped == 2
