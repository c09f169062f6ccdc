"""Batch jobs refuse bad input in one line before any work, and a rerun never makes a product worse."""

from __future__ import annotations

import json
import subprocess
import sys
import warnings

import pytest
import yaml
from test_batch_common import job_yaml, survey_with_model

from aerialmap.cli import main
from aerialmap.io.pointcloud import read_points, write_las


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    d = tmp_path_factory.mktemp("hardening")
    return (d, *survey_with_model(d))


def _one_error_line(capsys) -> str:
    err = [e for e in capsys.readouterr().err.strip().splitlines() if not e.startswith("warning:")]
    assert len(err) == 1 and err[0].startswith("error: "), err
    assert "Traceback" not in err[0]
    return err[0]


def test_output_dir_that_is_a_file_is_one_line_before_any_work(data, tmp_path, capsys):
    d, paths, model, vehicle = data
    target = tmp_path / "out"
    target.write_text("a file, not a folder")
    cfg = job_yaml(tmp_path / "job.yaml", tiles=d / "tiles", out=target, model=model, vehicle=vehicle)
    assert main(["run", str(cfg), "-q"]) == 2
    line = _one_error_line(capsys)
    assert "existing file" in line and str(target) in line
    assert target.read_text() == "a file, not a folder"
    # under a file: the same line, naming the file
    cfg = job_yaml(tmp_path / "job2.yaml", tiles=d / "tiles", out=target / "sub", model=model, vehicle=vehicle)
    assert main(["run", str(cfg), "-q"]) == 2
    assert f"lies under {target}" in _one_error_line(capsys)


def test_tiles_without_crs_are_refused_in_one_line(data, tmp_path, capsys):
    d, paths, model, vehicle = data
    tiles = tmp_path / "tiles"
    for p in paths[:2]:
        cloud = read_points(p)
        cloud.crs = None
        write_las(tiles / p.name, cloud)
    out = tmp_path / "out"
    cfg = job_yaml(tmp_path / "job.yaml", tiles=tiles, out=out, model=model, vehicle=vehicle)
    assert main(["run", str(cfg), "-q"]) == 2
    line = _one_error_line(capsys)
    assert "no CRS" in line and "crs: EPSG:XXXX" in line
    assert not (out / "classes.tif").exists() and not (out / "tiles").exists()
    # with the CRS set in the job, the same tiles run
    doc = yaml.safe_load(cfg.read_text())
    doc["crs"] = "EPSG:32611"
    cfg.write_text(yaml.safe_dump(doc))
    assert main(["run", str(cfg), "-q"]) == 0
    assert (out / "classes.tif").is_file()


def test_model_of_another_class_list_is_refused_in_one_line(data, tmp_path, capsys):
    d, paths, model, vehicle = data
    out = tmp_path / "out"
    cfg = job_yaml(tmp_path / "job.yaml", tiles=d / "tiles", out=out, model=model, vehicle=vehicle)
    doc = yaml.safe_load(cfg.read_text())
    doc["pipeline"]["classes"] = "asprs"  # the model was trained with 'default' (road, grass, tree, building)
    doc["output"]["write_las"] = True
    cfg.write_text(yaml.safe_dump(doc))
    assert main(["run", str(cfg), "-q"]) == 2
    line = _one_error_line(capsys)
    assert "pipeline.classes 'asprs'" in line and "road" in line
    assert not (out / "tiles").exists() and not (out / "las").exists()


def test_rerun_after_a_tile_went_bad_keeps_the_complete_mosaic(data, tmp_path, capsys):
    d, paths, model, vehicle = data
    tiles = tmp_path / "tiles"
    tiles.mkdir()
    for p in paths:
        (tiles / p.name).write_bytes(p.read_bytes())
    out = tmp_path / "out"
    cfg = job_yaml(tmp_path / "job.yaml", tiles=tiles, out=out, model=model, vehicle=vehicle)
    assert main(["run", str(cfg), "-q"]) == 0
    before = {n: (out / n).read_bytes() for n in ("classes.tif", "cost.tif", "classes.vrt", "cost.vrt")}
    bad = tiles / paths[2].name
    data_bytes = bad.read_bytes()
    bad.write_bytes(data_bytes[: len(data_bytes) // 2])  # the tile goes bad (a truncated copy)
    capsys.readouterr()
    assert main(["run", str(cfg), "-q"]) == 2
    captured = capsys.readouterr()
    assert "1 of 4 tiles failed" in captured.err
    # the mosaics still cover every tile: the rerun did not replace them with ones that have a hole
    assert {n: (out / n).read_bytes() for n in before} == before
    rep = json.loads((out / "report.json").read_text())
    assert any("classes mosaic kept" in w and "tile_2" in w for w in rep["warnings"])
    assert "mosaic kept" in captured.out
    # once the tile is fixed, the mosaics are rebuilt (same points: the same bytes)
    bad.write_bytes(data_bytes)
    assert main(["run", str(cfg), "-q"]) == 0
    assert {n: (out / n).read_bytes() for n in before} == before
    assert json.loads((out / "report.json").read_text())["warnings"] == []


def test_local_cluster_run_ends_without_a_traceback(data, tmp_path):
    d, paths, model, vehicle = data
    cfg = job_yaml(tmp_path / "job.yaml", tiles=d / "tiles", out=tmp_path / "out", model=model, vehicle=vehicle)
    cmd = [sys.executable, "-c", "import sys; from aerialmap.cli import main; sys.exit(main(sys.argv[1:]))",
           "run", str(cfg), "--scheduler", "local", "--workers", "2", "-q"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr and "CommClosedError" not in proc.stderr, proc.stderr[-2000:]
    assert (tmp_path / "out" / "classes.tif").is_file()


def test_tile_without_multiple_returns_in_a_survey_with_them(data, tmp_path):
    """A field without trees has single returns only; its tile must still get the return features the
    survey's model reads (as the merged-file run computes them there), not fail."""
    import laspy
    from test_batch_common import merged_cloud

    from aerialmap.batch.config import load_job
    from aerialmap.batch.runner import run_job
    from aerialmap.io.raster import read_class_raster
    from aerialmap.pipeline import classify_cloud, grid_for, load_model

    d, paths, model, vehicle = data
    tiles = tmp_path / "tiles"
    tiles.mkdir()
    for p in paths:
        las = laspy.read(p)
        if p.name in ("tile_0.laz", "tile_1.laz"):  # tile_0's work grid then holds single returns only
            las.return_number[:] = 1
            las.number_of_returns[:] = 1
        las.write(str(tiles / p.name))
    out = tmp_path / "out"
    cfg = job_yaml(tmp_path / "job.yaml", tiles=tiles, out=out, model=model, vehicle=vehicle)
    report = run_job(load_job(cfg))
    assert report.ok, report.summary()
    m = load_model(model)
    cloud = merged_cloud(sorted(tiles.glob("*.laz")))
    grid = grid_for(cloud, m.feature_config.cell_size)
    want, _, _ = classify_cloud(cloud, m, grid=grid)
    got, mgrid, _, _ = read_class_raster(out / "classes.tif")
    assert mgrid.shape == grid.shape
    assert float((got == want).mean()) >= 0.999


def test_index_of_a_crs_less_tile_given_a_crs_in_feet_is_in_metres(tmp_path):
    """A tile without CRS, given a CRS in US feet: the index's bounds are those of the points as read (metres),
    so footprints, halos and the points agree."""
    import numpy as np

    from aerialmap.batch.tiles import build_index
    from aerialmap.io.pointcloud import PointCloud

    rng = np.random.default_rng(3)
    n = 2000
    x = 2_000_000.0 + rng.uniform(0, 300, n)  # feet
    y = 600_000.0 + rng.uniform(0, 200, n)
    cloud = PointCloud(x=x, y=y, z=rng.uniform(100, 110, n), crs=None)
    p = write_las(tmp_path / "feet.laz", cloud)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        idx = build_index([p], crs="EPSG:2994")
        pts = read_points(p, crs="EPSG:2994")
    (tile,) = idx.tiles
    assert tile.bounds == pytest.approx((pts.x.min(), pts.y.min(), pts.x.max(), pts.y.max()), abs=1e-3)
    assert tile.bounds[2] - tile.bounds[0] == pytest.approx((x.max() - x.min()) * 0.3048, rel=1e-3)


def test_run_refused_before_any_output_leaves_no_folder(data, tmp_path, capsys):
    # a job whose tiles glob finds nothing fails inside the run (after its lock made the output folder):
    # one line, exit 2, and no empty folder left; a folder that was there before the run stays
    d, paths, model, vehicle = data
    out = tmp_path / "out"
    cfg = job_yaml(tmp_path / "job.yaml", tiles=tmp_path / "nothing" / "*.laz", out=out, model=model, vehicle=vehicle)
    assert main(["run", str(cfg), "-q"]) == 2
    line = _one_error_line(capsys)
    assert "no .las/.laz file found" in line
    assert not out.exists()
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    assert main(["run", str(cfg), "-q"]) == 2
    _one_error_line(capsys)
    assert (out / "keep.txt").read_text() == "mine"


def test_classify_of_tiles_with_a_missing_one_makes_no_output_folder(data, tmp_path, capsys):
    d, paths, model, vehicle = data
    out = tmp_path / "out"
    missing = tmp_path / "nope.laz"
    assert main(["classify", str(paths[0]), str(missing), "--model", str(model), "-o", str(out), "-q"]) == 2
    line = _one_error_line(capsys)
    assert str(missing) in line and "does not exist" in line
    assert not out.exists()  # nothing made before the error
