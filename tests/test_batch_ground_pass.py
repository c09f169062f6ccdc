"""The survey's ground pass: point stores, ground blocks and the DTM a tile takes from them."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from test_batch_common import merged_cloud, write_tiles

from aerialmap.batch.tiles import (
    build_index,
    footprint_grid,
    read_halo,
    read_halo_stores,
    store_key,
    work_grid,
    write_store,
)
from aerialmap.batch.tilework import (
    GroundTask,
    ground_cells,
    run_ground,
    tile_dtm,
)
from aerialmap.features.ground import GroundConfig, ground_model, ground_surface, required_halo_m, resample_to
from aerialmap.grid import Grid
from aerialmap.pipeline import grid_for

CONFIG = GroundConfig(max_window_m=4.0, refine_passes=2)


@pytest.fixture(scope="module")
def survey(tmp_path_factory):
    d = tmp_path_factory.mktemp("ground_pass")
    paths = write_tiles(d / "tiles")
    index = build_index(paths)
    stores = {}
    for t in index.tiles:
        key = store_key(t, index.crs, 0.3)
        write_store(t, d / "stores" / t.name, crs=index.crs, cell_size=0.3, key=key)
        stores[t.name] = (str(d / "stores" / t.name), key)
    return d, paths, index, stores


def test_store_reads_what_the_files_hold(survey):
    d, paths, index, stores = survey
    g = index.survey_grid(0.3)
    for sub in (g, Grid(g.col0 + 37, g.row0 - 11, 51, 90, 0.3, g.crs), Grid(g.col0 + 200, g.row0, 3, 1, 0.3)):
        a, used_a, _ = read_halo(index, sub.bounds)
        b, used_b, problems = read_halo_stores(index, sub, stores)
        assert not problems and sorted(used_a) == sorted(used_b)
        inside = sub.contains_point(a.x, a.y)
        # the same points (the store orders them by bucket, each cell's points in file order)
        ka = np.lexsort((a.z[inside], a.y[inside], a.x[inside]))
        kb = np.lexsort((b.z, b.y, b.x))
        assert len(b) == int(inside.sum())
        for f in ("x", "y", "z", "intensity", "return_number", "classification"):
            np.testing.assert_array_equal(getattr(a, f)[inside][ka], getattr(b, f)[kb])
        cells_a = sub.flat_index(a.x[inside], a.y[inside])
        cells_b = sub.flat_index(b.x, b.y)
        for c in np.unique(cells_a)[:50]:  # within a cell, the file's order
            np.testing.assert_array_equal(a.z[inside][cells_a == c], b.z[cells_b == c])


def test_a_store_holds_the_points_by_bucket_in_file_order(survey):
    """A store's layout against numpy: its points are the file's reordered by a stable argsort of their
    bucket (row from the north, then column), and ``start`` gives each bucket's first point."""
    import json

    from aerialmap.batch.tiles import STORE_FILE, STORE_SIDECAR, _bucket_indices
    from aerialmap.io.pointcloud import read_points

    d, paths, index, stores = survey
    for t in index.tiles:
        folder = Path(stores[t.name][0])
        doc = json.loads((folder / STORE_SIDECAR).read_text())
        raw = np.memmap(folder / STORE_FILE, dtype=np.uint8, mode="r")

        def field(name, doc=doc, raw=raw):
            dtype, shape, offset = doc["layout"][name]
            n = int(np.prod(shape)) * np.dtype(dtype).itemsize
            return np.asarray(raw[offset:offset + n].view(dtype).reshape(shape))

        c = read_points(t.path)
        br, bc = _bucket_indices(c.x, c.y, 0.3)
        flat = (doc["bucket_row_top"] - br) * doc["bucket_cols"] + (bc - doc["bucket_col0"])
        order = np.argsort(flat, kind="stable")
        n_buckets = doc["bucket_rows"] * doc["bucket_cols"]
        np.testing.assert_array_equal(field("start"), np.searchsorted(flat[order], np.arange(n_buckets + 1)))
        for f in ("x", "y", "z", "intensity", "classification"):
            np.testing.assert_array_equal(field(f), getattr(c, f)[order])


def test_a_store_wholly_inside_the_grid_is_read_whole(survey):
    # the store's own bounds say every point is inside: the same points in the same order as the cell
    # test gives them, and the halo read copies them (its arrays are the caller's to change)
    import json

    from aerialmap.batch.tiles import STORE_SIDECAR, _wholly_inside, read_store

    d, paths, index, stores = survey
    g = index.survey_grid(0.3)
    for folder, _key in stores.values():
        doc = json.loads((Path(folder) / STORE_SIDECAR).read_text())
        for grid, whole in ((g, True), (Grid(g.col0 + 37, g.row0 - 11, 51, 90, 0.3, g.crs), False)):
            assert _wholly_inside(doc, grid) == whole
            fast = read_store(Path(folder), doc, grid, views=True)
            slow = read_store(Path(folder), doc, grid)
            for f in ("x", "y", "z", "intensity", "rgb", "return_number", "number_of_returns", "classification"):
                u, v = getattr(fast, f), getattr(slow, f)
                assert (u is None) == (v is None) and (u is None or (u.dtype == v.dtype and np.array_equal(u, v))), f
    one = build_index([paths[0]])  # one store, read whole: still a copy
    for ix in (index, one):
        cloud, _used, _problems = read_halo_stores(ix, ix.survey_grid(0.3), stores)
        assert len(cloud) == sum(t.count for t in ix.tiles) and cloud.x.flags.writeable and cloud.z.flags.writeable


def test_resample_from_a_crop_of_the_ground_raster_is_bit_identical(survey):
    d, paths, index, stores = survey
    cloud = merged_cloud(paths)
    grid = grid_for(cloud, 0.3)
    whole = ground_surface(cloud.x, cloud.y, cloud.z, grid, CONFIG)
    model = ground_model(cloud.x, cloud.y, cloud.z, CONFIG, extent=grid)
    np.testing.assert_array_equal(resample_to(model.dtm, model.grid, grid), whole)
    # from a crop of the ground raster with two cells around the target grid: the same bits
    sub = Grid(grid.col0 + 40, grid.row0 - 10, 60, 77, 0.3, grid.crs)
    need = ground_cells(sub, CONFIG.cell_size_m).clip(model.grid)
    rs, cs = need.window_in(model.grid)
    rs2, cs2 = sub.window_in(grid)
    np.testing.assert_array_equal(resample_to(model.dtm[rs, cs], need, sub), whole[rs2, cs2])


def test_tile_dtm_from_ground_blocks_equals_whole_survey(survey):
    d, paths, index, stores = survey
    cloud = merged_cloud(paths)
    grid = grid_for(cloud, 0.3)
    # sorted by cell, as a whole-survey classify hands its points to the ground model
    order = np.argsort(grid.flat_index(cloud.x, cloud.y), kind="stable")
    whole = ground_surface(cloud.x[order], cloud.y[order], cloud.z[order], grid, CONFIG)
    survey_grid = index.survey_grid(0.3)
    halo = int(np.ceil((required_halo_m(CONFIG) + 2 * CONFIG.cell_size_m + 1.0) / 0.3))
    # two blocks of two tiles; each tile's work grid with a 3 m halo takes its DTM from its block
    for b, names in enumerate((["tile_0", "tile_1"], ["tile_2", "tile_3"])):
        works = [work_grid(footprint_grid(index.by_name(n), survey_grid), survey_grid, 10) for n in names]
        union = works[0].union(works[1])
        keep = ground_cells(works[0], 1.5).union(ground_cells(works[1], 1.5))
        extent = union.pad(halo).clip(survey_grid)
        task = GroundTask(name=f"b{b}", tiles=tuple(index.touching(extent.bounds)), crs=index.crs,
                          extent=extent.to_dict(), keep=keep.to_dict(), config=CONFIG.model_dump(mode="json"),
                          stores=stores, out=str(d / f"ground_{b}.npy"))
        assert run_ground(task)["ok"]
        for wg in works:
            dtm, problems = tile_dtm({"file": task.out, "grid": ground_cells(wg, 1.5).to_dict()}, wg)
            rs, cs = wg.window_in(grid)
            assert not problems
            np.testing.assert_array_equal(dtm, whole[rs, cs])


def test_unreadable_tile_store_holds_the_error(tmp_path):
    paths = write_tiles(tmp_path / "tiles")
    data = Path(paths[1]).read_bytes()
    Path(paths[1]).write_bytes(data[: len(data) // 2])
    index = build_index(paths)
    t = index.by_name("tile_1")
    doc = write_store(t, tmp_path / "s", crs=index.crs, cell_size=0.3, key="k")
    assert doc["ok"] is False and "truncated" in doc["error"]
    stores = {t.name: (str(tmp_path / "s"), "k")}
    sub = footprint_grid(t, index.survey_grid(0.3))
    cloud, used, problems = read_halo_stores(build_index([paths[1]]), sub, stores)
    assert len(cloud) == 0 and "truncated" in problems["tile_1"]
