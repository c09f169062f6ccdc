"""Batch jobs on synthetic tiles: seamless mosaics, resume, bad tiles, LAZ write-back, routes, CLI."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import laspy
import numpy as np
import pytest
import rasterio
from test_batch_common import (
    job_yaml,
    merged_cloud,
    partial_files,
    survey_with_model,
    tile_against_merged,
    tree_bytes,
)

from aerialmap.batch.config import load_job
from aerialmap.batch.mosaic import PER_TILE_TAGS
from aerialmap.batch.runner import make_tasks, run_job
from aerialmap.batch.tiles import build_index, footprint_grid, read_halo, work_grid
from aerialmap.cli import main
from aerialmap.cost import cost_from_classes, load_vehicle
from aerialmap.io.pointcloud import normalise_crs, write_las
from aerialmap.io.raster import read_class_raster, read_cost_raster, read_raster
from aerialmap.pipeline import classify_cloud, grid_for, load_model, model_halo_m


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    d = tmp_path_factory.mktemp("batch")
    return (d, *survey_with_model(d))


@pytest.fixture(scope="module")
def merged(data):
    """The whole-survey run: classes, probabilities and features of the merged cloud."""
    d, paths, model_path, vehicle = data
    cloud = merged_cloud(paths)
    model = load_model(model_path)
    grid = grid_for(cloud, model.feature_config.cell_size)
    classes, probs, cube = classify_cloud(cloud, model, grid=grid)
    return cloud, model, grid, classes, probs, cube


@pytest.fixture(scope="module")
def reference_run(data):
    d, paths, model, vehicle = data
    cfg = job_yaml(d / "job.yaml", tiles=d / "tiles", out=d / "out", model=model, vehicle=vehicle,
                   extra={"output": {"dtm": True, "write_las": True}})
    report = run_job(load_job(cfg))
    return cfg, report


def test_mosaic_equals_whole_survey_run(data, merged, reference_run):
    d, paths, model_path, vehicle = data
    cloud, model, grid, classes, probs, cube = merged
    cfg, report = reference_run
    assert report.ok, report.summary()
    assert [t.status for t in report.tiles] == ["ok"] * 4
    got, mgrid, names, _ = read_class_raster(d / "out" / "classes.tif")
    assert mgrid.with_crs(None) == grid.with_crs(None) and names == model.class_names
    assert (got == classes).mean() >= 0.999
    np.testing.assert_array_equal(got, classes)
    # cost with a 0.6 m inflation radius, expected cost and the geometry layer: the cost pad makes it
    # seamless too
    from aerialmap.features.terrain import terrain_from_points

    layer = terrain_from_points(cloud.x, cloud.y, cloud.z, cube.dtm, grid, return_number=cloud.return_number,
                                number_of_returns=cloud.number_of_returns)
    want = cost_from_classes(classes, model.class_names, load_vehicle(vehicle), cell_size=grid.cell_size,
                             probabilities=probs, dtm=cube.dtm, geometry=layer)
    cost, cgrid, _ = read_cost_raster(d / "out" / "cost.tif")
    assert cgrid.with_crs(None) == grid.with_crs(None)
    # impassable cells exactly; expected costs within the float rounding of the strip-wise probabilities
    np.testing.assert_array_equal(np.isinf(cost), np.isinf(want))
    np.testing.assert_allclose(cost, want.astype(np.float32), rtol=1e-5, atol=0)
    dtm, dgrid, _ = read_raster(d / "out" / "dtm.tif")
    np.testing.assert_allclose(dtm, cube.dtm.astype(np.float32), atol=1e-4)
    assert not partial_files(d / "out")


def test_tile_features_equal_whole_survey_features(data, merged):
    d, paths, model_path, vehicle = data
    cloud, model, grid, classes, probs, cube = merged
    index = build_index(paths)
    survey = index.survey_grid(model.feature_config.cell_size)
    assert survey == grid
    pad = int(np.ceil(model_halo_m(model) / grid.cell_size))
    for t in index.tiles:
        tg = footprint_grid(t, survey)
        wg = work_grid(tg, survey, pad)
        assert wg.size < survey.size or t.name in ("tile_0", "tile_3")  # interior tiles: halo < survey
        pts, used, problems = read_halo(index, wg.bounds)
        assert not problems and t.name in used
        c, rs, cs = tile_against_merged(pts, tg, wg, model, cube, grid)
        np.testing.assert_array_equal(c, classes[rs, cs])


def test_write_las_sets_classes_from_cells(data, merged, reference_run):
    d, paths, model_path, vehicle = data
    cloud, model, grid, classes, probs, cube = merged
    from aerialmap.classes import load_class_list

    cl = load_class_list("default")
    codes = np.array([cl.asprs_code(cl.names.index(n)) for n in model.class_names] + [1])
    for p in paths:
        src, out = laspy.read(p), laspy.read(d / "out" / "las" / f"{p.stem}.laz")
        np.testing.assert_array_equal(np.asarray(src.X), np.asarray(out.X))
        np.testing.assert_array_equal(np.asarray(src.red), np.asarray(out.red))
        r, c = grid.world_to_cell(np.asarray(src.x), np.asarray(src.y))
        want = codes[classes[r, c]]
        orig = np.asarray(src.classification)
        want = np.where(np.isin(orig, [7, 18]), orig, want)
        np.testing.assert_array_equal(np.asarray(out.classification), want)


def test_rerun_skips_touched_tile_recomputes_it_and_its_neighbours(data, reference_run):
    d, paths, model, vehicle = data
    cfg, _ = reference_run
    before = tree_bytes(d / "out")
    again = run_job(load_job(cfg))
    assert [t.status for t in again.tiles] == ["skipped"] * 4
    assert tree_bytes(d / "out") == before
    st = paths[3].stat()
    os.utime(paths[3], ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    third = run_job(load_job(cfg))
    status = {t.name: t.status for t in third.tiles}
    # recomputed: tile_3 and the tiles whose halo reaches it; tile_0 is too far away
    tasks = make_tasks(build_index(paths), model, d / "out", tile_dir=lambda n: d / "out" / "tiles" / n,
                       vehicle=load_vehicle(vehicle))
    reach = {t.tile.name for t in tasks if "tile_3" in {n.name for n in t.neighbours}}
    assert "tile_2" in reach and "tile_0" not in reach
    assert status == {n: "ok" if n in reach else "skipped" for n in status}
    assert tree_bytes(d / "out") == before  # same points: same outputs
    forced = run_job(load_job(cfg), force=True)
    assert [t.status for t in forced.tiles] == ["ok"] * 4


def test_a_job_without_vehicle_writes_the_products_of_classify_and_no_cost(data, reference_run, tmp_path):
    d, paths, model, vehicle = data
    cfg = job_yaml(tmp_path / "job.yaml", tiles=d / "tiles", out=tmp_path / "out", model=model, vehicle=None,
                   extra={"output": {"dtm": True}})
    report = run_job(load_job(cfg))
    assert report.ok and report.scheduler in ("sync", "local")
    out, ref = tmp_path / "out", Path(reference_run[1].outputs["classes_mosaic"]).parent
    assert not list(out.rglob("cost.*")) and "cost_mosaic" not in report.outputs
    for kind in ("classes", "dtm"):  # the same cells as the job with cost rasters (a smaller halo)
        a, b = read_raster(out / f"{kind}.tif"), read_raster(ref / f"{kind}.tif")
        np.testing.assert_array_equal(a[0], b[0])


def test_geometry_mosaic_is_a_vrt_over_the_tiles_that_costmap_takes(data, merged, reference_run, tmp_path):
    """The geometry mosaic is the VRT alone (no GeoTIFF copy of 17 float bands): it reads as the merged
    run's geometry layer, and ``costmap`` on the class mosaic takes it as its geometry sibling, giving the
    run's cost mosaic; a copy left by an older format is removed when the mosaics are rebuilt."""
    from aerialmap.features.terrain import terrain_from_points
    from aerialmap.io.raster import read_geometry_raster
    from aerialmap.jobs.classify import read_geometry
    from aerialmap.jobs.costmap import sibling_inputs

    d, paths, model_path, vehicle = data
    cloud, model, grid, classes, probs, cube = merged
    cfg, report = reference_run
    out = d / "out"
    assert (out / "geometry.vrt").is_file() and not (out / "geometry.tif").exists()
    assert report.outputs["geometry_vrt"] == str(out / "geometry.vrt") and "geometry_mosaic" not in report.outputs
    bands, ggrid, names, _edges, tags = read_geometry_raster(out / "geometry.vrt")
    layer = terrain_from_points(cloud.x, cloud.y, cloud.z, cube.dtm, grid, return_number=cloud.return_number,
                                number_of_returns=cloud.number_of_returns)
    assert ggrid.with_crs(None) == grid.with_crs(None) and names == list(layer.names)
    np.testing.assert_allclose(bands, layer.bands, rtol=0, atol=1e-4)
    assert sibling_inputs(out / "classes.tif")["geometry"] == out / "geometry.vrt"
    assert main(["costmap", str(out / "classes.tif"), "--vehicle", str(vehicle), "--out",
                 str(tmp_path / "cost.tif"), "--no-preview"]) == 0
    assert main(["costmap", str(out / "classes.tif"), "--vehicle", str(vehicle), "--out",
                 str(tmp_path / "flat.tif"), "--no-preview", "--no-geometry"]) == 0
    got, flat = read_cost_raster(tmp_path / "cost.tif")[0], read_cost_raster(tmp_path / "flat.tif")[0]
    mosaic_classes, _, cnames, _ = read_class_raster(out / "classes.tif")
    dtm = read_raster(out / "dtm.tif")[0]
    want = cost_from_classes(mosaic_classes, cnames, load_vehicle(vehicle),
                             cell_size=grid.cell_size, dtm=dtm, geometry=read_geometry(out / "geometry.vrt"))
    np.testing.assert_array_equal(np.isinf(got), np.isinf(want))
    np.testing.assert_allclose(got[np.isfinite(got)], want[np.isfinite(want)], rtol=1e-6)
    assert (np.isinf(got) != np.isinf(flat)).any()  # the geometry layer was used: it blocks more cells
    # an output folder of the format before: its geometry.tif goes when the mosaics are made again
    copy = tmp_path / "older"
    shutil.copytree(out, copy)
    (copy / "geometry.tif").write_bytes(b"stale")
    side = json.loads((copy / ".mosaic.json").read_text())
    (copy / ".mosaic.json").write_text(json.dumps({k: {**v, "format": v["format"] - 1} for k, v in side.items()}))
    again = job_yaml(tmp_path / "job.yaml", tiles=d / "tiles", out=copy, model=model_path, vehicle=vehicle,
                     extra={"output": {"dtm": True, "write_las": True}})
    rerun = run_job(load_job(again), scheduler="sync")
    assert rerun.ok
    assert not (copy / "geometry.tif").exists() and (copy / "geometry.vrt").is_file()


def _tile_folder(tmp_path, paths) -> Path:
    """A folder of copies of ``paths``."""
    tiles = tmp_path / "tiles"
    tiles.mkdir()
    for p in paths:
        shutil.copy(p, tiles / p.name)
    return tiles


def test_bad_tiles_are_reported_and_the_batch_completes(data, tmp_path, capsys):
    d, paths, model, vehicle = data
    tiles = _tile_folder(tmp_path, paths[:2])
    (tiles / "empty.laz").write_bytes(b"")
    trunc = paths[2].read_bytes()
    (tiles / "truncated.laz").write_bytes(trunc[: len(trunc) // 2])  # header fine, points cut
    from aerialmap.io.pointcloud import read_points

    far = read_points(paths[3])
    far.crs = normalise_crs("EPSG:2154")
    write_las(tiles / "other_crs.laz", far)
    cfg = job_yaml(tmp_path / "job.yaml", tiles=tiles, out=tmp_path / "out", model=model, vehicle=vehicle)
    assert main(["run", str(cfg), "-q"]) == 2
    rep = json.loads((tmp_path / "out" / "report.json").read_text())
    status = {t["name"]: (t["status"], t["error"] or "") for t in rep["tiles"]}
    assert status["tile_0"][0] == "ok" and status["tile_1"][0] == "ok"
    assert status["empty"][0] == "bad" and "empty" in status["empty"][1]
    assert status["other_crs"][0] == "bad" and "EPSG:2154" in status["other_crs"][1]
    assert status["truncated"][0] == "error" and "truncated" in status["truncated"][1]
    assert rep["counts"] == {"ok": 2, "skipped": 0, "error": 1, "bad": 2}
    # tile_1's halo reaches the truncated tile: reported as a warning, not a failure
    t1 = next(t for t in rep["tiles"] if t["name"] == "tile_1")
    assert any("truncated" in w for w in t1["warnings"])
    assert (tmp_path / "out" / "classes.tif").is_file()
    captured = capsys.readouterr()
    assert "1 failed, 2 bad" in captured.out
    assert "; failed: truncated; bad: empty, other_crs" in captured.out
    # the counts' words: 1 failed (processed, then failed) and 2 bad (left out at indexing)
    assert captured.err.startswith("error: 1 of 5 tiles failed and 2 bad (first: truncated: ")
    assert captured.err.rstrip().endswith("fix or remove those tiles and run again (finished tiles are kept)")
    assert len(captured.err.strip().splitlines()) == 1
    assert "set 'crs: EPSG:32611' in the job config" in status["other_crs"][1]


def test_cli_run_trains_once_and_plans_a_route(data, tmp_path, capsys):
    d, paths, model, vehicle = data
    x0, y0 = 500003.0, 4100020.0
    cfg = job_yaml(tmp_path / "job.yaml", tiles=d / "tiles" / "*.laz", out=tmp_path / "out", vehicle=vehicle,
                   extra={"routes": [{"name": "across", "waypoints": [[x0, y0], [x0 + 110.0, y0 + 5.0]],
                                      "margin_m": 10.0}]})
    assert main(["run", str(cfg), "--scheduler", "sync", "-q"]) == 0
    out = capsys.readouterr().out
    assert "4 done" in out and "route across" in out
    route = json.loads((tmp_path / "out" / "routes" / "across.geojson").read_text())
    assert route["features"][0]["geometry"]["type"] == "LineString"
    assert json.loads((tmp_path / "out" / "model.json").read_text())["tiles"][0].endswith("tile_0.laz")
    assert main(["run", str(cfg), "--scheduler", "sync", "-q"]) == 0
    assert "4 skipped" in capsys.readouterr().out  # model up to date: not retrained, tiles kept


def test_classify_command_on_many_tiles(data, merged, tmp_path, monkeypatch, capsys):
    """The products of one tile's classify (classes, DTM, probabilities, PNG), per tile and as mosaics."""
    from aerialmap.io.preview import class_preview
    from aerialmap.io.raster import read_probability_raster
    from aerialmap.jobs.classify import classify_tool

    d, paths, model, vehicle = data
    monkeypatch.setenv("AERIALMAP_SCHEDULER", "sync")  # the LocalCluster path is tested in test_batch_cluster
    cloud, cmodel, grid, classes, probs, cube = merged
    one = tmp_path / "one"
    assert main(["classify", str(paths[0]), "--model", str(model), "--out", str(one), "--probabilities",
                 "-q"]) == 0
    single = {p.name for p in one.iterdir()}
    assert single == {"classes.tif", "dtm.tif", "probabilities.tif", "geometry.tif", "classes.png"}
    out = tmp_path / "cls"
    assert main(["classify", *map(str, paths), "--model", str(model), "--out", str(out), "--probabilities",
                 "-q"]) == 0
    printed = capsys.readouterr().out
    assert single - {"geometry.tif"} | {"geometry.vrt"} <= {p.name for p in out.iterdir()}
    for name in ("dtm.tif", "probabilities.tif", "geometry.vrt", "classes.png"):
        assert f"wrote {out / name}" in printed
    for p in paths:
        assert {"classes.tif", "dtm.tif", "probabilities.tif", "geometry.tif"} <= {
            f.name for f in (out / p.stem).iterdir()}
    for kind in ("classes", "dtm", "probabilities", "geometry"):
        assert (out / f"{kind}.vrt").is_file()
    got, mgrid, _, _ = read_class_raster(out / "classes.tif")
    assert mgrid.with_crs(None) == grid.with_crs(None)
    np.testing.assert_array_equal(got, classes)
    dtm, dgrid, _ = read_raster(out / "dtm.tif")
    assert dgrid == mgrid
    np.testing.assert_allclose(dtm, cube.dtm.astype(np.float32), atol=1e-4)
    p, pgrid, names = read_probability_raster(out / "probabilities.tif")
    assert pgrid == mgrid and names == cmodel.class_names
    # (the tiles go through the strip path, the reference through the cube: float rounding apart)
    np.testing.assert_allclose(p, probs.astype(np.float32), atol=1e-5, equal_nan=True)
    # the preview is the one a single-tile classify draws, of the whole mosaic
    want = class_preview(tmp_path / "want.png", got, cmodel.class_names, cmodel.class_colors,
                         title="classes: mosaic of 4 tiles")
    assert (out / "classes.png").read_bytes() == want.read_bytes()
    # the same files as the tool of one tile, down to the creation options and the float predictor
    r = classify_tool(paths[0], model, tmp_path / "tool", probabilities=True)
    for name in ("classes.tif", "dtm.tif", "probabilities.tif"):
        with rasterio.open(out / name) as m, rasterio.open(Path(r["classes"]).parent / name) as t:
            assert m.tags(ns="IMAGE_STRUCTURE") == t.tags(ns="IMAGE_STRUCTURE"), name
            assert m.descriptions == t.descriptions and m.dtypes == t.dtypes


def test_mosaics_carry_the_tags_and_creation_options_of_the_tiles(data, reference_run):
    d, paths, model, vehicle = data
    cfg, report = reference_run
    out = d / "out"
    want_profile = load_vehicle(vehicle).model_dump(mode="json")
    for kind in ("classes", "cost", "dtm"):
        with rasterio.open(out / f"{kind}.tif") as m, rasterio.open(out / "tiles" / "tile_1" / f"{kind}.tif") as t:
            assert {"tile", "source", "model"} <= set(t.tags())  # jobs.products.class_product_tags
            tile_tags = {k: v for k, v in t.tags().items() if k not in PER_TILE_TAGS}
            assert m.tags() == tile_tags, kind
            assert m.tags(ns="IMAGE_STRUCTURE").get("PREDICTOR") == t.tags(ns="IMAGE_STRUCTURE").get("PREDICTOR")
            assert m.tags(ns="IMAGE_STRUCTURE").get("PREDICTOR") == (None if kind == "classes" else "3")
            assert m.profile["compress"] == t.profile["compress"] == "deflate"
            assert m.profile["blockxsize"] == t.profile["blockxsize"] == 256
    with rasterio.open(out / "cost.tif") as src:
        tags = src.tags()
    assert json.loads(tags["vehicle_profile"]) == want_profile
    assert tags["vehicle"] == "test_ugv" and tags["classes_file"] == "classes.tif"
    assert (out / tags["classes_file"]).is_file()


def test_a_batch_tile_carries_the_tags_of_classify_on_every_product(data, tmp_path):
    """One writer (jobs.products): each product of a batch tile has the tag keys of the same product of
    ``aerialmap classify`` on that file, plus the tile's name, and the same tags on every product."""
    from aerialmap.jobs.classify import classify_tool

    d, paths, model, vehicle = data
    tiles = _tile_folder(tmp_path, paths[:1])
    out = tmp_path / "out"
    cfg = job_yaml(tmp_path / "job.yaml", tiles=tiles, out=out, model=model, vehicle=vehicle,
                   extra={"output": {"dtm": True, "probabilities": True}})
    assert run_job(load_job(cfg)).ok
    r = classify_tool(paths[0], model, tmp_path / "tool", probabilities=True, preview=False)
    tile_dir = out / "tiles" / paths[0].stem
    products = ("classes", "dtm", "probabilities", "geometry")
    per_tile, per_file = {}, {}
    for kind in products:
        with rasterio.open(tile_dir / f"{kind}.tif") as t, rasterio.open(r[kind]) as f:
            per_tile[kind], per_file[kind] = t.tags(), f.tags()
        assert set(per_tile[kind]) == set(per_file[kind]) | {"tile"}, kind
        assert per_file[kind]["source"] == str(paths[0]) and per_file[kind]["model"] == str(model)
        assert per_tile[kind]["tile"] == paths[0].stem and per_tile[kind]["model"] == str(model)
    for tags in (per_tile, per_file):  # one tag set: the same source/model/tile on every product
        assert len({tuple((k, tags[p][k]) for k in ("source", "model", "tile") if k in tags[p])
                    for p in products}) == 1
    with rasterio.open(tile_dir / "cost.tif") as c:
        assert {k: c.tags()[k] for k in ("tile", "source", "model")} == \
            {k: per_tile["classes"][k] for k in ("tile", "source", "model")}


def test_mosaics_of_an_older_format_are_rebuilt(data, tmp_path):
    from aerialmap.batch.runner import MOSAIC_FORMAT

    d, paths, model, vehicle = data
    out = tmp_path / "out"
    cfg = job_yaml(tmp_path / "job.yaml", tiles=d / "tiles", out=out, model=model, vehicle=vehicle)
    assert run_job(load_job(cfg)).ok
    side = json.loads((out / ".mosaic.json").read_text())
    assert side["cost"]["format"] == MOSAIC_FORMAT
    stamp = (out / "cost.tif").stat().st_mtime_ns
    assert [t.status for t in run_job(load_job(cfg)).tiles] == ["skipped"] * 4
    assert (out / "cost.tif").stat().st_mtime_ns == stamp  # nothing changed: not rebuilt
    before = (out / "cost.tif").read_bytes()
    # a sidecar as written before mosaics had the tiles' creation options: the mosaics are made again
    (out / ".mosaic.json").write_text(json.dumps({k: v["tiles"] for k, v in side.items()}))
    assert run_job(load_job(cfg)).ok
    assert (out / "cost.tif").stat().st_mtime_ns != stamp and (out / "cost.tif").read_bytes() == before


def _rasters_and_las(root):
    out = tree_bytes(root, "tiles/*/*.tif")
    out.update(tree_bytes(root, "*.tif"))
    out.update(tree_bytes(root, "las/*.laz"))
    return out


def test_cli_run_decodes_tiles_while_it_imports_and_writes_the_reference_bytes(data, reference_run, tmp_path,
                                                                              caplog):
    import logging

    d, paths, model, vehicle = data
    out = tmp_path / "out"
    cfg = job_yaml(tmp_path / "job.yaml", tiles=d / "tiles", out=out, model=model, vehicle=vehicle,
                   extra={"output": {"dtm": True, "write_las": True}})
    with caplog.at_level(logging.DEBUG, logger="aerialmap.io.early"):
        assert main(["run", str(cfg), "-q"]) == 0  # the job's scheduler: sync, the tiles' LAZ early
    found = [r.getMessage() for r in caplog.records if r.name == "aerialmap.io.early" and "decoded" in r.message]
    assert found, "the command started no early reads"
    decoded, taken = (int(w) for w in found[0].split() if w.isdigit())
    # whatever the helper decoded before the job knew its stores (here, with the modules imported already,
    # maybe nothing), the stores took
    assert taken == decoded <= len(paths)
    assert _rasters_and_las(out) == _rasters_and_las(d / "out")


def test_killed_run_resumes_to_identical_outputs(data, reference_run, tmp_path):
    import subprocess
    import sys
    import time

    d, paths, model, vehicle = data
    out = tmp_path / "out"
    cfg = job_yaml(tmp_path / "job.yaml", tiles=d / "tiles", out=out, model=model, vehicle=vehicle,
                   extra={"output": {"dtm": True, "write_las": True}})
    cmd = [sys.executable, "-c", "import sys; from aerialmap.cli import main; sys.exit(main(sys.argv[1:]))",
           "run", str(cfg), "--scheduler", "sync", "-q"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    while not any(out.glob("tiles/*/tile.json")) and proc.poll() is None:  # the first tile written
        if time.monotonic() > deadline:
            proc.kill()
            pytest.fail("the batch run wrote no tile within 120 s")
        time.sleep(0.02)
    proc.kill()  # SIGKILL: no cleanup handler runs
    proc.wait()
    done = sorted(p.parent.name for p in out.glob("tiles/*/tile.json"))
    assert 1 <= len(done) < 4, done  # killed mid-run
    assert not (out / "classes.tif").exists()
    report = run_job(load_job(cfg))
    assert report.ok
    status = {t.name: t.status for t in report.tiles}
    assert all(status[n] == "skipped" for n in done)
    assert not partial_files(out)
    assert _rasters_and_las(out) == _rasters_and_las(d / "out")


def test_dask_worker_death_is_retried_elsewhere(data, reference_run, tmp_path):
    """A real LocalCluster (2 worker processes); the first attempt at tile_1 kills its worker."""
    import logging
    import signal

    from distributed import LocalCluster

    from aerialmap.batch.tilework import process_tile

    d, paths, model, vehicle = data
    marker = tmp_path / "killed_once"

    def kill_worker_once(task):
        if task.tile.name == "tile_1" and not marker.exists():
            marker.write_text(str(os.getpid()))
            os.kill(os.getpid(), signal.SIGKILL)
        return process_tile(task)

    out = tmp_path / "out"
    cfg = job_yaml(tmp_path / "job.yaml", tiles=d / "tiles", out=out, model=model, vehicle=vehicle,
                   extra={"output": {"dtm": True}})
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, memory_limit="1.5GiB",
                      dashboard_address=None, silence_logs=logging.ERROR) as cluster:
        report = run_job(load_job(cfg), scheduler=cluster.scheduler_address, tile_function=kill_worker_once)
    assert marker.exists()  # a worker really died
    assert report.ok, report.summary()
    assert [t.status for t in report.tiles] == ["ok"] * 4
    assert report.workers == 2
    for name in ("classes.tif", "cost.tif", "dtm.tif"):
        assert (out / name).read_bytes() == (d / "out" / name).read_bytes()


def test_cluster_early_reads_feed_the_stores(data, reference_run, tmp_path):
    """On a Dask scheduler given by its address (a real LocalCluster of two worker processes), the
    workers decode the tiles before the job is even loaded (ClusterEarlyReads, as ``aerialmap run
    --scheduler ADDRESS`` starts them); every point store takes its records where they are, the job
    closes the early reads, and the outputs are the reference run's bytes."""
    import logging

    from distributed import LocalCluster

    from aerialmap.batch.early_dask import ClusterEarlyReads
    from aerialmap.batch.jobfile import early_job

    d, paths, model, vehicle = data
    out = tmp_path / "out"
    cfg = job_yaml(tmp_path / "job.yaml", tiles=d / "tiles", out=out, model=model, vehicle=vehicle,
                   extra={"output": {"dtm": True}})
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, memory_limit="1.5GiB",
                      dashboard_address=None, silence_logs=logging.ERROR) as cluster:
        address = cluster.scheduler_address
        target, tiles = early_job(cfg, scheduler=address)
        assert target == address
        assert sorted(tiles) == sorted(p.resolve() for p in paths)
        with ClusterEarlyReads(address, tiles) as early:
            assert early.client is not None and len(early._futures) == len(paths)
            report = run_job(load_job(cfg), scheduler=address, early=early)
            assert early.client is None  # closed by the job
        assert early.used == len(paths)
    assert report.ok, report.summary()
    for name in ("classes.tif", "cost.tif", "dtm.tif"):
        assert (out / name).read_bytes() == (d / "out" / name).read_bytes()


def test_cluster_early_reads_without_a_scheduler_do_nothing(data, monkeypatch):
    import distributed

    from aerialmap.batch.early_dask import ClusterEarlyReads

    d, paths, *_ = data
    with ClusterEarlyReads("tcp://127.0.0.1:9", paths, timeout="1s") as early:  # nothing listens there
        assert early.client is None and early.take(paths[0]) is None and not early.connected()

    def no_client(*_a, **_k):
        raise AssertionError("a connection was tried")

    monkeypatch.setattr(distributed, "Client", no_client)
    monkeypatch.setenv("AERIALMAP_READ_HELPER", "0")
    with ClusterEarlyReads("tcp://127.0.0.1:9", paths) as early:  # off: not even a connection tried
        assert early.client is None


def test_run_command_on_a_cluster_of_the_job_file_decodes_early(data, reference_run, tmp_path):
    """``aerialmap run JOB`` whose job names a Dask scheduler (``run.scheduler``, nothing on the command line)
    starts the early reads on its workers: the scheduler (in this process) saw the decode tasks and the
    stores; the outputs are the reference run's bytes."""
    import logging

    from distributed import LocalCluster

    d, paths, model, vehicle = data
    out = tmp_path / "out"
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, memory_limit="1.5GiB",
                      dashboard_address=None, silence_logs=logging.ERROR) as cluster:
        cfg = job_yaml(tmp_path / "job.yaml", tiles=d / "tiles", out=out, model=model, vehicle=vehicle,
                       extra={"output": {"dtm": True}, "run": {"scheduler": cluster.scheduler_address}})
        assert main(["run", str(cfg), "-q"]) == 0
        prefixes = set(cluster.scheduler.task_prefixes)
    assert {"early", "store", "ground", "unit"} <= prefixes, prefixes
    for name in ("classes.tif", "cost.tif", "dtm.tif"):
        assert (out / name).read_bytes() == (d / "out" / name).read_bytes()


def _route(name, *points, margin_m=10.0):
    return {"name": name, "waypoints": [list(map(float, p)) for p in points], "margin_m": margin_m}


def test_route_waypoint_off_the_survey_fails_before_any_tile(data, tmp_path, capsys):
    from aerialmap.batch.tilework import process_tile
    from aerialmap.errors import WaypointError

    d, paths, model, vehicle = data
    out = tmp_path / "out"
    # a typo in the second waypoint (one digit too many in x); training is asked for, so nothing is cheap
    cfg = job_yaml(tmp_path / "job.yaml", tiles=d / "tiles", out=out, vehicle=vehicle,
                   extra={"routes": [_route("fine", (500003, 4100020), (500110, 4100025)),
                                     _route("typo", (500003, 4100020), (5001100, 4100025))]})
    ran = []

    def counting(task):
        ran.append(task.tile.name)
        return process_tile(task)

    with pytest.raises(WaypointError) as err:
        run_job(load_job(cfg), tile_function=counting)
    assert ran == [] and not (out / "model.pt").exists() and not (out / "tiles").exists()
    xmin, ymin, xmax, ymax = build_index(paths).extent
    extent = f"x {xmin:.3f}..{xmax:.3f}, y {ymin:.3f}..{ymax:.3f}"
    assert str(err.value) == (f"route typo: waypoint 2 (5001100.000, 4100025.000) is outside the survey "
                              f"({extent}, the tiles' header bounds); fix it in the job config's routes (map CRS "
                              f"coordinates, x first)")
    assert main(["run", str(cfg), "-q"]) == 2
    err_lines = capsys.readouterr().err.strip().splitlines()
    assert err_lines == [f"error: {err.value}"]


def test_route_over_a_failed_tile_quotes_the_mosaic_and_says_what_to_fix(data, tmp_path, capsys):
    d, paths, model, vehicle = data
    tiles = _tile_folder(tmp_path, paths[:3])
    whole = paths[3].read_bytes()
    (tiles / paths[3].name).write_bytes(whole[: len(whole) // 2])  # header fine (extent kept), points cut
    out = tmp_path / "out"
    cfg = job_yaml(tmp_path / "job.yaml", tiles=tiles, out=out, model=model, vehicle=vehicle,
                   extra={"routes": [_route("east", (500003, 4100020), (500110, 4100025))]})
    assert main(["run", str(cfg), "-q"]) == 2
    err = capsys.readouterr().err.strip()
    with rasterio.open(out / "cost.tif") as src:
        b = src.bounds
    assert b.right == pytest.approx(500090.0, abs=0.31)  # tile_3 failed: the mosaic stops at tile_2
    rep = json.loads((out / "report.json").read_text())
    route = rep["routes"][0]
    assert route["status"] == "error"
    # the plan job's one "off the map" message (plan.route.off_map_message), saying why the mosaic is short
    from aerialmap.plan.route import off_map_message

    _, mosaic_grid, _ = read_cost_raster(out / "cost.tif")
    assert route["error"] == (off_map_message("waypoint 2", 500110.0, 4100025.0, mosaic_grid,
                                              fix="fix it in the job config's routes (waypoints in the "
                                                  "survey's CRS, x first)")
                              + " (the cost mosaic leaves out the tiles that failed)")
    assert "--waypoint-crs" not in route["error"]  # a batch's waypoints have no such option
    assert len(err.splitlines()) == 1 and "route east: waypoint 2" in err
    assert err.endswith("fix or remove those tiles, fix those routes in the job config and run again "
                        "(finished tiles are kept)")


def test_route_failure_alone_asks_to_fix_the_route(data, reference_run, tmp_path, capsys):
    d, paths, model, vehicle = data
    classes, grid, names, _ = read_class_raster(d / "out" / "classes.tif")
    b = classes == names.index("building")
    inner = b[1:-1, 1:-1] & b[:-2, 1:-1] & b[2:, 1:-1] & b[1:-1, :-2] & b[1:-1, 2:]
    r, c = np.argwhere(inner)[0] + 1
    x, y = grid.cell_to_world(r, c)
    out = tmp_path / "out"
    cfg = job_yaml(tmp_path / "job.yaml", tiles=d / "tiles", out=out, model=model, vehicle=vehicle,
                   extra={"routes": [_route("roof", (500003, 4100020), (float(x), float(y)))]})
    assert main(["run", str(cfg), "-q"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: route roof: waypoint 2") and "impassable" in err
    assert "tiles failed" not in err and "remove those tiles" not in err
    assert err.endswith("fix those routes in the job config and run again (finished tiles are kept)")


def test_tiles_computed_in_units_equal_tiles_computed_alone(data, reference_run, tmp_path, monkeypatch):
    """Neighbouring tiles computed together (one read, one classification on the union of their work
    grids) write the rasters and LAZ of the tiles computed one by one, byte for byte (the geometry layer's
    roughness too: its 3 x 3 sums run in a fixed order, features.terrain.roughness), and a rerun redoing
    one of them writes the same bytes again."""
    from aerialmap.batch import work

    d, paths, model, vehicle = data
    monkeypatch.setattr(work, "MIN_UNITS", 2)  # 4 tiles: 2 units
    out = tmp_path / "out"
    cfg = job_yaml(tmp_path / "job.yaml", tiles=d / "tiles", out=out, model=model, vehicle=vehicle,
                   extra={"output": {"dtm": True, "write_las": True}})
    report = run_job(load_job(cfg), scheduler="sync")
    assert report.ok, report.summary()
    units = {t.name: t.unit for t in report.tiles}
    together = [n for n, u in units.items() if u]  # the tiles of units of more than one tile
    assert len(together) >= 2 and "tile_1" in together, units
    assert all(t.halo_points > t.points for t in report.tiles if t.name in together)
    got, ref = _rasters_and_las(out), _rasters_and_las(d / "out")
    assert got.keys() == ref.keys()
    assert any(k.endswith("geometry.tif") for k in got)
    for k in got:
        assert got[k] == ref[k], k
    # a rerun that must redo one tile computes its unit whole and writes that tile only: the same bytes
    (out / "tiles" / "tile_1" / "tile.json").unlink()
    again = run_job(load_job(cfg), scheduler="sync")
    assert {t.name: t.status for t in again.tiles} == {"tile_0": "skipped", "tile_1": "ok", "tile_2": "skipped",
                                                        "tile_3": "skipped"}
    assert _rasters_and_las(out) == got
    # units of one tile when asked (unit_points 0): every record without a unit
    alone = job_yaml(tmp_path / "job1.yaml", tiles=d / "tiles", out=tmp_path / "out1", model=model,
                     vehicle=vehicle, extra={"output": {"dtm": True, "write_las": True},
                                             "run": {"unit_points": 0}})
    again = run_job(load_job(alone), scheduler="sync")
    assert [t.unit for t in again.tiles] == [""] * 4
    assert _rasters_and_las(tmp_path / "out1") == _rasters_and_las(d / "out")


CLIENT_PLAN = """
import json, sys
from pathlib import Path
from aerialmap.batch.config import load_job
from aerialmap.batch import execute  # noqa: F401 - what the client submits
from aerialmap.batch.runner import make_tasks
from aerialmap.batch.tiles import build_index
from aerialmap.batch.work import make_units, plan_ground_pass, unit_groups
cfg = load_job(sys.argv[1])
out = Path(cfg.output.dir)
index = build_index(cfg.tile_paths())
tasks = make_tasks(index, Path(cfg.train.model), out, tile_dir=lambda n: out / "tiles" / n, dtm=True)
groups = unit_groups(tasks, unit_points=1000)
planned, stores, grounds, _ = plan_ground_pass([t for g in groups for t in g], index, out / ".work",
                                                parallel=2, groups=groups)
by = {t.tile.name: t for t in planned}
units = make_units([[by[t.tile.name] for t in g] for g in groups], {t.tile.name for t in tasks})
print(json.dumps({"numba": "numba" in sys.modules, "keys": [t.key for t in planned],
                  "units": [[t.tile.name for t in u.tasks] for u in units], "blocks": [g.name for g in grounds]}))
"""


def test_a_dask_client_plans_the_job_without_loading_numba(data, tmp_path):
    """The client of a cluster (which computes nothing) plans the tiles, the ground blocks and the units
    without importing numba or the kernels, as a process that has them loaded plans them."""
    import subprocess
    import sys

    from aerialmap.batch.work import make_units, plan_ground_pass, unit_groups

    d, paths, model, vehicle = data
    cfg = job_yaml(tmp_path / "job.yaml", tiles=d / "tiles", out=tmp_path / "out", model=model, vehicle=None)
    run = subprocess.run([sys.executable, "-c", CLIENT_PLAN, str(cfg)], capture_output=True, text=True,
                         timeout=300)
    assert run.returncode == 0, run.stderr
    got = json.loads(run.stdout.strip().splitlines()[-1])
    assert got["numba"] is False
    out = tmp_path / "out"
    index = build_index(paths)
    tasks = make_tasks(index, model, out, tile_dir=lambda n: out / "tiles" / n, dtm=True)
    groups = unit_groups(tasks, unit_points=1000)
    planned, _, grounds, _ = plan_ground_pass([t for g in groups for t in g], index, out / ".work", parallel=2,
                                              groups=groups)
    by = {t.tile.name: t for t in planned}
    units = make_units([[by[t.tile.name] for t in g] for g in groups], {t.tile.name for t in tasks})
    assert got["keys"] == [t.key for t in planned]
    assert got["units"] == [[t.tile.name for t in u.tasks] for u in units]
    assert got["blocks"] == [g.name for g in grounds] and grounds
    assert "numba" in sys.modules  # (loaded here by the fixture's training: the same plan either way)
