"""Sparse points over a wide extent (issue 22, item 10): work units instead of the whole bounding box.

The stage (:mod:`aerialmap.features.occupancy`) against brute force, then ``classify`` by work units
against the whole-grid run of the same file: two synthetic patches far apart and a diagonal corridor,
classes and probabilities equal on every cell.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import rasterio
from rasterio.windows import Window
from scipy import ndimage

from aerialmap.classify.context import ModelConfig, train_cell_model
from aerialmap.classify.labels import labels_from_point_classes
from aerialmap.classify.mlp import MLPConfig
from aerialmap.cli import main
from aerialmap.errors import ResourceError
from aerialmap.features.ground import GroundConfig
from aerialmap.features.occupancy import index_points, occupied_blocks, plan_work_units
from aerialmap.features.stack import FeatureConfig, compute_features
from aerialmap.grid import Grid
from aerialmap.io.cellmodel import write_cell_model
from aerialmap.io.pointcloud import PointCloud, write_las
from aerialmap.io.raster import (
    overview_factors,
    read_class_raster,
    read_geometry_raster,
    read_probability_raster,
    read_raster,
)
from aerialmap.jobs.classify import classify_tool
from aerialmap.synth.aerial import SurveyConfig, make_survey

FIELDS = ("x", "y", "z", "intensity", "rgb", "return_number", "number_of_returns", "classification")


# ---------------------------------------------------------------------------------------------- the stage
def _random_clusters(rng, n=400):
    centres = rng.uniform(0, 300, (4, 2))
    pts = np.concatenate([c + rng.normal(0, 4, (n, 2)) for c in centres])
    return 1000.0 + pts[:, 0], 2000.0 + pts[:, 1]


@pytest.mark.parametrize("seed, mask", [(0, True), (1, True), (2, True), (0, False)])
def test_occupied_blocks_are_exactly_the_blocks_near_points(seed, mask, monkeypatch):
    import aerialmap.features.occupancy as occupancy

    if not mask:  # the path of block lattices too large for a mask
        monkeypatch.setattr(occupancy, "_DENSE_MASK_BLOCKS", 0)
    rng = np.random.default_rng(seed)
    x, y = _random_clusters(rng)
    g = Grid.from_points(x, y, 1.0)
    block, reach = 8, 2
    got = {tuple(b) for b in occupied_blocks(x, y, g, block=block, reach=reach)}
    # brute force: every cell within `reach` (chessboard) of a point's cell, by block
    r, c = g.world_to_cell(x, y)
    near = np.zeros(g.shape, dtype=bool)
    for dr in range(-reach, reach + 1):
        for dc in range(-reach, reach + 1):
            rr, cc = r + dr, c + dc
            ok = g.contains_cell(rr, cc)
            near[rr[ok], cc[ok]] = True
    rows, cols = np.nonzero(near)
    want = set(zip((rows // block).tolist(), (cols // block).tolist()))
    assert got == want


@pytest.mark.parametrize("seed", [0, 1])
def test_units_cover_each_occupied_block_once_with_its_halo(seed):
    rng = np.random.default_rng(seed)
    x, y = _random_clusters(rng)
    g = Grid.from_points(x, y, 1.0)
    block, halo = 8, 5
    blocks = occupied_blocks(x, y, g, block=block)
    plan = index_points(plan_work_units(blocks, g, halo=halo, block=block), x, y)
    cores = np.concatenate([u.blocks for u in plan.units])
    assert len(cores) == len(blocks)  # each block in exactly one unit
    assert {tuple(b) for b in cores} == {tuple(b) for b in blocks}
    seen = np.zeros(len(x), dtype=bool)
    for u in plan.units:
        rs, cs = u.grid.window_in(g)  # on the lattice and inside the whole grid
        r0, r1 = u.blocks[:, 0].min() * block - halo, (u.blocks[:, 0].max() + 1) * block + halo
        c0, c1 = u.blocks[:, 1].min() * block - halo, (u.blocks[:, 1].max() + 1) * block + halo
        assert (rs.start, rs.stop) == (max(0, r0), min(g.rows, r1))
        assert (cs.start, cs.stop) == (max(0, c0), min(g.cols, c1))
        idx = plan.points_of(u, x, y)
        np.testing.assert_array_equal(idx, np.flatnonzero(u.grid.contains_point(x, y)))  # ascending, all
        assert plan.candidate_count(u) >= len(idx)
        seen[idx] = True
    assert seen.all()


def test_a_diagonal_corridor_is_split_and_far_patches_are_separate_units():
    rng = np.random.default_rng(3)
    t = rng.random(20_000)
    x, y = 5000 + 2000 * t + rng.normal(0, 3, t.size), 9000 + 1500 * t + rng.normal(0, 3, t.size)
    g = Grid.from_points(x, y, 1.0)
    plan = plan_work_units(occupied_blocks(x, y, g, block=32), g, halo=20, block=32)
    assert len(plan.units) >= 8
    assert plan.work_cells < 0.25 * g.size  # the pieces with their halos, far fewer than the box
    # two dense patches 3 km apart: one unit each, their boxes padded
    a = rng.uniform(0, 100, (2, 5000))
    x = np.concatenate([a[0], a[0] + 3000]) + 7000
    y = np.concatenate([a[1], a[1] + 3000]) + 7000
    g = Grid.from_points(x, y, 1.0)
    plan = plan_work_units(occupied_blocks(x, y, g, block=32), g, halo=20, block=32)
    assert len(plan.units) == 2
    assert all(u.grid.rows <= 128 + 20 and u.grid.cols <= 128 + 20 for u in plan.units)


# ---------------------------------------------------------------------------------------------- the job
def _cat(clouds: list[PointCloud]) -> PointCloud:
    return PointCloud(crs=clouds[0].crs, **{n: np.concatenate([getattr(c, n) for c in clouds]) for n in FIELDS})


def _rotated(cloud: PointCloud, degrees: float, about: tuple[float, float]) -> PointCloud:
    a = np.radians(degrees)
    u, v = cloud.x - about[0], cloud.y - about[1]
    kw = {n: getattr(cloud, n) for n in FIELDS}
    kw["x"] = np.round(about[0] + u * np.cos(a) - v * np.sin(a), 3)
    kw["y"] = np.round(about[1] + u * np.sin(a) + v * np.cos(a), 3)
    return PointCloud(crs=cloud.crs, **kw)


def _train(survey, fc: FeatureConfig):
    c = survey.cloud
    g = Grid.from_points(c.x, c.y, fc.cell_size, c.crs)
    truth = labels_from_point_classes(c.x, c.y, survey.point_class, g, 4)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return train_cell_model([compute_features(c, g, fc)], [truth], survey.class_names, feature_config=fc,
                                config=ModelConfig(mlp=MLPConfig(hidden=(8,), steps=200, batch_per_class=16),
                                                   context_iterations=2))


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """Two small models of the real chain (the smrf ground filter made lighter: a 58.5 m halo; and the
    lowest-point ground: a 7 m halo, so that a short corridor already splits) and the surveys."""
    d = tmp_path_factory.mktemp("sparse")
    s = make_survey(SurveyConfig(size_m=(50.0, 50.0), seed=0))
    light = GroundConfig(max_window_m=6.0, refine_passes=2, final_passes=1)
    write_cell_model(d / "smrf.npz", _train(s, FeatureConfig(ground=light)))
    lowest = FeatureConfig(ground=GroundConfig(method="lowest", search_radius_m=2.0))
    write_cell_model(d / "lowest.npz", _train(s, lowest))
    a = make_survey(SurveyConfig(size_m=(50.0, 50.0), seed=1)).cloud
    b = make_survey(SurveyConfig(size_m=(50.0, 50.0), seed=2, origin=(500300.0, 4100100.0))).cloud
    write_las(d / "patches.las", _cat([a, b]))
    b.x, b.y = b.x + 300.0, b.y + 300.0
    write_las(d / "patches_wide.las", _cat([a, b]))  # 550 m apart: separate units with the default 145.5 m halo
    corridor = make_survey(SurveyConfig(size_m=(400.0, 10.0), seed=3)).cloud
    write_las(d / "corridor.las", _rotated(corridor, 40.0, (500000.0, 4100000.0)))
    far = make_survey(SurveyConfig(size_m=(50.0, 50.0), seed=2, origin=(505000.0, 4105000.0))).cloud
    write_las(d / "far.las", _cat([a, far]))
    return d


def _stored_blocks(path) -> set[tuple[int, int]]:
    with rasterio.open(path) as src:
        by, bx = src.block_shapes[0]
        return {(i, j) for i in range(-(-src.height // by)) for j in range(-(-src.width // bx))
                if src.get_tag_item(f"BLOCK_OFFSET_{j}_{i}", "TIFF", bidx=1)}


@pytest.mark.parametrize("name, model, n_units", [("patches", "smrf", 2), ("corridor", "lowest", 3)])
def test_units_equal_the_whole_grid_on_every_cell(files, name, model, n_units):
    whole, units = files / f"{name}_whole", files / f"{name}_units"
    rw = classify_tool(files / f"{name}.las", files / f"{model}.npz", whole, units=False)
    ru = classify_tool(files / f"{name}.las", files / f"{model}.npz", units, units=True)
    assert ru["units"] >= n_units and ru["work_cells"] < ru["cells"]
    c0, g0, n0, _ = read_class_raster(whole / "classes.tif")
    c1, g1, n1, _ = read_class_raster(units / "classes.tif")
    assert g0 == g1 and n0 == n1
    np.testing.assert_array_equal(c1, c0)  # every cell, the unclassified ones too
    assert (c0 >= 0).sum() > 20_000
    p0, _, _ = read_probability_raster(whole / "probabilities.tif")
    p1, _, _ = read_probability_raster(units / "probabilities.tif")
    np.testing.assert_array_equal(p1, p0)  # NaN where unknown, in both
    assert (ru["class_cells"], ru["unclassified_cells"]) == (rw["class_cells"], rw["unclassified_cells"])
    # the DTM and the geometry layer are stored in the occupied blocks only, equal to the whole grid there
    # near the points (roughness within the rounding of its running sums); further than the ground
    # filter's reach from any point the DTM is a gap fill, which depends on the extent (as for batch tiles)
    d0, _, _ = read_raster(whole / "dtm.tif")
    d1, _, _ = read_raster(units / "dtm.tif")
    stored = ~np.isnan(d1)
    assert stored.mean() < 0.7 and (stored | (c0 < 0)).all()
    b0, _, names, _, _ = read_geometry_raster(whole / "geometry.tif")
    b1, _, names1, _, _ = read_geometry_raster(units / "geometry.tif")
    assert names1 == names and names[0] == "count"
    near = ndimage.distance_transform_edt(b0[..., 0] == 0) * 0.3 <= 3.0  # within 3 m of a point
    assert near.sum() > 20_000 and stored[near].all()
    np.testing.assert_array_equal(d1[near], d0[near])
    # "last" is NaN on a grid whose points are all single returns (features.terrain): so on a unit of
    # the corridor's open ground, where the whole grid has it; equal wherever the unit has it
    last = names.index("last")
    other = [i for i in range(len(names)) if i != last]
    np.testing.assert_allclose(b1[near][:, other], b0[near][:, other], rtol=0, atol=1e-6)
    has_last = near & ~np.isnan(b1[..., last])
    assert has_last.sum() > 0.2 * near.sum()
    np.testing.assert_array_equal(b1[..., last][has_last], b0[..., last][has_last])
    np.testing.assert_array_equal(b1[stored][:, 0], b0[stored][:, 0])  # the counts: every stored cell
    assert np.isnan(b1[~stored]).all()
    # the sparse rasters hold no tile outside the occupied blocks
    occupied = _stored_blocks(units / "dtm.tif")
    assert len(occupied) < 0.7 * (-(-g0.rows // 256)) * (-(-g0.cols // 256))
    assert _stored_blocks(units / "classes.tif") <= occupied
    assert (units / "classes.png").stat().st_size > 1000


def test_patches_km_apart_run_by_units_where_the_whole_grid_is_refused(files, capsys):
    """Two 50 m patches 5 km apart: the whole grid (284 M cells for 0.1 M points) is refused in one line;
    the automatic choice classifies them as two units."""
    out = files / "far_out"
    assert main(["classify", str(files / "far.las"), "--model", str(files / "smrf.npz"), "--out", str(out),
                 "-q"]) == 0
    cls, grid, _, _ = read_class_raster(out / "classes.tif")
    assert grid.size > 250_000_000
    assert (cls >= 0).sum() > 40_000
    assert len(_stored_blocks(out / "classes.tif")) <= 2 * 4  # a 50 m patch touches at most 2 x 2 blocks
    # internal overviews from the stored tiles (tests/test_sparse_overviews.py): the x2 level of the classes
    # is the nearest (top-left) decimation of the full resolution around each stored block
    for tif in sorted(out.glob("*.tif")):
        with rasterio.open(tif) as src:  # geometry.tif has none, as the dense one
            want = [] if tif.name == "geometry.tif" else overview_factors((src.height, src.width))
            assert src.overviews(1) == want, tif.name
    with rasterio.open(out / "classes.tif") as src, rasterio.open(out / "classes.tif", overview_level=0) as ov:
        for i, j in _stored_blocks(out / "classes.tif"):
            r0, c0 = (i // 2) * 512, (j // 2) * 512
            h, w = min(512, src.height - r0), min(512, src.width - c0)
            full = src.read(1, window=Window(c0, r0, w, h))
            np.testing.assert_array_equal(ov.read(1, window=Window(c0 // 2, r0 // 2, -(-w // 2), -(-h // 2))),
                                          full[::2, ::2])
    with pytest.raises(ResourceError) as err:
        classify_tool(files / "far.las", files / "smrf.npz", files / "far_whole", units=False)
    assert "crop the file" in str(err.value) and "\n" not in str(err.value)


def test_a_unit_larger_than_memory_is_refused_in_one_line_before_any_output(files, monkeypatch, capsys):
    # far.las goes by units; with 20 MB even its smallest unit (one block and its halo) does not fit
    monkeypatch.setenv("AERIALMAP_MEMORY", "20M")
    out = files / "tight"
    assert main(["classify", str(files / "far.las"), "--model", str(files / "smrf.npz"), "--out", str(out),
                 "-q"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and "available" in err[0], err
    assert not out.exists() or not any(out.iterdir())


def test_real_tiles_far_apart_with_the_built_in_model(shared_data, tmp_path):
    """Two real LiDAR HD tiles (50 m), the second moved 300 m north-east, classified with the built-in
    model (default smrf ground, a 99 m halo): by units as on the whole grid."""
    from aerialmap.io.pointcloud import read_points

    d = shared_data("lidar", "ign_tiles")
    a = read_points(d / "test_data_77050_627755_LA93_IGN69.laz")
    b = read_points(d / "test_data_77055_627760_LA93_IGN69.laz")
    names = [n for n in FIELDS if getattr(a, n) is not None]
    kw = {n: np.concatenate([getattr(a, n), getattr(b, n) + (300.0 if n in ("x", "y") else 0)]) for n in names}
    write_las(tmp_path / "two.las", PointCloud(crs=a.crs, **kw))
    ru = classify_tool(tmp_path / "two.las", "lidarhd", tmp_path / "units", units=True, geometry=False,
                       preview=False)
    classify_tool(tmp_path / "two.las", "lidarhd", tmp_path / "whole", units=False, geometry=False, preview=False)
    assert ru["units"] == 2 and ru["work_cells"] < ru["cells"]
    c0 = read_class_raster(tmp_path / "whole" / "classes.tif")[0]
    c1 = read_class_raster(tmp_path / "units" / "classes.tif")[0]
    np.testing.assert_array_equal(c1, c0)
    assert (c0 >= 0).sum() > 40_000
    p0 = read_probability_raster(tmp_path / "whole" / "probabilities.tif")[0]
    p1 = read_probability_raster(tmp_path / "units" / "probabilities.tif")[0]
    np.testing.assert_array_equal(p1, p0)
    d0, d1 = (read_raster(tmp_path / k / "dtm.tif")[0] for k in ("whole", "units"))
    np.testing.assert_array_equal(d1[c0 >= 0], d0[c0 >= 0])


def test_classes_from_file_by_units_equal_the_whole_grid(files):
    """No model: the points' own ASPRS classes (default smrf ground, its 145.5 m halo), by units as on the
    whole grid."""
    whole, units = files / "file_whole", files / "file_units"
    rw = classify_tool(files / "patches_wide.las", None, whole, classes_from_file=True, class_list="default",
                       units=False)
    ru = classify_tool(files / "patches_wide.las", None, units, classes_from_file=True, class_list="default",
                       units=True)
    assert ru["units"] == 2 and ru["work_cells"] < ru["cells"] and not (units / "probabilities.tif").exists()
    c0, g0, n0, m0 = read_class_raster(whole / "classes.tif")
    c1, g1, n1, m1 = read_class_raster(units / "classes.tif")
    assert g1 == g0 and n1 == n0 == ["road", "grass", "tree", "building"] and m1["tags"] == m0["tags"]
    np.testing.assert_array_equal(c1, c0)
    assert (c0 >= 0).sum() > 20_000
    assert (ru["class_cells"], ru["unclassified_cells"]) == (rw["class_cells"], rw["unclassified_cells"])
    d0, d1 = (read_raster(d / "dtm.tif")[0] for d in (whole, units))
    np.testing.assert_array_equal(d1[c0 >= 0], d0[c0 >= 0])


def test_a_dense_file_keeps_the_whole_grid_and_its_bytes(files, tmp_path, monkeypatch):
    """Whatever its size, a file whose points cover its box goes the whole-grid way: the same bytes as
    with units=False (here with the size threshold lowered to every grid)."""
    import aerialmap.jobs.classify as job

    las = write_las(tmp_path / "dense.las", make_survey(SurveyConfig(size_m=(40.0, 40.0), seed=5)).cloud)
    monkeypatch.setattr(job, "UNITS_MIN_CELLS", 0)
    from aerialmap.io.pointcloud import read_points

    assert job.unit_plan(read_points(las), cell_size=0.3, halo_m=61.8, reach=2) is None
    auto = classify_tool(las, files / "smrf.npz", tmp_path / "auto")
    fixed = classify_tool(las, files / "smrf.npz", tmp_path / "fixed", units=False)
    assert "units" not in auto and auto == {k: v.replace("fixed", "auto") if isinstance(v, str) else v
                                            for k, v in fixed.items()}
    for name in ("classes.tif", "probabilities.tif", "dtm.tif", "geometry.tif", "classes.png"):
        assert (tmp_path / "auto" / name).read_bytes() == (tmp_path / "fixed" / name).read_bytes(), name
