"""GeoTIFF outputs read back with rasterio (and ``rio info``): georeferencing, nodata, style, COG layout."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import rasterio
from affine import Affine

from aerialmap.grid import Grid
from aerialmap.io.raster import (
    CLASS_NODATA,
    COST_IMPASSABLE_ON_DISK,
    COST_NODATA,
    read_class_raster,
    read_cost_raster,
    read_probability_raster,
    write_class_raster,
    write_cost_raster,
    write_probability_raster,
)

NAMES = ["road", "grass", "tree", "building"]
COLORS = ["#8c8c8c", "#9be36b", "#1f7a2e", "#d4472f"]
CRS = "EPSG:2154"


@pytest.fixture(scope="module")
def big_grid() -> Grid:
    # a Lambert-93 tile of 1100 x 1030 cells of 0.3 m: large enough for internal overviews
    return Grid(2_100_000, 21_700_000, 1100, 1030, 0.3, CRS)


@pytest.fixture(scope="module")
def classes(big_grid) -> np.ndarray:
    return np.random.default_rng(0).integers(-1, 4, big_grid.shape)


@pytest.fixture(scope="module")
def class_tif(tmp_path_factory, big_grid, classes) -> Path:
    path = tmp_path_factory.mktemp("tif") / "classes.tif"
    write_class_raster(path, classes, big_grid, NAMES, COLORS)
    return path


def test_class_raster_georeferencing(class_tif, big_grid):
    with rasterio.open(class_tif) as src:
        assert src.crs.to_epsg() == 2154
        assert src.transform == Affine(0.3, 0, 2_100_000 * 0.3, 0, -0.3, 21_700_001 * 0.3)
        assert src.transform == big_grid.transform
        assert (src.height, src.width) == big_grid.shape
        assert src.bounds == pytest.approx(big_grid.bounds)


def test_class_raster_values_nodata_style_and_names(class_tif, classes):
    with rasterio.open(class_tif) as src:
        assert src.dtypes == ("uint8",)
        assert src.nodata == CLASS_NODATA
        data = src.read(1)
        np.testing.assert_array_equal(data, np.where(classes < 0, CLASS_NODATA, classes))
        cmap = src.colormap(1)
        assert src.colorinterp[0] == rasterio.enums.ColorInterp.palette
        assert cmap[0] == (0x8C, 0x8C, 0x8C, 255) and cmap[3] == (0xD4, 0x47, 0x2F, 255)
        assert cmap[CLASS_NODATA][3] == 0  # transparent
        tags = src.tags()
        assert tags["classes"] == "road,grass,tree,building"
        assert [tags[f"class_{i}"] for i in range(4)] == NAMES
        assert src.descriptions == ("class",)
    back, grid, names, _ = read_class_raster(class_tif)
    np.testing.assert_array_equal(back, classes)
    assert names == NAMES and grid.cell_size == 0.3


def test_rasters_are_cloud_optimised(class_tif):
    with rasterio.open(class_tif) as src:
        assert src.tags(ns="IMAGE_STRUCTURE")["LAYOUT"] == "COG"
        assert src.compression == rasterio.enums.Compression.deflate
        assert src.profile["tiled"] and src.block_shapes == [(256, 256)]
        assert src.overviews(1) == [2, 4, 8]
        # nearest-neighbour overviews of classes keep class codes (no averaged, meaningless codes)
        ov = src.read(1, out_shape=(src.height // 8, src.width // 8))
        assert set(np.unique(ov)) <= {0, 1, 2, 3, CLASS_NODATA}


def test_cost_raster_on_disk_conventions(tmp_path, big_grid):
    rng = np.random.default_rng(1)
    cost = rng.uniform(40, 180, big_grid.shape)
    cost[rng.random(big_grid.shape) < 0.1] = np.inf
    cost[rng.random(big_grid.shape) < 0.05] = np.nan
    path = write_cost_raster(tmp_path / "cost.tif", cost, big_grid, tags={"vehicle": "ugv"})
    with rasterio.open(path) as src:
        assert src.dtypes == ("float32",) and src.crs.to_epsg() == 2154
        assert src.transform == big_grid.transform
        assert src.nodata == COST_NODATA
        raw = src.read(1)
        np.testing.assert_array_equal(raw == COST_IMPASSABLE_ON_DISK, np.isposinf(cost))
        np.testing.assert_array_equal(raw == COST_NODATA, np.isnan(cost))
        assert src.read_masks(1)[np.isnan(cost)].max() == 0  # nodata masked, impassable is not
        assert src.read_masks(1)[np.isposinf(cost)].min() == 255
        tags = src.tags()
        assert tags["impassable_value"] == "-1.0" and tags["vehicle"] == "ugv"
        assert src.overviews(1) == [2, 4, 8]
    back, grid, meta = read_cost_raster(path)
    assert grid == big_grid.with_crs(grid.crs) and back.dtype == np.float64
    np.testing.assert_array_equal(np.isposinf(back), np.isposinf(cost))
    np.testing.assert_array_equal(np.isnan(back), np.isnan(cost))
    fin = np.isfinite(cost)
    np.testing.assert_array_equal(back[fin], cost[fin].astype(np.float32))


def test_negative_costs_are_refused(tmp_path):
    g = Grid(0, 10, 2, 2, 1.0, CRS)
    with pytest.raises(ValueError, match="negative costs"):
        write_cost_raster(tmp_path / "c.tif", np.array([[1.0, -3.0], [1, 1]]), g)
    assert list(tmp_path.iterdir()) == []


def test_probability_raster_round_trip(tmp_path):
    g = Grid(100, 400, 30, 20, 0.5, CRS)
    prob = np.random.default_rng(2).dirichlet(np.ones(4), size=g.shape)
    prob[3, 4] = np.nan
    path = write_probability_raster(tmp_path / "p.tif", prob, g, NAMES)
    with rasterio.open(path) as src:
        assert src.count == 4 and src.descriptions == tuple(NAMES) and src.dtypes[0] == "float32"
    back, grid, names = read_probability_raster(path)
    assert names == NAMES and back.shape == (30, 20, 4) and grid.transform == g.transform
    np.testing.assert_allclose(back, prob.astype(np.float32), equal_nan=True)


class _Unserialisable:
    pass


def test_failed_write_leaves_no_file_and_no_temp_file(tmp_path, big_grid, classes):
    out = tmp_path / "classes.tif"
    with pytest.raises(TypeError):
        # the tags are written after the pixels: the failure happens mid-write
        write_class_raster(out, classes, big_grid, NAMES, COLORS, tags={"bad": _Unserialisable()})
    assert list(tmp_path.iterdir()) == []


def test_failed_overwrite_keeps_the_previous_file(tmp_path):
    g = Grid(0, 10, 4, 4, 1.0, CRS)
    out = write_cost_raster(tmp_path / "cost.tif", np.full(g.shape, 5.0), g)
    before = out.read_bytes()
    with pytest.raises(TypeError):
        write_cost_raster(out, np.full(g.shape, 7.0), g, tags={"bad": _Unserialisable()})
    assert out.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["cost.tif"]


def test_rio_info_shows_georeferenced_styled_raster(class_tif):
    rio = Path(sys.executable).with_name("rio")
    if not rio.exists():
        pytest.skip("rio command line not installed beside the interpreter")
    info = json.loads(subprocess.run([str(rio), "info", str(class_tif)], check=True, capture_output=True,
                                     text=True, timeout=60).stdout)
    assert info["crs"] == "EPSG:2154"
    assert info["nodata"] == CLASS_NODATA and info["dtype"] == "uint8"
    assert info["colorinterp"] == ["palette"]
    assert info["res"] == [0.3, 0.3] and info["tiled"] is True and info["compress"] == "deflate"
