"""start_read: a helper process decodes a large LAZ file into shared memory while the caller does other work;
the cloud must be the one read_points returns, bit for bit, and its errors the same."""

import warnings

import pytest
from conftest import assert_same_cloud, interrupt_script, random_las

from aerialmap.errors import PointCloudError
from aerialmap.io import pointcloud
from aerialmap.io.pointcloud import read_points, start_read

N = 60_000


def _write(path, fmt=7, n=N, seed=0):
    return random_las(path, fmt=fmt, n=n, seed=seed)


@pytest.fixture
def small_threshold(monkeypatch):
    monkeypatch.setattr(pointcloud, "HELPER_MIN_POINTS", 1000)
    monkeypatch.setattr(pointcloud, "_HELPER_SLOTS", 3)


@pytest.mark.parametrize("fmt", [3, 7, 8])
@pytest.mark.parametrize("classification", [False, True])
def test_helper_read_equals_read_points(tmp_path, small_threshold, fmt, classification):
    p = _write(tmp_path / f"f{fmt}.laz", fmt=fmt)
    # chunks of 7 000 points: 9 chunks through 3 slots, so every slot is reused (the flow control runs)
    pending = start_read(p, classification=classification, chunk_size=7000)
    assert pending.helped
    got = pending.result()
    want = read_points(p, classification=classification)
    assert_same_cloud(got, want)
    assert (got.classification is not None) == classification
    assert len(got) == N


def test_small_and_uncompressed_files_are_read_in_process(tmp_path):
    laz = _write(tmp_path / "small.laz", n=5000)
    pending = start_read(laz)
    assert not pending.helped  # below HELPER_MIN_POINTS
    assert_same_cloud(pending.result(), read_points(laz))


def test_uncompressed_las_has_no_helper(tmp_path, small_threshold):
    las = _write(tmp_path / "f.las")
    pending = start_read(las)
    assert not pending.helped
    assert_same_cloud(pending.result(), read_points(las))


def test_truncated_file_gives_the_read_points_error(tmp_path, small_threshold):
    p = _write(tmp_path / "whole.laz")
    data = p.read_bytes()
    cut = tmp_path / "cut.laz"
    cut.write_bytes(data[: len(data) * 2 // 3])
    with pytest.raises(PointCloudError) as direct:
        read_points(cut)
    pending = start_read(cut, chunk_size=7000)
    with pytest.raises(PointCloudError) as helped:
        pending.result()
    assert str(helped.value) == str(direct.value)


def test_missing_file_error_comes_from_result(tmp_path):
    pending = start_read(tmp_path / "nope.laz")
    assert not pending.helped
    with pytest.raises(Exception) as err:
        pending.result()
    assert "not found" in str(err.value)


def test_close_stops_the_helper(tmp_path, small_threshold):
    p = _write(tmp_path / "f.laz")
    pending = start_read(p, chunk_size=2000)  # 30 chunks: the helper waits for slots that are never freed
    proc = pending._helper.proc
    pending.close()
    assert proc.poll() is not None
    assert not pending.helped
    assert_same_cloud(pending.result(), read_points(p))  # then read in this process


def test_crs_override_warns_once(tmp_path, small_threshold):
    p = _write(tmp_path / "f.laz")
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        got = start_read(p, crs="EPSG:32631").result()
    assert sum("replaces the header's CRS" in str(x.message) for x in w) == 1
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert_same_cloud(got, read_points(p, crs="EPSG:32631"))


def test_helper_can_be_turned_off(tmp_path, small_threshold, monkeypatch):
    p = _write(tmp_path / "f.laz")
    monkeypatch.setenv("AERIALMAP_READ_HELPER", "0")
    pending = start_read(p)
    assert not pending.helped
    assert_same_cloud(pending.result(), read_points(p))


def test_ctrl_c_during_the_read_prints_no_traceback_from_the_helper(tmp_path):
    """Ctrl-C reaches the whole process group: the helper must leave it to the reader (which stops it) and
    print nothing (a helper that handled it itself printed a BrokenPipeError traceback when the reader had
    already gone), so the reader's KeyboardInterrupt handling is the only thing the user sees."""
    import subprocess
    import sys

    p = _write(tmp_path / "f.laz")
    setup = f"""from aerialmap.io import pointcloud
pointcloud.HELPER_MIN_POINTS, pointcloud._HELPER_SLOTS = 1000, 3
pending = pointcloud.start_read({str(p)!r}, chunk_size=2000)  # 30 chunks, 3 slots: the helper waits"""
    script = interrupt_script(setup, "pending._helper.proc", "pending.close()")
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60,
                       start_new_session=True)
    assert r.stdout.split() == ["interrupted", "True", "True"], r.stdout + r.stderr
    assert "Traceback" not in r.stderr, r.stderr
