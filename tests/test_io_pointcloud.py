import warnings

import laspy
import numpy as np
import pytest

from aerialmap.errors import CRSError, MissingPathError, PointCloudError
from aerialmap.io.pointcloud import PointCloud, iter_points, read_info, read_points, write_las


def _cloud(n=1000, seed=0, rgb=True, crs="EPSG:2154"):
    rng = np.random.default_rng(seed)
    return PointCloud(
        x=np.round(700000 + rng.uniform(0, 50, n), 3), y=np.round(6600000 + rng.uniform(0, 50, n), 3),
        z=np.round(rng.uniform(100, 120, n), 3), intensity=rng.integers(0, 4000, n).astype(np.uint16),
        rgb=rng.integers(0, 65535, (n, 3)).astype(np.uint16) if rgb else None,
        return_number=np.ones(n, np.uint8), number_of_returns=np.ones(n, np.uint8),
        classification=rng.choice([2, 3, 5, 6], n).astype(np.uint8), crs=crs)


@pytest.mark.parametrize("fmt", list(range(0, 11)))
@pytest.mark.parametrize("suffix", [".las", ".laz"])
def test_every_point_format_round_trips(tmp_path, fmt, suffix):
    c = _cloud(300, seed=fmt)
    version = "1.4" if fmt >= 6 else ("1.3" if fmt >= 4 else "1.2")
    las = laspy.LasData(laspy.LasHeader(point_format=fmt, version=version))
    las.header.scales = [0.001] * 3
    las.header.offsets = [700000, 6600000, 0]
    las.x, las.y, las.z = c.x, c.y, c.z
    las.intensity = c.intensity
    las.classification = c.classification
    # return numbers share a byte with each other and with flags (and, before format 6, classes with flags):
    # random values everywhere so that any wrong bit mask shows
    rng = np.random.default_rng(fmt)
    top = 7 if fmt < 6 else 15
    n_ret = rng.integers(1, top + 1, len(c.x)).astype(np.uint8)
    las.number_of_returns = n_ret
    las.return_number = (rng.integers(0, 2**16, len(c.x)) % n_ret + 1).astype(np.uint8)
    las.scan_direction_flag = rng.integers(0, 2, len(c.x)).astype(bool)
    las.edge_of_flight_line = rng.integers(0, 2, len(c.x)).astype(bool)
    las.synthetic = rng.integers(0, 2, len(c.x)).astype(bool)
    las.withheld = rng.integers(0, 2, len(c.x)).astype(bool)
    has_rgb = "red" in las.point_format.dimension_names
    if has_rgb:
        las.red, las.green, las.blue = c.rgb.T
    p = tmp_path / f"f{fmt}{suffix}"
    las.write(str(p))
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        got = read_points(p)
    assert any("no CRS" in str(x.message) for x in w)
    assert np.allclose(got.x, c.x) and np.allclose(got.y, c.y) and np.allclose(got.z, c.z)
    assert np.array_equal(got.intensity, c.intensity)
    assert np.array_equal(got.classification, c.classification)
    assert np.array_equal(got.number_of_returns, n_ret)
    assert np.array_equal(got.return_number, np.asarray(las.return_number))
    assert (got.return_number >= 1).all() and (got.return_number <= n_ret).all()
    assert (got.rgb is not None) == has_rgb
    if has_rgb:
        assert np.array_equal(got.rgb, c.rgb)
    # applying a model skips the classes (and, for LAS 1.4 LAZ, their decoding): everything else is the same
    lean = read_points(p, classification=False, warn_missing_crs=False, chunk_size=128)
    assert lean.classification is None
    assert np.array_equal(lean.x, got.x) and np.array_equal(lean.z, got.z)
    assert np.array_equal(lean.intensity, got.intensity)
    assert np.array_equal(lean.return_number, got.return_number)
    assert np.array_equal(lean.number_of_returns, got.number_of_returns)
    assert (lean.rgb is None) == (got.rgb is None)


def test_crs_from_header_and_override(tmp_path):
    p = write_las(tmp_path / "a.laz", _cloud())
    info = read_info(p)
    assert info.count == 1000 and "Lambert-93" in info.crs
    with pytest.warns(UserWarning, match="--crs EPSG:32631 replaces the header's CRS EPSG:2154"):
        got = read_points(p, crs="EPSG:32631")
    assert "UTM zone 31N" in got.crs
    with pytest.raises(CRSError, match="are not degrees"):
        read_points(p, crs="EPSG:4326")
    with pytest.raises(CRSError, match="invalid CRS"):
        read_points(p, crs="EPSG:99999999")


def test_bbox_and_chunked_reading(tmp_path):
    c = _cloud(5000)
    p = write_las(tmp_path / "a.las", c)
    bbox = (700010.0, 6600010.0, 700030.0, 6600040.0)
    got = read_points(p, bbox=bbox, chunk_size=777)
    keep = (c.x >= bbox[0]) & (c.x < bbox[2]) & (c.y >= bbox[1]) & (c.y < bbox[3])
    assert len(got) == keep.sum()
    assert np.allclose(np.sort(got.x), np.sort(c.x[keep]))
    chunks = list(iter_points(p, chunk_size=1000))
    assert len(chunks) == 5 and sum(len(k) for k in chunks) == 5000


def test_all_zero_colour_is_dropped(tmp_path):
    c = _cloud()
    c.rgb[:] = 0
    got = read_points(write_las(tmp_path / "a.las", c))
    assert got.rgb is None


def test_bad_files_give_clear_errors(tmp_path):
    with pytest.raises(MissingPathError, match="not found"):
        read_points(tmp_path / "missing.laz")
    empty = tmp_path / "empty.las"
    empty.write_bytes(b"")
    with pytest.raises(PointCloudError, match="empty file"):
        read_points(empty)
    junk = tmp_path / "junk.laz"
    junk.write_bytes(b"this is not a point cloud" * 20)
    with pytest.raises(PointCloudError, match="cannot read"):
        read_points(junk)
    good = write_las(tmp_path / "good.laz", _cloud(20000))
    truncated = tmp_path / "truncated.laz"
    truncated.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(PointCloudError, match="cannot read"):
        read_points(truncated)
    zero = write_las(tmp_path / "zero.las", _cloud(0) if False else PointCloud(
        x=np.zeros(0), y=np.zeros(0), z=np.zeros(0), crs="EPSG:2154"))
    with pytest.raises(PointCloudError, match="holds no points"):
        read_points(zero)


def test_streaming_binning_keeps_every_point_whatever_the_chunks(tmp_path):
    from aerialmap.binning import accumulate_cells
    from aerialmap.grid import Grid
    from aerialmap.io.pointcloud import iter_points

    c = _cloud(7000, seed=5)
    p = write_las(tmp_path / "a.laz", c)
    info = read_info(p)
    header_grid = Grid.from_bounds(*info.bounds, 0.5, info.crs)
    s1 = accumulate_cells(iter_points(p, chunk_size=999), header_grid)
    s2 = accumulate_cells(iter_points(p, chunk_size=10**6), header_grid)
    assert s1.count.sum() == 7000 == read_info(p).count
    assert np.array_equal(s1.count, s2.count) and np.allclose(s1.zmean, s2.zmean, equal_nan=True)
    g = Grid.from_points(c.x, c.y, 0.5)
    full = accumulate_cells([c], g)
    assert full.count.sum() == 7000
    i = np.argmax(full.count)
    r, col = np.unravel_index(i, g.shape)
    inside = g.flat_index(c.x, c.y) == i
    assert full.zmax[r, col] == c.z[inside].max() and full.zmin[r, col] == c.z[inside].min()


@pytest.mark.parametrize("text, broken", [("", False), ("''", False), ("\0\0", False), ("not a WKT", True)])
def test_empty_wkt_record_is_no_crs_and_a_broken_one_warns(tmp_path, text, broken):
    p = write_las(tmp_path / "a.las", _cloud(50, crs=None))
    las = laspy.read(p)
    vlr = laspy.vlrs.known.WktCoordinateSystemVlr(text)
    las.header.vlrs.append(vlr)
    las.header.global_encoding.wkt = True
    las.write(tmp_path / "b.las")
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        assert read_info(tmp_path / "b.las").crs is None
    unreadable = [w for w in seen if "unreadable CRS record" in str(w.message)]
    assert len(unreadable) == (1 if broken else 0)
