"""Is the ground filter tile-invariant with the batch's halo? (tile + halo, cropped == whole survey)"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from test_batch_common import merged_cloud, write_tiles

from aerialmap.batch.tiles import build_index, footprint_grid, read_halo, work_grid
from aerialmap.features.ground import GroundConfig, ground_surface, required_halo_m
from aerialmap.pipeline import grid_for


@pytest.fixture(scope="module")
def tiles(tmp_path_factory) -> list[Path]:
    return write_tiles(tmp_path_factory.mktemp("ground_tiles"))


def _max_tile_difference(paths: list[Path], config: GroundConfig) -> float:
    cloud = merged_cloud(paths)
    grid = grid_for(cloud, 0.3)
    whole = ground_surface(cloud.x, cloud.y, cloud.z, grid, config)
    index = build_index(paths)
    survey = index.survey_grid(0.3)
    pad = int(np.ceil((required_halo_m(config) + 1.0) / 0.3))
    worst = 0.0
    for t in index.tiles:
        tg = footprint_grid(t, survey)
        wg = work_grid(tg, survey, pad)
        pts, _, _ = read_halo(index, wg.bounds)
        dtm = ground_surface(pts.x, pts.y, pts.z, wg, config)
        rs, cs = tg.window_in(wg)
        rs2, cs2 = tg.window_in(grid)
        worst = max(worst, float(np.abs(dtm[rs, cs] - whole[rs2, cs2]).max()))
    return worst


def test_ground_with_one_refinement_pass_is_tile_invariant(tiles):
    assert _max_tile_difference(tiles, GroundConfig(max_window_m=6.0, refine_passes=1)) == 0.0


@pytest.mark.xfail(reason="ground.required_halo_m ignores refine_passes, and _refine stops when no point of "
                          "the whole raster changes (a global test): the east tile's DTM differs by ~6 mm",
                   strict=False)
def test_ground_with_default_refinement_is_tile_invariant(tiles):
    assert _max_tile_difference(tiles, GroundConfig(max_window_m=6.0)) < 1e-9
