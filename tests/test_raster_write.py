"""The cloud-optimised writers of io.raster: the probability raster written from its (rows, cols, K) layout
(no band-major copy) is the same file as the band-major write, and windowed_io's block cache has the size
it names."""

import ctypes
import filecmp

import numpy as np
import pytest
import rasterio

from aerialmap.errors import InputError
from aerialmap.grid import Grid
from aerialmap.io.raster import (
    WINDOWED_CACHE_MB,
    _loaded_libgdal,
    read_probability_raster,
    windowed_io,
    write_probability_raster,
    write_raster,
)

NAMES = ["ground", "tree", "building"]


def _probs(rows, cols, seed=5):
    rng = np.random.default_rng(seed)
    p = rng.dirichlet(np.ones(len(NAMES)), (rows, cols)).astype(np.float32)
    p[rng.random((rows, cols)) < 0.1] = np.nan  # invalid cells
    return p


@pytest.mark.parametrize("shape", [(600, 300), (256, 513), (37, 20)])
def test_probabilities_from_their_cell_layout_are_the_band_major_file(tmp_path, shape):
    # 600 rows: three strips of 256 rows, the last partial; 37 rows: one strip smaller than a block
    grid = Grid(col0=100, row0=5000, rows=shape[0], cols=shape[1], cell_size=0.5, crs="EPSG:32631")
    p = _probs(*shape)
    new = write_probability_raster(tmp_path / "new.tif", p, grid, NAMES, tags={"source": "x.laz"})
    t = {"classes": ",".join(NAMES), "units": "probability", "source": "x.laz"}
    old = write_raster(tmp_path / "old.tif", np.ascontiguousarray(np.moveaxis(p, -1, 0)), grid,
                       nodata=float("nan"), tags=t, resampling="average", description=NAMES)
    assert filecmp.cmp(new, old, shallow=False)  # the same bytes: pixels, overviews, tags, layout
    back, g, names = read_probability_raster(new)
    assert names == NAMES and g.shape == grid.shape
    np.testing.assert_array_equal(back, p.astype(np.float64))
    with rasterio.open(new) as src:
        assert src.tags(ns="IMAGE_STRUCTURE")["LAYOUT"] == "COG"
        assert src.overviews(1) == {(600, 300): [2, 4], (256, 513): [2, 4], (37, 20): []}[shape]


def test_probabilities_of_a_crop_view_and_a_wrong_shape(tmp_path):
    grid = Grid(col0=0, row0=400, rows=300, cols=200, cell_size=1.0, crs="EPSG:32631")
    p = _probs(320, 260)
    view = p[10:310, 30:230]  # not contiguous: a batch tile's crop
    write_probability_raster(tmp_path / "crop.tif", view, grid, NAMES)
    back, _, _ = read_probability_raster(tmp_path / "crop.tif")
    np.testing.assert_array_equal(back, view.astype(np.float64))
    with pytest.raises(InputError, match="does not match grid shape"):
        write_raster(tmp_path / "bad.tif", p, grid, bands_last=True)


def test_windowed_io_sets_a_block_cache_of_that_many_megabytes():
    lib = _loaded_libgdal()
    if lib is None:
        pytest.skip("GDAL's library not found by ctypes")
    lib.GDALGetCacheMax64.restype = ctypes.c_int64
    before = lib.GDALGetCacheMax64()
    with windowed_io():
        # rasterio hands an integer to GDALSetCacheMax64, which counts bytes (64 was a 64-byte cache)
        assert lib.GDALGetCacheMax64() == WINDOWED_CACHE_MB << 20
    assert lib.GDALGetCacheMax64() == before
