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


@pytest.mark.parametrize("config", [GroundConfig(max_window_m=6.0), GroundConfig(method="lowest")],
                         ids=["smrf", "lowest"])
def test_ground_on_tile_with_halo_equals_whole_survey(tiles, config):
    # with refinement passes the halo must count them and the passes must not stop on a whole-raster
    # test; both were found by this test and fixed in aerialmap.features.ground
    assert _max_tile_difference(tiles, config) == 0.0
