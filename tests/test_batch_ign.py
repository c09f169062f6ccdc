"""Seamless tiles on real data: six IGN LiDAR HD tiles (../shared/data/lidar/ign_tiles) against one merge."""

from __future__ import annotations

import warnings
from pathlib import Path

import laspy
import numpy as np
import pytest
from conftest import shared
from test_batch_common import tile_against_merged

from aerialmap.batch.runner import classify_tiles_tool
from aerialmap.batch.tiles import build_index, footprint_grid, read_halo, work_grid
from aerialmap.classify.context import ModelConfig
from aerialmap.classify.mlp import MLPConfig
from aerialmap.features.terrain import terrain_from_points
from aerialmap.io.pointcloud import read_points
from aerialmap.io.raster import read_class_raster, read_geometry_raster
from aerialmap.jobs.train import train_tool
from aerialmap.pipeline import PipelineConfig, classify_cloud, grid_for, load_model, model_halo_m

# default features (SMRF ground, PCA, 5x5 windows); a tiny network: the test is about tiling, not accuracy
PIPELINE = PipelineConfig(classes="asprs",
                          model=ModelConfig(mlp=MLPConfig(hidden=(16,), steps=300), context_iterations=1))


def merge_las(paths: list[Path], out: Path) -> Path:
    """One LAZ holding every point record of ``paths`` unchanged (they share format, scales and offsets)."""
    first = laspy.read(paths[0])
    arrays = [first.points.array] + [laspy.read(p).points.array for p in paths[1:]]
    h = first.header
    merged = laspy.LasData(h)
    merged.points = laspy.ScaleAwarePointRecord(np.concatenate(arrays), h.point_format, h.scales, h.offsets)
    merged.write(str(out))
    return out


@pytest.fixture(scope="module")
def ign(tmp_path_factory):
    folder = shared("lidar", "ign_tiles")
    paths = sorted(folder.glob("*.laz"))
    if len(paths) != 6:
        pytest.skip(f"expected six IGN tiles in {folder}")
    d = tmp_path_factory.mktemp("ign")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        train_tool([p for p in paths if "77055_627755" in p.name], d / "model.pt", config=PIPELINE,
                   truth="asprs")
    model = load_model(d / "model.pt")
    # the reference: one merged file of the six tiles (same point records and scales), classified at once
    merged = read_points(merge_las(paths, d / "merged.laz"))
    grid = grid_for(merged, model.feature_config.cell_size)
    classes, probs, cube = classify_cloud(merged, model, grid=grid)
    cube.merged_geometry = terrain_from_points(merged.x, merged.y, merged.z, cube.dtm, grid,
                                               return_number=merged.return_number,
                                               number_of_returns=merged.number_of_returns)
    return paths, d, model, grid, classes, cube


def test_ign_mosaic_equals_merged_file_run(ign):
    paths, d, model, grid, classes, cube = ign
    r = classify_tiles_tool(paths, d / "model.pt", d / "out", scheduler="sync")
    assert r["tiles"] == 6 and r["failed"] == 0
    got, mgrid, names, _ = read_class_raster(r["mosaic"])
    assert (mgrid.col0, mgrid.row0, mgrid.shape) == (grid.col0, grid.row0, grid.shape)
    identical = float((got == classes).mean())
    assert identical >= 0.999, f"only {identical:.4%} of cells identical"
    # the first tile's points stop 8 m short of its east edge: its lattice footprint still owns those cells
    first = read_class_raster(d / "out" / paths[0].stem / "classes.tif")[1]
    assert first.xmax == pytest.approx(770550.0, abs=0.3)
    # the geometry mosaic equals the geometry layer of the merged run (counts exact; DTM bands within mm)
    bands, ggrid, names, _edges, _tags = read_geometry_raster(r["geometry"])
    ref = cube.merged_geometry
    assert names == ref.names and ggrid.shape == grid.shape
    counts = [i for i, n in enumerate(names) if n in ("count", "deep", "last") or n.startswith("above_")]
    same = float((bands[..., counts] == ref.bands[..., counts]).all(axis=2).mean())
    assert same >= 0.999, f"only {same:.4%} of cells have the merged run's counts"
    step = names.index("step")
    close = float((np.abs(bands[..., step] - ref.bands[..., step]) <= 0.005).mean())
    assert close >= 0.999


def test_ign_tile_features_equal_merged_features(ign):
    paths, d, model, grid, classes, cube = ign
    index = build_index([Path(p) for p in paths])
    assert index.lattice == (50.0, 0.0, 0.0)
    survey = index.survey_grid(model.feature_config.cell_size)
    pad = int(np.ceil(model_halo_m(model) / survey.cell_size))
    for t in index.tiles:
        tg = footprint_grid(t, survey)
        wg = work_grid(tg, survey, pad)
        pts, used, problems = read_halo(index, wg.bounds)
        assert not problems
        c, rs, cs = tile_against_merged(pts, tg, wg, model, cube, grid)
        assert (c == classes[rs, cs]).mean() >= 0.999


def test_ign_classes_from_file_mosaic_equals_merged_run(ign, tmp_path):
    """The batch form of --classes-from-file: tiles with halos give the merged file's classes and cost."""
    from aerialmap.batch.config import JobConfig, OutputSpec, TrainSpec
    from aerialmap.batch.runner import run_job
    from aerialmap.classes import load_class_list
    from aerialmap.cost import cost_from_classes, load_vehicle
    from aerialmap.io.raster import read_cost_raster
    from aerialmap.pipeline import classes_from_file_grid

    paths, d, model, grid, classes, cube = ign
    merged = read_points(d / "merged.laz")
    ref = classes_from_file_grid(merged, load_class_list("asprs"), grid.cell_size, grid=grid)
    cfg = JobConfig(tiles=[str(p) for p in paths], train=TrainSpec(classes_from_file=True),
                    output=OutputSpec(dir=tmp_path / "out"), vehicle="ugv")
    report = run_job(cfg, scheduler="sync")
    assert report.ok, report.summary()
    got, mgrid, names, _ = read_class_raster(tmp_path / "out" / "classes.tif")
    assert mgrid.shape == grid.shape and names == load_class_list("asprs").names
    assert float((got == ref.classes).mean()) >= 0.999
    cost, _, _ = read_cost_raster(tmp_path / "out" / "cost.tif")
    want = cost_from_classes(ref.classes, names, load_vehicle("ugv"), cell_size=grid.cell_size, dtm=ref.dtm,
                             geometry=ref.geometry)
    same = float(((np.isinf(cost) == np.isinf(want)) & ((cost == want.astype(np.float32)) | np.isinf(want))).mean())
    assert same >= 0.999, f"only {same:.4%} of cost cells equal the merged run's"
    assert (tmp_path / "out" / "geometry.vrt").is_file() and "model" not in report.outputs


def test_ign_classify_many_tiles_from_their_own_classes(ign, tmp_path):
    paths, d, model, grid, classes, cube = ign
    r = classify_tiles_tool(paths[:2], None, tmp_path / "cf", classes_from_file=True, scheduler="sync")
    assert r["tiles"] == 2 and r["failed"] == 0 and r["probabilities"] is None
    got, _, names, _ = read_class_raster(r["mosaic"])
    assert names[3] == "building" and (got == 3).any()
    bands, _, gnames, _, _ = read_geometry_raster(r["geometry"])
    assert "last" in gnames and np.isfinite(bands[..., gnames.index("last")]).any()
    from aerialmap.errors import ConfigError

    with pytest.raises(ConfigError, match="not both"):
        classify_tiles_tool(paths[:2], d / "model.pt", tmp_path / "x", classes_from_file=True, scheduler="sync")
