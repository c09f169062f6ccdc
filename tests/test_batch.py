"""Batch building blocks: job config, tile index and lattice footprints, grids, mosaics, LAZ write-back."""

from __future__ import annotations

import json
from pathlib import Path

import laspy
import numpy as np
import pytest
import rasterio
from hypothesis import given, settings
from hypothesis import strategies as st

from aerialmap.batch.config import JobConfig, OutputSpec, RouteSpec, TrainSpec, find_tiles, load_job
from aerialmap.batch.execute import SCHEDULER_ENV, default_scheduler, resolve_scheduler
from aerialmap.batch.mosaic import build_vrt, mosaic
from aerialmap.batch.report import BatchError, RunReport, TileRecord
from aerialmap.batch.tiles import build_index, footprint_grid, infer_lattice, lattice_footprint
from aerialmap.config import PACKAGE_CONFIGS
from aerialmap.errors import ConfigError
from aerialmap.grid import Grid
from aerialmap.io.lasout import write_classified_las
from aerialmap.io.pointcloud import PointCloud, read_points, write_las
from aerialmap.io.raster import read_class_raster, write_class_raster
from aerialmap.pipeline import PipelineConfig

CRS = "EPSG:32611"


# ---------------------------------------------------------------------------------------------- config
def test_example_yaml_equals_python_form():
    path = PACKAGE_CONFIGS / "batch" / "example.yaml"
    cfg = load_job(path)
    base = path.parent
    expected = JobConfig(
        tiles=str(base / "tiles/*.laz"),
        pipeline=PipelineConfig.model_validate({"classes": "asprs", "features": {"cell_size": 0.3},
                                                "model": {"preset": "default", "context_iterations": 2}}),
        train=TrainSpec(truth="asprs", tiles=["*_627755_*"]),
        vehicle="ugv",
        output=OutputSpec(dir=base / "out"),
        routes=[RouteSpec(name="north_south", waypoints=[(770520.0, 6277590.0), (770630.0, 6277510.0)],
                          margin_m=50)],
    )
    assert cfg == expected


def test_auto_scheduler_runs_in_process_on_two_cores_or_fewer(tmp_path, monkeypatch):
    monkeypatch.delenv(SCHEDULER_ENV, raising=False)
    p = tmp_path / "job.yaml"
    p.write_text("tiles: x\ntrain: {truth: asprs}\noutput: {dir: out}\n")
    cfg = load_job(p)
    assert cfg.run.scheduler == "auto" and default_scheduler(cfg.run.scheduler) == "auto"
    assert default_scheduler() == "auto"
    assert [resolve_scheduler("auto", None, cores=c) for c in (1, 2, 3, 8)] == ["sync", "sync", "local", "local"]
    assert resolve_scheduler("auto", 2, cores=2) == "local"  # workers asked for: a LocalCluster
    for s in ("sync", "local", "tcp://127.0.0.1:8786"):
        assert resolve_scheduler(s, None, cores=2) == s
    monkeypatch.setenv(SCHEDULER_ENV, "tcp://10.0.0.1:8786")
    assert default_scheduler("auto") == "tcp://10.0.0.1:8786"


def test_vehicle_null_means_no_cost_and_no_routes(tmp_path):
    p = tmp_path / "job.yaml"
    p.write_text("tiles: x\ntrain: {truth: asprs}\nvehicle: null\noutput: {dir: out}\n")
    assert load_job(p).vehicle is None
    p.write_text("tiles: x\ntrain: {truth: asprs}\nvehicle: null\noutput: {dir: out}\n"
                 "routes:\n  - {name: a, waypoints: [[0, 0], [1, 1]]}\n")
    with pytest.raises(ConfigError, match="give a vehicle") as err:
        load_job(p)
    assert "\n" not in str(err.value)


def test_config_errors_name_the_key(tmp_path):
    p = tmp_path / "job.yaml"
    p.write_text("tiles: x\ntrain: {truth: asprs}\noutput: {dir: out, colour: true}\n")
    with pytest.raises(ConfigError, match="output.colour"):
        load_job(p)
    p.write_text("tiles: x\ntrain: {}\noutput: {dir: out}\n")
    with pytest.raises(ConfigError, match="model"):
        load_job(p)
    p.write_text("tiles: x\ntrain: {truth: asprs}\noutput: {dir: out}\nroutes:\n"
                 "  - {name: a, waypoints: [[0, 0], [1, 1]]}\n  - {name: a, waypoints: [[0, 0], [1, 1]]}\n")
    with pytest.raises(ConfigError, match="unique"):
        load_job(p)
    # an already-classified survey: no model; with a model too it is a one-line error
    p.write_text("tiles: x\ntrain: {classes_from_file: true}\noutput: {dir: out}\n")
    assert load_job(p).train.classes_from_file
    p.write_text("tiles: x\ntrain: {classes_from_file: true, model: m.pt}\noutput: {dir: out}\n")
    with pytest.raises(ConfigError, match="classes_from_file") as err:
        load_job(p)
    assert "\n" not in str(err.value)


def test_find_tiles_folder_glob_and_list(tmp_path):
    for n in ("a.laz", "b.las", "c.txt"):
        (tmp_path / n).write_bytes(b"x")
    assert [p.name for p in find_tiles(str(tmp_path))] == ["a.laz", "b.las"]
    assert [p.name for p in find_tiles(str(tmp_path / "*.laz"))] == ["a.laz"]
    listed = find_tiles([str(tmp_path / "b.las"), str(tmp_path / "a.laz")])
    assert [p.name for p in listed] == ["a.laz", "b.las"]
    with pytest.raises(ConfigError, match="does not exist"):
        find_tiles(str(tmp_path / "missing"))
    with pytest.raises(ConfigError, match="no .las/.laz"):
        find_tiles(str(tmp_path / "*.xyz"))


# ---------------------------------------------------------------------------------------------- lattice
def test_lattice_of_ign_like_headers():
    # six 50 m tiles; the first one's points stop 8 m short of its east edge
    b = [(770500.0, 6277500.0, 770541.68, 6277550.0), (770500.0, 6277550.0, 770550.0, 6277600.0),
         (770550.0, 6277500.0, 770600.0, 6277550.0), (770550.0, 6277550.0, 770600.0, 6277600.0),
         (770600.0, 6277500.0, 770650.0, 6277550.0), (770600.0, 6277550.0, 770650.0, 6277600.0)]
    lat = infer_lattice(b)
    assert lat == (50.0, 0.0, 0.0)
    assert lattice_footprint(b[0], lat) == (770500.0, 6277500.0, 770550.0, 6277550.0)


def test_lattice_with_offset_origin_and_irregular_tiles():
    # 60 m tiles from x = 500000 (not a multiple of 60): the south-west corner is the origin
    b = [(500000.0, 0.0, 500059.999, 39.999), (500060.0, 0.0, 500119.999, 39.999)]
    assert infer_lattice(b) == (60.0, 500000.0, 0.0)
    # overlapping tiles fit no lattice
    assert infer_lattice([(0.0, 0.0, 70.0, 50.0), (40.0, 0.0, 110.0, 50.0)]) is None


@settings(max_examples=40, deadline=None)
@given(size=st.sampled_from([50.0, 100.0, 500.0]), n=st.integers(1, 4), m=st.integers(1, 3),
       shrink=st.lists(st.floats(0.0, 0.4), min_size=48, max_size=48), ox=st.integers(-5, 5))
def test_inferred_footprints_partition_and_contain_headers(size, n, m, shrink, ox):
    bounds = []
    for j in range(m):
        for i in range(n):
            k = 4 * (j * n + i)
            x0, y0 = (ox + i) * size, j * size
            bounds.append((x0 + shrink[k] * size, y0 + shrink[k + 1] * size,
                           x0 + size - shrink[k + 2] * size - 1e-3, y0 + size - shrink[k + 3] * size - 1e-3))
    lat = infer_lattice(bounds)
    assert lat is not None
    fps = [lattice_footprint(b, lat) for b in bounds]
    for b, f in zip(bounds, fps, strict=True):
        assert f[0] <= b[0] and f[1] <= b[1] and b[2] <= f[2] and b[3] <= f[3]
    for a in range(len(fps)):  # interiors disjoint
        for c in range(a + 1, len(fps)):
            fa, fc = fps[a], fps[c]
            overlap_x = min(fa[2], fc[2]) - max(fa[0], fc[0])
            overlap_y = min(fa[3], fc[3]) - max(fa[1], fc[1])
            assert overlap_x <= 1e-9 or overlap_y <= 1e-9


def test_footprint_grids_cover_the_survey_grid():
    from aerialmap.batch.tiles import Tile

    tiles = [Tile(f"t{i}", Path(f"t{i}.laz"), 1, (i * 50.0, 0.0, i * 50.0 + 49.9, 49.9),
                  (i * 50.0, 0.0, i * 50.0 + 50.0, 50.0), "x") for i in range(3)]
    survey = Grid.from_bounds(0.0, 0.0, 149.9, 49.9, 0.3)
    cover = np.zeros(survey.shape, dtype=int)
    for t in tiles:
        g = footprint_grid(t, survey)
        rs, cs = g.window_in(survey)
        cover[rs, cs] += 1
    assert (cover >= 1).all()
    # 50 m is not a multiple of 0.3 m: only the boundary column between tiles is shared
    assert set(np.nonzero((cover > 1).any(axis=0))[0]) == {int(50 / 0.3), int(100 / 0.3)}
    assert Grid(0, 0, 2, 2, 1.0).clip(Grid(10, 10, 2, 2, 1.0)).size == 0


# ---------------------------------------------------------------------------------------------- index
def _cloud(x0, y0, n=200, seed=0, crs=CRS):
    rng = np.random.default_rng(seed)
    return PointCloud(x=x0 + rng.uniform(0, 10, n), y=y0 + rng.uniform(0, 10, n), z=rng.uniform(0, 1, n),
                      intensity=rng.integers(0, 65535, n).astype(np.uint16),
                      classification=np.full(n, 2, dtype=np.uint8), crs=crs)


def test_index_reports_bad_tiles(tmp_path):
    from aerialmap.io.pointcloud import normalise_crs

    good = [write_las(tmp_path / f"g{i}.laz", _cloud(10.0 * i, 0.0, seed=i, crs=normalise_crs(CRS)))
            for i in range(3)]
    other = write_las(tmp_path / "other.laz", _cloud(30.0, 0.0, crs=normalise_crs("EPSG:2154")))
    empty = tmp_path / "empty.laz"
    empty.write_bytes(b"")
    corrupt = tmp_path / "corrupt.laz"
    corrupt.write_bytes(b"LASF" + bytes(range(200)))
    index = build_index(good + [other, empty, corrupt], footprint="header")
    assert [t.name for t in index.tiles] == ["g0", "g1", "g2"]
    bad = {b.name: b.error for b in index.bad}
    assert set(bad) == {"other", "empty", "corrupt"}
    assert "EPSG:2154" in bad["other"] and "EPSG:32611" in bad["other"]
    assert "empty" in bad["empty"] and "corrupt" in bad["corrupt"]
    assert index.touching((12.0, 2.0, 13.0, 3.0))[0].name == "g1"
    # a CRS given in the config overrides every header: the other-CRS tile is used
    assert len(build_index(good + [other], crs=CRS, footprint="header").tiles) == 4


# ---------------------------------------------------------------------------------------------- mosaic
def test_vrt_and_cog_mosaic_place_tiles_and_keep_style(tmp_path):
    a = Grid(0, 9, 10, 6, 1.0, rasterio.crs.CRS.from_epsg(32611).to_wkt())
    b = Grid(5, 9, 10, 5, 1.0, a.crs)  # overlaps a's last column
    ca = np.tile(np.array([0, 0, 1, 1, 2, -1]), (10, 1))
    cb = np.tile(np.array([3, 1, 1, 1, 1]), (10, 1))
    cb[0, 0] = -1  # nodata in b over a's cell: a's value stays
    names, colors = ["road", "grass", "tree", "building"], ["#808080", "#00ff00", "#006400", "#ff0000"]
    pa = write_class_raster(tmp_path / "a" / "classes.tif", ca, a, names, colors, tags={"tile": "a"})
    pb = write_class_raster(tmp_path / "b" / "classes.tif", cb, b, names, colors, tags={"tile": "b"})
    vrt, tif = mosaic([pa, pb], tmp_path, "classes")
    expected = np.full((10, 10), -1)
    expected[:, :6] = ca
    expected[:, 5:] = np.where(cb >= 0, cb, expected[:, 5:])
    for path in (vrt, tif):
        cls, grid, got_names, meta = read_class_raster(path)
        assert grid == a.union(b) and got_names == names
        np.testing.assert_array_equal(cls, expected)
        assert meta["colormap"][3][:3] == (255, 0, 0)
        assert "tile" not in meta["tags"]
    with rasterio.open(tif) as src:
        assert src.driver == "GTiff" and src.profile.get("tiled")
    with pytest.raises(Exception, match="no tile rasters"):
        build_vrt([], tmp_path / "x.vrt")


# ---------------------------------------------------------------------------------------------- LAZ out
def test_write_classified_las_sets_classes_and_keeps_other_fields(tmp_path):
    from aerialmap.io.pointcloud import normalise_crs

    cloud = _cloud(0.0, 0.0, n=3000, crs=normalise_crs(CRS))
    cloud.classification[:10] = 7  # noise: kept
    cloud.rgb = np.random.default_rng(1).integers(0, 65535, (3000, 3)).astype(np.uint16)
    src = write_las(tmp_path / "in.laz", cloud, point_format=7)
    grid = Grid.from_bounds(0.0, 0.0, 9.999, 9.999, 1.0, cloud.crs)
    classes = (np.arange(grid.size).reshape(grid.shape) % 5 - 1).astype(np.int16)  # -1 .. 3
    codes = [11, 3, 5, 6]
    res = write_classified_las(src, tmp_path / "out.laz", classes, grid, codes, chunk_size=700)
    assert res["points"] == 3000
    a, b = laspy.read(src), laspy.read(tmp_path / "out.laz")
    for dim in ("X", "Y", "Z", "intensity", "red", "green", "blue", "return_number", "gps_time"):
        np.testing.assert_array_equal(np.asarray(a[dim]), np.asarray(b[dim]))
    r, c = grid.world_to_cell(np.asarray(a.x), np.asarray(a.y))
    cell = classes[r, c]
    want = np.where(cell >= 0, np.array(codes)[np.maximum(cell, 0)], 1)
    want[:10] = 7
    np.testing.assert_array_equal(np.asarray(b.classification), want)
    assert read_points(tmp_path / "out.laz").crs == read_points(src).crs


# ---------------------------------------------------------------------------------------------- report
def test_report_summary_and_failure(tmp_path):
    rep = RunReport(tiles=[TileRecord("a", "a.laz", "ok", points=100), TileRecord("b", "b.laz", "skipped"),
                           TileRecord("c", "c.laz", "error", error="PointCloudError: truncated")],
                    seconds=2.0)
    assert rep.counts() == {"ok": 1, "skipped": 1, "error": 1, "bad": 0}
    assert "1 failed" in rep.summary() and "failed: c" in rep.summary()
    rep.write(tmp_path / "report.json")
    d = json.loads((tmp_path / "report.json").read_text())
    assert d["tiles"][2]["error"] == "PointCloudError: truncated" and d["ok"] is False
    with pytest.raises(BatchError, match="1 of 3 tiles failed"):
        rep.raise_for_failures(tmp_path / "report.json")


def test_failure_line_uses_the_summary_words_and_keeps_the_fix(tmp_path):
    long_path = "/data/" + "/".join(f"survey_{i:02d}" for i in range(14)) + "/LHD_FXX_0770_6277.copc.laz"
    fix = "reproject it to EPSG:2154, or set 'crs: EPSG:2154' in the job config if its header is wrong"
    message = f"{long_path} has CRS 'EPSG:32631', the survey has 'EPSG:2154'; {fix}"
    assert len(message) > 240
    tiles = [TileRecord(f"t{i}", f"t{i}.laz", "ok") for i in range(6)]
    rep = RunReport(tiles=tiles + [TileRecord("far", long_path, "bad", error=message)], seconds=1.0)
    assert "0 failed, 1 bad" in rep.summary() and rep.summary().endswith("; bad: far")
    with pytest.raises(BatchError) as err:
        rep.raise_for_failures(tmp_path / "report.json")
    line = str(err.value)
    assert line.startswith("1 of 7 tiles bad (first: far: /data/survey_00/")
    assert "failed" not in line.split("(first")[0]
    assert f"; {fix}); see" in line  # the fix of the tile's error is whole
    cut = line[line.index("far: ") + 5:line.index(f"; {fix}")]
    assert "..." in cut and cut.endswith("has CRS 'EPSG:32631', the survey has 'EPSG:2154'")
    # the piece left out of the path is cut at slashes, never inside a folder name
    before, after = cut.split("...")
    assert before.endswith("/") and after.startswith("/") and len(line.splitlines()) == 1
    assert line.endswith("fix or remove those tiles and run again (finished tiles are kept)")
    # failed and bad tiles together: "2 of 9 tiles failed and 1 bad", as the counts say
    rep.tiles += [TileRecord("x", "x.laz", "error", error="InputError: x"),
                  TileRecord("y", "y.laz", "error", error="InputError: y")]
    assert "2 failed, 1 bad" in rep.summary() and "; failed: x, y; bad: far" in rep.summary()
    with pytest.raises(BatchError, match=r"^2 of 9 tiles failed and 1 bad \(first: far: "):
        rep.raise_for_failures(tmp_path / "report.json")


def test_shorten_cuts_between_words_with_an_ellipsis():
    from aerialmap.batch.report import shorten

    assert shorten("short; fix it\nTraceback ...") == "short; fix it"
    words = " ".join(f"word{i}" for i in range(80))
    got = shorten(words, 120)
    assert len(got) <= 120 and "..." in got
    kept = got.replace("...", " ").split()
    assert set(kept) <= set(words.split())  # every piece left is a whole word
    fix = "do this " * 20  # a fix longer than half the limit is cut too (in the middle, marked)
    got = shorten(f"{words}; {fix.strip()}", 120)
    assert len(got) <= 120 and "..." in got and got.endswith("do this")


def test_route_failure_says_to_fix_the_route_not_the_tiles(tmp_path):
    rep = RunReport(tiles=[TileRecord("a", "a.laz", "ok")], seconds=1.0,
                    errors=["route r1: waypoint 2 (1.000, 2.000) lies in cell (3, 4) that is impassable; move it "
                            "onto passable ground"],
                    routes=[{"name": "r1", "status": "error", "error": "..."}])
    with pytest.raises(BatchError) as err:
        rep.raise_for_failures(tmp_path / "report.json")
    line = str(err.value)
    assert line.startswith("route r1: waypoint 2") and "tiles failed" not in line
    assert line.endswith("fix those routes in the job config and run again (finished tiles are kept)")
    assert "remove those tiles" not in line


def test_other_crs_advice_depends_on_the_entry_point(tmp_path):
    from aerialmap.batch.tiles import CRS_FIX_CLI
    from aerialmap.io.pointcloud import normalise_crs

    good = [write_las(tmp_path / f"g{i}.laz", _cloud(10.0 * i, 0.0, seed=i, crs=normalise_crs(CRS)))
            for i in range(2)]
    other = write_las(tmp_path / "other.laz", _cloud(20.0, 0.0, crs=normalise_crs("EPSG:2154")))
    job = build_index(good + [other], footprint="header").bad[0].error
    cli = build_index(good + [other], footprint="header", crs_fix=CRS_FIX_CLI).bad[0].error
    assert job.endswith("reproject it to EPSG:32611, or set 'crs: EPSG:32611' in the job config if its header "
                        "is wrong")
    assert cli.endswith("reproject it to EPSG:32611, or pass --crs EPSG:32611 if its header is wrong")
    assert "job config" not in cli
    no_crs = write_las(tmp_path / "none.laz", _cloud(30.0, 0.0, crs=None))
    bad = build_index(good + [no_crs], footprint="header", crs_fix=CRS_FIX_CLI).bad[0].error
    assert "has no CRS, the survey has 'EPSG:32611'; pass --crs EPSG:32611 if its points" in bad
