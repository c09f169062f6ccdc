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
    from _reference_kernels import accumulate_cells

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


def _header_bytes(p, fmt, offset, *values, out=None):
    import struct

    b = bytearray(p.read_bytes())
    struct.pack_into(fmt, b, offset, *values)
    out.write_bytes(bytes(b))
    return out


def test_truncated_and_over_counted_files_are_errors_not_silent_partial_reads(tmp_path):
    good = write_las(tmp_path / "good.las", _cloud(2000))
    h = laspy.read(good).header
    cut = tmp_path / "cut.las"  # cut at a record boundary: every record left is whole
    cut.write_bytes(good.read_bytes()[: h.offset_to_point_data + h.point_format.size * 700])
    for fn in (read_points, read_info, lambda p: list(iter_points(p, chunk_size=300))):
        with pytest.raises(PointCloudError, match="header counts 2,000 points but the file holds only 700"):
            fn(cut)
    over = _header_bytes(good, "<I", 107, 6000, out=tmp_path / "over.las")  # count 3x the records
    with pytest.raises(PointCloudError, match="header counts 6,000 points but the file holds only 2,000"):
        read_points(over)
    # LAZ: the decoder runs out of chunks before the header's count
    laz = write_las(tmp_path / "good.laz", _cloud(2000))
    over_laz = _header_bytes(laz, "<I", 107, 6000, out=tmp_path / "over.laz")
    with pytest.raises(PointCloudError, match="truncated"):
        read_points(over_laz)
    with pytest.raises(PointCloudError, match="truncated"):
        list(iter_points(over_laz))
    assert len(read_points(good)) == 2000 and len(read_points(laz)) == 2000


def test_malformed_headers_are_refused_before_laspy_reads_them(tmp_path):
    good = write_las(tmp_path / "good.las", _cloud(200))
    # a garbage VLR count: laspy would read VLRs for minutes while its memory climbs
    vlrs = _header_bytes(good, "<I", 100, 0xFFFFFFF0, out=tmp_path / "vlrs.las")
    with pytest.raises(PointCloudError, match="4,294,967,280 VLRs but only"):
        read_info(vlrs)
    scale = _header_bytes(good, "<3d", 131, 1e300, 1e300, 0.001, out=tmp_path / "scale.las")
    with pytest.raises(PointCloudError, match="coordinate scale 1e\\+300"):
        read_points(scale)
    zero = _header_bytes(good, "<d", 131, 0.0, out=tmp_path / "zero.las")
    with pytest.raises(PointCloudError, match="coordinate scale 0.0"):
        read_points(zero)
    nan_bounds = _header_bytes(good, "<d", 179, float("nan"), out=tmp_path / "nan.las")
    with pytest.raises(PointCloudError, match="not on Earth"):
        read_info(nan_bounds)
    beyond = _header_bytes(good, "<I", 96, 10**9, out=tmp_path / "beyond.las")  # points past the end
    with pytest.raises(PointCloudError, match="do not fit the file"):
        read_info(beyond)


def test_a_garbage_laz_chunk_table_is_a_one_line_error_not_an_abort(tmp_path):
    """lazrs allocates the chunk table from its count before reading it: a garbage count (a file whose
    points were overwritten) aborted the process (SIGABRT, a 63 GB allocation). Checked in a child process
    for that reason, through the CLI as a user meets it; and the error is the same from every reader."""
    import struct
    import subprocess
    import sys

    laz = write_las(tmp_path / "good.laz", _cloud(3000))
    data = bytearray(laz.read_bytes())
    offset = laspy.read(laz).header.offset_to_point_data
    table = struct.unpack_from("<q", data, offset)[0]
    chunks = bytearray(data)
    struct.pack_into("<I", chunks, table + 4, 0xFFFFFFF0)  # the chunk count
    (tmp_path / "chunks.laz").write_bytes(chunks)
    moved = bytearray(data)
    struct.pack_into("<q", moved, offset, len(data) * 7)  # the table's place past the end: lazrs raises
    (tmp_path / "moved.laz").write_bytes(moved)
    for name, want in (("chunks.laz", "chunk table lists 4,294,967,280 chunks"),
                       ("moved.laz", "the file is truncated, corrupt or not LAS/LAZ")):
        r = subprocess.run([sys.executable, "-c", "import sys; from aerialmap.cli import main; "
                            "sys.exit(main(sys.argv[1:]))", "classify", str(tmp_path / name), "--model", "lidarhd",
                            "--out", str(tmp_path / f"out_{name}")],
                           capture_output=True, text=True, timeout=120)
        assert r.returncode == 2, (r.returncode, r.stderr[-400:])
        last = r.stderr.strip().splitlines()[-1]  # after the progress line
        assert last.startswith("error: ") and want in last and "Traceback" not in r.stderr
        assert not (tmp_path / f"out_{name}" / "classes.tif").exists()
        for fn in (read_points, lambda p: list(iter_points(p))):
            with pytest.raises(PointCloudError, match=want):
                fn(tmp_path / name)
    with pytest.raises(PointCloudError, match="4,294,967,280 chunks"):  # indexing refuses it (a bad tile)
        read_info(tmp_path / "chunks.laz")
    assert read_info(tmp_path / "moved.laz").count == 3000  # the header alone is whole: read when decoded
    assert len(read_points(laz)) == 3000


def _raw_las(path, x, y, z, crs, scale=0.01):
    from pyproj import CRS

    h = laspy.LasHeader(point_format=3, version="1.2")
    h.scales = np.array([scale] * 3)
    h.offsets = np.array([np.floor(x.min()), np.floor(y.min()), 0.0])
    if crs:
        h.add_crs(CRS.from_user_input(crs))
    las = laspy.LasData(h)
    las.x, las.y, las.z = x, y, z
    las.classification = np.full(len(x), 2, np.uint8)
    las.write(path)
    return path


def test_geographic_crs_is_refused_in_one_line(tmp_path):
    rng = np.random.default_rng(1)
    p = _raw_las(tmp_path / "deg.las", 2.35 + rng.uniform(0, 1e-3, 50), 48.85 + rng.uniform(0, 1e-3, 50),
                 rng.uniform(30, 40, 50), "EPSG:4326", scale=1e-7)
    for fn in (read_points, read_info, lambda q: list(iter_points(q))):
        with pytest.raises(CRSError, match="EPSG:4326, a geographic CRS \\(degrees\\).*reproject"):
            fn(p)


@pytest.mark.parametrize("code, factor, metre_code", [("EPSG:2994", 0.3048, 2993),
                                                      ("EPSG:2927", 1200 / 3937, None)])
def test_feet_are_converted_to_metres_in_the_metre_twin_crs(tmp_path, code, factor, metre_code):
    from pyproj import CRS, Transformer

    rng = np.random.default_rng(2)
    x_ft, y_ft = 4_000_000 + rng.uniform(0, 100, 400), 800_000 + rng.uniform(0, 100, 400)
    z_ft = rng.uniform(300, 330, 400)
    p = _raw_las(tmp_path / "feet.las", x_ft, y_ft, z_ft, code)
    las = laspy.read(p)  # the coordinates as stored (feet, quantised to 0.01 ft)
    from aerialmap.io import pointcloud

    pointcloud._WARNED_CONVERSIONS.clear()
    with pytest.warns(UserWarning, match="converted"):
        got = read_points(p)
    assert np.allclose(got.x, np.asarray(las.x) * factor, rtol=0, atol=1e-6)
    assert np.allclose(got.y, np.asarray(las.y) * factor, rtol=0, atol=1e-6)
    assert np.allclose(got.z, np.asarray(las.z) * factor, rtol=0, atol=1e-6)
    metric = CRS.from_user_input(got.crs)
    assert metric.axis_info[0].unit_name == "metre"
    if metre_code:
        assert metric.to_epsg() == metre_code
    # the same places on Earth: the feet coordinates in the file's CRS, the metres in the returned one
    a = Transformer.from_crs(code, "EPSG:4326", always_xy=True).transform(np.asarray(las.x), np.asarray(las.y))
    b = Transformer.from_crs(metric, "EPSG:4326", always_xy=True).transform(got.x, got.y)
    assert np.allclose(a, b, rtol=0, atol=1e-9)
    info = read_info(p)
    assert info.bounds == pytest.approx((got.x.min(), got.y.min(), got.x.max(), got.y.max()), abs=1e-6)
    assert CRS.from_user_input(info.crs) == metric
    # a bounding box in metres selects the same points as the whole read
    xm = float(np.median(got.x))
    part = read_points(p, bbox=(xm, -1e12, 1e12, 1e12))
    assert len(part) == int((got.x >= xm).sum())


def test_classes_written_back_to_a_feet_tile_follow_its_metre_grid(tmp_path):
    from aerialmap.grid import Grid
    from aerialmap.io.lasout import write_classified_las

    rng = np.random.default_rng(3)
    x_ft, y_ft = 4_000_000 + rng.uniform(0, 60, 500), 800_000 + rng.uniform(0, 60, 500)
    p = _raw_las(tmp_path / "feet.las", x_ft, y_ft, rng.uniform(300, 310, 500), "EPSG:2994")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the conversion is told once per CRS and process
        cloud = read_points(p)
    g = Grid.from_points(cloud.x, cloud.y, 1.0, cloud.crs)
    classes = np.zeros(g.shape, dtype=np.int16)
    r, c = g.world_to_cell(cloud.x, cloud.y)
    classes[r[cloud.x > np.median(cloud.x)], c[cloud.x > np.median(cloud.x)]] = 1
    expect = np.where(classes[r, c] == 1, 6, 2)
    out = write_classified_las(p, tmp_path / "out.las", classes, g, [2, 6])
    assert out["points"] == 500
    assert np.array_equal(np.asarray(laspy.read(tmp_path / "out.las").classification), expect)


def test_read_info_with_a_feet_crs_given_matches_read_points(tmp_path):
    rng = np.random.default_rng(4)
    p = _raw_las(tmp_path / "nocrs.las", 4_000_000 + rng.uniform(0, 80, 300), 800_000 + rng.uniform(0, 80, 300),
                 rng.uniform(300, 310, 300), None)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        got = read_points(p, crs="EPSG:2994")
        info = read_info(p, crs="EPSG:2994")
    from pyproj import CRS

    assert info.crs == got.crs and CRS.from_user_input(info.crs).to_epsg() == 2993
    assert info.bounds == pytest.approx((got.x.min(), got.y.min(), got.x.max(), got.y.max()), abs=1e-6)
    assert read_info(p).crs is None and read_info(p).bounds[0] == pytest.approx(got.x.min() / 0.3048, abs=1e-4)
