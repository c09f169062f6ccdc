"""The geometry layer and the safe cost policy on synthetic scenes with known walls, steps and canopy.

Points are built with numpy on a flat (or stepped) ground whose DTM is known, so every band has a
hand-computed value; the policy (:func:`aerialmap.cost.geometry_impassable`) is checked against the scene.
"""

from __future__ import annotations

import numpy as np
import pytest

from aerialmap.cost import VehicleProfile, cost_from_classes, geometry_impassable, load_vehicle
from aerialmap.errors import ConfigError, InputError
from aerialmap.features.terrain import HEIGHT_EDGES_M, TerrainLayer, terrain_from_points, terrain_layer
from aerialmap.grid import Grid
from aerialmap.io.raster import read_geometry_raster, write_geometry_raster

CELL = 0.3
NAMES = ["ground", "low_vegetation", "tree", "building", "water"]


def grid(rows=40, cols=40) -> Grid:
    return Grid(col0=0, row0=rows, rows=rows, cols=cols, cell_size=CELL, crs="EPSG:2154")


def cell_points(g: Grid, rows, cols, heights, dtm) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One point per (cell, height): at the cell centre (jittered inside it), ``height`` above the DTM."""
    rr, cc = np.meshgrid(np.asarray(rows), np.asarray(cols), indexing="ij")
    rr, cc = rr.ravel(), cc.ravel()
    xs, ys, zs = [], [], []
    rng = np.random.default_rng(len(rr))
    for h in heights:
        x, y = g.cell_to_world(rr, cc)
        x = x + rng.uniform(-0.1, 0.1, x.size)
        y = y + rng.uniform(-0.1, 0.1, y.size)
        xs.append(x), ys.append(y), zs.append(dtm[rr, cc] + h)
    return np.concatenate(xs), np.concatenate(ys), np.concatenate(zs)


def scene(parts, g: Grid, dtm) -> TerrainLayer:
    x = np.concatenate([p[0] for p in parts])
    y = np.concatenate([p[1] for p in parts])
    z = np.concatenate([p[2] for p in parts])
    return terrain_from_points(x, y, z, dtm, g)


def ground_everywhere(g: Grid, dtm, *, skip=None):
    keep = np.ones(g.shape, dtype=bool) if skip is None else ~skip
    rr, cc = np.nonzero(keep)
    out = [], [], []
    for h in (0.0, 0.02, -0.02):  # three ground returns per cell
        x, y = g.cell_to_world(rr, cc)
        out[0].append(x), out[1].append(y), out[2].append(dtm[rr, cc] + h)
    return tuple(np.concatenate(a) for a in out)


UGV = load_vehicle("ugv")


def test_bands_count_returns_by_height():
    g = grid(4, 4)
    dtm = np.zeros(g.shape)
    x, y, z = cell_points(g, [1], [2], [0.0, 0.25, 0.6, 2.5, 6.0], dtm)
    layer = terrain_from_points(x, y, z, dtm, g)
    assert layer.names[0] == "count" and layer.edges_m == HEIGHT_EDGES_M
    assert layer.count[1, 2] == 5 and layer.count.sum() == 5
    assert layer.ground_count[1, 2] == 1
    assert layer.band("above_0.2")[1, 2] == 4 and layer.band("above_0.5")[1, 2] == 3
    assert layer.band("above_3")[1, 2] == 1 and layer.band("above_5")[1, 2] == 1
    assert layer.between(0.2, 1.0)[1, 2] == 2  # 0.25 and 0.6
    assert layer.top[1, 2] == pytest.approx(6.0) and np.isnan(layer.top[0, 0])
    # returns above ground level lying 1 m or more below the top: 0.25, 0.6 and 2.5 under 6.0
    assert layer.deep[1, 2] == 3
    assert (layer.step == 0).all() and (layer.slope == 0).all() and (layer.roughness == 0).all()


def test_sorted_and_unsorted_points_give_the_same_layer():
    from aerialmap.features._pca_kernels import counting_sort
    from aerialmap.features.ground import height_above_ground

    g = grid(10, 12)
    rng = np.random.default_rng(3)
    x = rng.uniform(g.xmin, g.xmax, 500)
    y = rng.uniform(g.ymin, g.ymax, 500)
    z = rng.uniform(-0.1, 4, 500)
    dtm = rng.normal(0, 0.05, g.shape)
    a = terrain_from_points(x, y, z, dtm, g)
    order, start = counting_sort(g.flat_index(x, y), g.size)
    hag = height_above_ground(x[order], y[order], z[order], dtm, g, dtype=np.float32)
    b = terrain_layer(hag, start, dtm, g)
    np.testing.assert_array_equal(a.bands, b.bands)
    assert a.count.sum() == 500


def test_step_and_slope_of_a_kerb_and_a_ramp():
    g = grid(6, 10)
    dtm = np.zeros(g.shape)
    dtm[:, 5:] = 0.4  # a 0.4 m kerb between columns 4 and 5
    layer = terrain_from_points(*ground_everywhere(g, dtm), dtm, g)
    assert layer.step[:, 4] == pytest.approx(0.4) and layer.step[:, 5] == pytest.approx(0.4)
    assert (layer.step[:, :4] == 0).all() and (layer.step[:, 6:] == 0).all()
    ramp = np.tile(np.arange(10) * CELL * np.tan(np.radians(20)), (6, 1))
    assert terrain_from_points(*ground_everywhere(g, ramp), ramp, g).slope[3, 5] == pytest.approx(20, abs=1e-4)


def _cost(layer, classes=None, profile=UGV):
    c = np.zeros(layer.grid.shape, dtype=np.int16) if classes is None else classes
    return cost_from_classes(c, NAMES, profile, cell_size=CELL, geometry=layer)


def test_kerb_the_ugv_cannot_climb_is_impassable():
    g = grid(20, 20)
    dtm = np.zeros(g.shape)
    dtm[:, 10:] = 0.4
    layer = terrain_from_points(*ground_everywhere(g, dtm), dtm, g)
    why = geometry_impassable(layer, UGV, reasons=True)
    assert why["step"][:, 9:11].all() and why["step"].sum() == 2 * 20
    cost = _cost(layer)
    assert np.isinf(cost[:, 9:11]).all()
    assert np.isfinite(cost[:, :8]).all() and np.isfinite(cost[:, 12:]).all()  # inflated by 1 cell (0.35 m)
    # a 0.4 m step within 0.3 m is also a 34 degree slope: a vehicle that climbs both passes
    assert why["slope"][:, 9:11].all()
    tall = UGV.model_copy(update={"max_step_m": 0.5, "max_slope_deg": 40})
    assert np.isfinite(_cost(layer, profile=tall)).all()


def test_canopy_with_ground_beneath_passes_at_the_tree_price():
    g = grid(30, 30)
    dtm = np.zeros(g.shape)
    crown = np.zeros(g.shape, dtype=bool)
    crown[10:20, 10:20] = True
    rr, cc = np.nonzero(crown)
    parts = [ground_everywhere(g, dtm, skip=crown)]
    # beneath the crown one cell in three keeps a ground return; crown returns from 3 to 5 m, a few branches
    keep = (rr + cc) % 3 == 0
    parts.append(_pts(g, rr[keep], cc[keep], 0.0, dtm))
    for h in (3.2, 3.8, 4.5):
        parts.append(_pts(g, rr, cc, h, dtm))
    parts.append(_pts(g, rr[~keep][::4], cc[~keep][::4], 2.0, dtm))
    layer = scene(parts, g, dtm)
    classes = np.zeros(g.shape, dtype=np.int16)
    classes[crown] = NAMES.index("tree")
    cost = _cost(layer, classes)
    assert not geometry_impassable(layer, UGV)[crown].any()
    assert (cost[crown] == 180).all()


def _pts(g, rr, cc, h, dtm):
    x, y = g.cell_to_world(rr, cc)
    return x, y, dtm[rr, cc] + h


def test_roof_without_returns_beneath_blocks_even_classed_as_ground():
    g = grid(30, 30)
    dtm = np.zeros(g.shape)
    roof = np.zeros(g.shape, dtype=bool)
    roof[8:22, 8:22] = True
    rr, cc = np.nonzero(roof)
    parts = [ground_everywhere(g, dtm, skip=roof)]
    for h in (4.0, 4.05, 4.1):
        parts.append(_pts(g, rr, cc, h, dtm))
    layer = scene(parts, g, dtm)
    why = geometry_impassable(layer, UGV, reasons=True)
    # the roof rule needs no ground return in the 5 x 5 window: all but the two outer rings of the roof
    assert why["roof"][10:20, 10:20].all() and not why["roof"][~roof].any()
    cost = _cost(layer)  # every cell classed as ground
    assert np.isinf(cost[10:20, 10:20]).all()
    # the same cells under canopy-like returns (deep returns beneath the top) are not a roof
    parts.append(_pts(g, rr, cc, 2.0, dtm))
    assert not geometry_impassable(scene(parts, g, dtm), UGV, reasons=True)["roof"].any()


def test_fence_one_cell_wide_blocks():
    g = grid(20, 20)
    dtm = np.zeros(g.shape)
    parts = [ground_everywhere(g, dtm)]
    rows = np.arange(20)
    for h in (0.3, 0.6, 0.8, 1.2):  # wire mesh: returns at all heights, ground seen on both sides
        parts.append(_pts(g, rows, np.full(20, 10), h, dtm))
    layer = scene(parts, g, dtm)
    why = geometry_impassable(layer, UGV, reasons=True)
    assert why["obstacle"][:, 10].all() and why["obstacle"].sum() == 20
    cost = _cost(layer)
    assert np.isinf(cost[:, 10]).all()
    from aerialmap.errors import NoPathFound
    from aerialmap.plan.registry import get_planner

    with pytest.raises(NoPathFound):
        get_planner("dstar")(cost, (10, 2), (10, 17), cell_size=CELL)


def test_single_noise_return_and_grass_do_not_block():
    g = grid(20, 20)
    dtm = np.zeros(g.shape)
    parts = [ground_everywhere(g, dtm)]
    parts.append(_pts(g, np.array([10]), np.array([10]), 0.7, dtm))  # one return in the band
    rr, cc = np.nonzero(np.ones((20, 20), dtype=bool))
    parts.append(_pts(g, rr[: 200], cc[: 200], 0.3, dtm))  # grass blades above the clearance, ground between
    layer = scene(parts, g, dtm)
    assert not geometry_impassable(layer, UGV).any()
    assert np.isfinite(_cost(layer)).all()
    # two more returns beside the noise one make an obstacle (three in its 3 x 3 window)
    parts.append(_pts(g, np.array([10, 11]), np.array([11, 10]), 0.7, dtm))
    assert geometry_impassable(scene(parts, g, dtm), UGV)[10, 10]


def test_low_solid_obstacle_without_ground_seen_blocks():
    # a 0.3 m block (a low wall, a rock): returns in the grass band, the ground hidden under it
    g = grid(20, 20)
    dtm = np.zeros(g.shape)
    block = np.zeros(g.shape, dtype=bool)
    block[8:12, 8:12] = True
    rr, cc = np.nonzero(block)
    parts = [ground_everywhere(g, dtm, skip=block), _pts(g, rr, cc, 0.3, dtm), _pts(g, rr, cc, 0.32, dtm)]
    why = geometry_impassable(scene(parts, g, dtm), UGV, reasons=True)
    assert why["obstacle"][9:11, 9:11].all()


def test_obstacles_inflate_by_the_radius():
    g = grid(21, 21)
    dtm = np.zeros(g.shape)
    parts = [ground_everywhere(g, dtm)]
    for h in (0.4, 0.6, 0.7, 0.9):  # a post in the middle cell
        parts.append(_pts(g, np.array([10]), np.array([10]), h, dtm))
    layer = scene(parts, g, dtm)
    assert geometry_impassable(layer, UGV).sum() == 1
    for radius, n in ((0.0, 1), (0.35, 5), (0.6, 13)):  # disks of 1.17 and 2 cells
        cost = _cost(layer, profile=UGV.model_copy(update={"radius_m": radius}))
        assert np.isinf(cost).sum() == n


def test_unknown_policy_blocks_large_holes_and_crosses_narrow_gaps():
    classes = np.zeros((30, 30), dtype=np.int16)
    classes[5:15, 5:15] = -1  # a 3 m pond without returns
    classes[20:30, 20] = -1  # a one-cell gap
    classes[25, 25] = -1
    flat = UGV.model_copy(update={"radius_m": 0.0, "max_slope_deg": None})
    cost = cost_from_classes(classes, NAMES, flat, cell_size=CELL)
    assert np.isinf(cost[5:15, 5:15]).all()
    assert (cost[20:30, 20] == UGV.unknown_cost()).all() and cost[25, 25] == UGV.unknown_cost()
    assert np.isinf(cost).sum() == 100


def test_expected_cost_is_the_default_where_probabilities_exist():
    classes = np.zeros((2, 2), dtype=np.int16)
    p = np.zeros((2, 2, 5))
    p[..., 0], p[..., 2] = 0.5, 0.5  # half ground (40), half tree (180)
    flat = UGV.model_copy(update={"radius_m": 0.0, "max_slope_deg": None})
    cost = cost_from_classes(classes, NAMES, flat, cell_size=CELL, probabilities=p)
    assert np.allclose(cost, 110)
    argmax = flat.model_copy(update={"expected_cost": False})
    assert np.allclose(cost_from_classes(classes, NAMES, argmax, cell_size=CELL, probabilities=p), 40)


@pytest.mark.parametrize("bad, key", [({"clearance_m": -0.1}, "clearance_m"),
                                      ({"clearance_m": 0.5, "height_m": 0.4}, "height_m"),
                                      ({"height_m": 0}, "height_m"), ({"max_step_m": -1}, "max_step_m"),
                                      ({"obstacle_min_points": 0}, "obstacle_min_points"),
                                      ({"roof_window": 4}, "roof_window"),
                                      ({"unknown_max_gap_m": 0}, "unknown_max_gap_m")])
def test_impossible_profile_values_are_one_line_errors(tmp_path, bad, key):
    import yaml

    doc = {"name": "bad", "classes": {"ground": 40}, **bad}
    f = tmp_path / "bad.yaml"
    f.write_text(yaml.safe_dump(doc))
    with pytest.raises(ConfigError) as err:
        load_vehicle(f)
    msg = str(err.value)
    assert "\n" not in msg and key in msg


def test_old_profiles_load_with_defaults():
    p = VehicleProfile(name="old", classes={"ground": 40})
    assert p.clearance_m < p.height_m and p.max_step_m is None and p.unknown_max_gap_m is None
    assert p.expected_cost is None


def test_geometry_raster_round_trip(tmp_path):
    g = grid(7, 9)
    rng = np.random.default_rng(1)
    x, y, z = rng.uniform(0, 2.7, 300), rng.uniform(0, 2.1, 300), rng.uniform(0, 3, 300)
    layer = terrain_from_points(x, y, z, np.zeros(g.shape), g)
    path = write_geometry_raster(tmp_path / "geometry.tif", layer, tags={"source": "test"})
    bands, g2, names, edges, tags = read_geometry_raster(path)
    assert names == layer.names and edges == layer.edges_m and g2.shape == g.shape
    np.testing.assert_array_equal(bands, layer.bands)
    import rasterio

    with rasterio.open(path) as src:
        assert list(src.descriptions) == layer.names
    with pytest.raises(InputError, match="not a geometry raster"):
        from aerialmap.io.raster import write_raster

        write_raster(tmp_path / "other.tif", np.zeros(g.shape, dtype=np.float32), g)
        read_geometry_raster(tmp_path / "other.tif")


def test_last_band_counts_pulse_ends_and_single_return_data_gives_nan():
    g = grid(3, 3)
    dtm = np.zeros(g.shape)
    x, y, z = cell_points(g, [1], [1], [0.0, 2.0, 3.0, 4.0], dtm)
    rn = np.array([3, 1, 2, 1], dtype=np.uint8)
    nr = np.array([3, 3, 3, 1], dtype=np.uint8)  # a three-return pulse (ground last) and a single return
    layer = terrain_from_points(x, y, z, dtm, g, return_number=rn, number_of_returns=nr)
    assert layer.last[1, 1] == 1  # the single return at 4 m; the ground return is not above ground level
    assert np.isnan(terrain_from_points(x, y, z, dtm, g).last).all()
    ones = np.ones(4, dtype=np.uint8)
    assert np.isnan(terrain_from_points(x, y, z, dtm, g, return_number=ones, number_of_returns=ones).last).all()


def test_roof_with_superstructures_is_told_from_canopy_by_pulse_ends():
    """A roof with returns 2 m below its top (a higher roof part) is still solid: every pulse ends on it;
    a dense crown with the same heights splits its pulses."""
    g = grid(30, 30)
    dtm = np.zeros(g.shape)
    patch = np.zeros(g.shape, dtype=bool)
    patch[8:22, 8:22] = True
    rr, cc = np.nonzero(patch)
    ground = ground_everywhere(g, dtm, skip=patch)
    parts = [ground, _pts(g, rr, cc, 6.0, dtm), _pts(g, rr, cc, 4.0, dtm)]
    x, y, z = (np.concatenate([p[i] for p in parts]) for i in range(3))
    n_g, n_p = ground[0].size, rr.size
    # roof returns end their pulses (single returns); the survey has multi-return pulses elsewhere
    rn = np.concatenate([np.full(n_g, 2), np.ones(2 * n_p)]).astype(np.uint8)
    nr = np.concatenate([np.full(n_g, 2), np.ones(2 * n_p)]).astype(np.uint8)
    roof = terrain_from_points(x, y, z, dtm, g, return_number=rn, number_of_returns=nr)
    assert geometry_impassable(roof, UGV, reasons=True)["roof"][10:20, 10:20].all()
    # the same heights as first and second of three-return pulses (the third lost): canopy
    rn = np.concatenate([np.ones(n_g), np.ones(n_p), np.full(n_p, 2)]).astype(np.uint8)
    nr = np.concatenate([np.full(n_g, 2), np.full(2 * n_p, 3)]).astype(np.uint8)
    crown = terrain_from_points(x, y, z, dtm, g, return_number=rn, number_of_returns=nr)
    assert not geometry_impassable(crown, UGV, reasons=True)["roof"].any()


def test_zero_clearance_does_not_take_the_ground_for_an_obstacle():
    g = grid(10, 10)
    dtm = np.zeros(g.shape)
    layer = terrain_from_points(*ground_everywhere(g, dtm), dtm, g)
    flat = UGV.model_copy(update={"clearance_m": 0.0})
    assert not geometry_impassable(layer, flat).any()


@pytest.mark.parametrize("shape", [(1, 1), (1, 7), (6, 1), (2, 2), (37, 53)])
def test_roughness_is_the_reflected_3x3_mean_of_scipy(shape):
    """The departure from the 3 x 3 mean, edges reflected as ndimage.uniform_filter(mode="reflect") does;
    a hand-computed cell too."""
    from scipy import ndimage

    from aerialmap.features.terrain import roughness

    z = 100.0 + np.random.default_rng(sum(shape)).normal(0.0, 0.3, shape).cumsum(axis=-1)
    want = np.abs(z - ndimage.uniform_filter(z, size=3, mode="reflect"))
    np.testing.assert_allclose(roughness(z), want, rtol=0, atol=1e-9)
    if min(shape) >= 3:
        assert roughness(z)[1, 1] == pytest.approx(abs(z[1, 1] - z[0:3, 0:3].mean()), abs=1e-12)
        # a corner: the edge row and column repeated (d c b a | a b c d)
        corner = z[[0, 0, 1]][:, [0, 0, 1]]
        assert roughness(z)[0, 0] == pytest.approx(abs(z[0, 0] - corner.mean()), abs=1e-12)


def test_roughness_does_not_depend_on_where_the_grid_starts():
    """A window of the DTM computed alone gives the bits of the whole grid on its inner cells (a batch
    tile or work unit and the whole survey), and a missing cell spoils its 3 x 3 neighbours only."""
    from aerialmap.features.terrain import roughness

    rng = np.random.default_rng(11)
    z = 250.0 + rng.normal(0.0, 0.05, (120, 150)).cumsum(axis=0) + rng.normal(0.0, 0.05, (120, 150)).cumsum(axis=1)
    whole = roughness(z)
    for r0, c0, h, w in [(0, 0, 40, 40), (7, 13, 61, 90), (33, 101, 80, 49)]:
        part = roughness(z[r0:r0 + h, c0:c0 + w])
        np.testing.assert_array_equal(part[1:-1, 1:-1], whole[r0 + 1:r0 + h - 1, c0 + 1:c0 + w - 1])
    z[50, 60] = np.nan
    bad = np.isnan(roughness(z))
    assert bad.sum() == 9 and bad[49:52, 59:62].all()


@pytest.mark.parametrize("rows,cols,block", [(70, 100, (80, 112)), (168, 168, (176, 176)), (300, 40, (256, 48))])
def test_geometry_raster_blocks_fit_small_rasters(tmp_path, rows, cols, block):
    """Blocks of 256, or the raster's side rounded up to 16 when smaller (a batch of small tiles then
    compresses and decompresses no padding); the values round-trip exactly either way."""
    import rasterio

    g = grid(rows, cols)
    rng = np.random.default_rng(rows)
    x, y = rng.uniform(0, cols * CELL, 2000), rng.uniform(0, rows * CELL, 2000)
    layer = terrain_from_points(x, y, rng.uniform(0, 3, 2000), np.zeros(g.shape), g)
    path = write_geometry_raster(tmp_path / "geometry.tif", layer)
    with rasterio.open(path) as src:
        assert src.block_shapes[0] == block
    np.testing.assert_array_equal(read_geometry_raster(path)[0], layer.bands)
