"""Ground models on hand-made scenes with known truth, invariants, and the ISPRS filter test."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from aerialmap.config import validate
from aerialmap.errors import ConfigError, InputError
from aerialmap.features.ground import (
    GroundConfig,
    classify_ground,
    fill_gaps,
    fill_gaps_biharmonic,
    filter_scores,
    ground_mask,
    ground_model,
    ground_surface,
    height_above_ground,
    required_halo_m,
    sample_bilinear,
)
from aerialmap.grid import Grid


def plane(n: int, size: float, rng: np.random.Generator, *, x0: float = 500.0, y0: float = 2000.0,
          slope_x: float = 0.0, slope_y: float = 0.0, z0: float = 10.0):
    x = rng.uniform(x0, x0 + size, n)
    y = rng.uniform(y0, y0 + size, n)
    z = z0 + slope_x * (x - x0) + slope_y * (y - y0) + rng.normal(0.0, 0.02, n)
    return x, y, z


def box_and_tree_scene(seed: int = 0):
    """60 m x 60 m flat ground at z=10 with a 12 m x 12 m, 6 m tall box and a 5 m radius tree crown."""
    rng = np.random.default_rng(seed)
    x, y, z = plane(14_400, 60.0, rng)  # 4 points / m^2
    kind = np.zeros(x.size, dtype=np.int8)  # 0 ground, 1 roof, 2 crown
    roof = (x >= 520) & (x < 532) & (y >= 2020) & (y < 2032)
    z[roof] = 16.0 + rng.normal(0.0, 0.02, int(roof.sum()))
    kind[roof] = 1
    r = np.hypot(x - 545.0, y - 2045.0)
    crown = (r < 5.0) & (rng.random(x.size) < 0.7)  # 30 % of the pulses reach the ground under the tree
    z[crown] = 10.0 + 4.0 + 5.0 * np.sqrt(1 - (r[crown] / 5.0) ** 2) * rng.uniform(0.7, 1.0, int(crown.sum()))
    kind[crown] = 2
    return x, y, z, kind


# ---------------------------------------------------------------------------------------------- scenes
def test_box_and_tree_are_objects_plane_is_ground():
    x, y, z, kind = box_and_tree_scene()
    ground = classify_ground(x, y, z)
    assert ground[kind == 0].mean() > 0.995
    assert not ground[kind == 1].any()
    assert ground[kind == 2].mean() < 0.01


def test_box_and_tree_dtm_is_the_plane_under_objects():
    x, y, z, _ = box_and_tree_scene()
    grid = Grid.from_bounds(500.0, 2000.0, 559.9, 2059.9, 0.3)
    dtm = ground_surface(x, y, z, grid)
    assert dtm.shape == grid.shape and dtm.dtype == np.float64
    assert np.isfinite(dtm).all()
    assert np.abs(dtm - 10.0).max() < 0.15  # under the box and the crown too


@pytest.mark.parametrize("slope", [0.2, 0.5])
def test_sloped_plane_is_all_ground(slope):
    rng = np.random.default_rng(1)
    x, y, z = plane(10_000, 50.0, rng, slope_x=slope, slope_y=0.3 * slope)
    ground = classify_ground(x, y, z)
    assert ground.mean() > 0.995
    grid = Grid.from_points(x, y, 0.3)
    hag = height_above_ground(x, y, z, ground_surface(x, y, z, grid), grid)
    assert np.percentile(np.abs(hag), 95) < 0.1


def test_low_outlier_is_not_ground_and_does_not_pull_the_dtm():
    rng = np.random.default_rng(2)
    x, y, z = plane(8_000, 40.0, rng)
    x = np.r_[x, 520.2]
    y = np.r_[y, 2020.2]
    z = np.r_[z, 4.0]  # 6 m below the ground
    model = ground_model(x, y, z)
    assert model.low_outlier[-1] and not model.ground[-1]
    assert model.ground[:-1].mean() > 0.995
    grid = Grid.from_bounds(515.0, 2015.0, 525.0, 2025.0, 0.3)
    assert np.abs(ground_surface(x, y, z, grid) - 10.0).max() < 0.1


def test_dtm_filled_everywhere_over_gaps_and_beyond_the_data():
    rng = np.random.default_rng(3)
    x, y, z = plane(6_000, 40.0, rng, slope_x=0.1)
    hole = (x > 510) & (x < 525) & (y > 2010) & (y < 2025)
    x, y, z = x[~hole], y[~hole], z[~hole]
    grid = Grid.from_bounds(490.0, 1990.0, 550.0, 2050.0, 0.3)  # 10 m beyond the points on every side
    for method in ("smrf", "lowest"):
        dtm = ground_surface(x, y, z, grid, GroundConfig(method=method))
        assert np.isfinite(dtm).all()
    dtm = ground_surface(x, y, z, grid)
    xc, yc = grid.cell_to_world(*np.meshgrid(np.arange(grid.rows), np.arange(grid.cols), indexing="ij"))
    in_hole = (xc > 512) & (xc < 523) & (yc > 2012) & (yc < 2023)
    assert np.abs(dtm[in_hole] - (10.0 + 0.1 * (xc[in_hole] - 500.0))).max() < 0.25


@settings(max_examples=6, deadline=None)
@given(kx=st.integers(-40, 40), ky=st.integers(-40, 40))
def test_translation_by_lattice_multiples_changes_nothing(kx, ky):
    x, y, z, _ = box_and_tree_scene(seed=4)
    cfg = GroundConfig()
    step = 1.5 * 2  # a multiple of both the filter cell (1.5 m) and the feature cell (0.3 m)
    dx, dy = kx * step, ky * step
    grid = Grid.from_bounds(510.0, 2010.0, 540.0, 2040.0, 0.3)
    moved = Grid(grid.col0 + round(dx / 0.3), grid.row0 + round(dy / 0.3), grid.rows, grid.cols, 0.3)
    a = ground_model(x, y, z, cfg)
    b = ground_model(x + dx, y + dy, z, cfg)
    assert np.array_equal(a.ground, b.ground)
    np.testing.assert_allclose(ground_surface(x, y, z, grid, cfg),
                               ground_surface(x + dx, y + dy, z, moved, cfg), atol=1e-9)


def test_tile_with_halo_equals_whole_run():
    rng = np.random.default_rng(5)
    n = 72_000  # 3 points / m^2 over 240 m x 100 m
    x = rng.uniform(500.0, 740.0, n)
    y = rng.uniform(2000.0, 2100.0, n)
    z = 10.0 + 0.05 * (x - 500.0) + 2.0 * np.sin((y - 2000.0) / 15.0) + rng.normal(0.0, 0.02, n)
    # a building across the tile edge at x = 550, others inside and beyond the halo
    for bx0, bx1, by0, by1, h in ((543, 557, 2030, 2050, 7.0), (520, 530, 2070, 2085, 5.0),
                                  (560, 575, 2010, 2022, 9.0), (630, 650, 2040, 2060, 6.0),
                                  (700, 715, 2020, 2040, 8.0)):
        sel = (x >= bx0) & (x < bx1) & (y >= by0) & (y < by1)
        z[sel] += h
    cfg = GroundConfig()
    whole = Grid.from_points(x, y, 0.3)
    dtm_whole = ground_surface(x, y, z, whole, cfg)
    tile = Grid.from_bounds(500.0, 2000.0, 549.9, 2099.9, 0.3)
    halo = required_halo_m(cfg)
    sel = (x >= tile.xmin - halo) & (x < tile.xmax + halo) & (y >= tile.ymin - halo) & (y < tile.ymax + halo)
    assert not sel.all()  # the halo leaves part of the survey out
    dtm_tile = ground_surface(x[sel], y[sel], z[sel], tile, cfg)
    rs, cs = tile.window_in(whole)
    np.testing.assert_allclose(dtm_tile, dtm_whole[rs, cs], atol=1e-9)


# ---------------------------------------------------------------------------------------------- pieces
def test_bilinear_height_and_mask_hand_checked():
    grid = Grid(col0=0, row0=2, rows=3, cols=3, cell_size=1.0)  # centres x 0.5..2.5, y 2.5..0.5
    xc, yc = grid.cell_to_world(*np.meshgrid(np.arange(3), np.arange(3), indexing="ij"))
    dtm = 2.0 * xc + yc  # a plane: bilinear interpolation is exact inside the centres
    x = np.array([1.0, 2.25, 0.5, 5.0])
    y = np.array([1.0, 0.75, 2.5, 1.0])
    z = np.array([3.5, 6.0, 3.0, 0.0])
    expected_ground = np.array([3.0, 5.25, 3.5, 2 * 2.5 + 1.0])  # the last is clamped to the edge centre
    np.testing.assert_allclose(sample_bilinear(dtm, grid, x, y), expected_ground)
    np.testing.assert_allclose(height_above_ground(x, y, z, dtm, grid), z - expected_ground)
    assert ground_mask(x, y, z, dtm, grid, threshold=0.5).tolist() == [True, False, True, False]
    with pytest.raises(InputError):
        ground_mask(x, y, z, dtm, grid, threshold=-1.0)


def test_lowest_is_the_minimum_within_the_search_radius():
    grid = Grid(col0=0, row0=9, rows=10, cols=10, cell_size=1.0)
    x = np.array([0.5, 5.5, 9.5])
    y = np.array([9.5, 5.5, 0.5])
    z = np.array([3.0, 1.0, 2.0])
    dtm = ground_surface(x, y, z, grid, GroundConfig(method="lowest", search_radius_m=2.0))
    assert dtm[4, 5] == 1.0  # the (5.5, 5.5) point's own cell
    assert dtm[4, 7] == 1.0  # 2 m east: within the radius
    assert dtm[2, 7] == 1.0 and dtm[0, 1] == 3.0
    assert dtm[6, 7] == 1.0  # sqrt(2^2 + 2^2) > 2: outside the disk, filled by the nearest known cell
    assert np.isfinite(dtm).all()


def test_ground_filter_refuses_non_finite_points_and_takes_its_raster_from_their_bounds():
    rng = np.random.default_rng(1)
    x = 500.0 + rng.uniform(0.0, 40.0, 3000)
    y = 200.0 + rng.uniform(0.0, 30.0, 3000)
    z = 10.0 + rng.normal(0.0, 0.05, 3000)
    m = ground_model(x, y, z)  # the raster covers the points' bounds on the 1.5 m lattice
    assert m.grid.xmin <= x.min() < m.grid.xmin + 1.5 and m.grid.xmax - 1.5 < x.max() <= m.grid.xmax
    assert m.grid.ymin <= y.min() < m.grid.ymin + 1.5 and m.grid.ymax - 1.5 < y.max() <= m.grid.ymax
    for a in (x, y, z):
        for bad in (np.nan, np.inf):
            b = a.copy()
            a[1234] = bad
            with pytest.raises(InputError, match="NaN or infinity"):
                ground_model(x, y, z)
            with pytest.raises(InputError, match="NaN or infinity"):
                ground_surface(x, y, z, m.grid)
            a[:] = b


def test_fill_gaps_keeps_known_cells_and_interpolates_a_plane():
    rr, cc = np.meshgrid(np.arange(30), np.arange(40), indexing="ij")
    truth = 0.5 * rr - 0.25 * cc
    known = np.ones(truth.shape, dtype=bool)
    known[10:14, 10:16] = False
    known[3:-3:7, 3:-3:5] = False  # interior gaps: a harmonic fill reproduces a plane there
    filled = fill_gaps(np.where(known, truth, 0.0), known, iterations=200)
    assert np.array_equal(filled[known], truth[known])
    assert np.abs(filled - truth).max() < 0.02
    with pytest.raises(InputError):
        fill_gaps(truth, np.zeros(truth.shape, dtype=bool))


def test_filter_scores_hand_checked():
    truth = np.array([1, 1, 1, 1, 0, 0, 0, 0, 0, 0], dtype=bool)
    pred = np.array([1, 1, 1, 0, 1, 0, 0, 0, 0, 0], dtype=bool)
    s = filter_scores(truth, pred)
    assert s["type1_percent"] == 25.0 and s["type2_percent"] == pytest.approx(100 / 6, abs=1e-3)
    assert s["total_error_percent"] == 20.0
    # po = 0.8, pe = (4*4 + 6*6) / 100 = 0.52, kappa = 0.28 / 0.48
    assert s["kappa"] == pytest.approx(0.28 / 0.48, abs=1e-4)


def test_config_is_strict_and_inputs_are_checked():
    with pytest.raises(ConfigError, match="unknown key"):
        validate(GroundConfig, {"method": "smrf", "windw": 3})
    with pytest.raises(ConfigError):
        validate(GroundConfig, {"method": "csf"})
    assert required_halo_m(GroundConfig()) >= 2 * GroundConfig().max_window_m
    with pytest.raises(InputError):
        classify_ground(np.zeros(0), np.zeros(0), np.zeros(0))
    with pytest.raises(InputError):
        classify_ground(np.zeros(3), np.zeros(3), np.array([0.0, np.nan, 1.0]))
    with pytest.raises(InputError, match="too wide an area"):  # one stray point 100 km away
        classify_ground(np.array([0.0, 1.0, 1e5]), np.array([0.0, 1.0, 1e5]), np.zeros(3))


@pytest.mark.parametrize("n", [1, 2, 5])
@pytest.mark.parametrize("method", ["smrf", "lowest"])
def test_tiny_inputs_one_cell_row(n, method):
    x = np.linspace(0.0, 0.5, n)
    y = np.full(n, 0.2)
    z = 1.0 + 0.01 * np.arange(n)
    cfg = GroundConfig(method=method)
    assert classify_ground(x, y, z, cfg).all()
    grid = Grid.from_points(x, y, 0.3)
    dtm = ground_surface(x, y, z, grid, cfg)
    assert dtm.shape == grid.shape and np.isfinite(dtm).all() and np.abs(dtm - 1.0).max() < 0.05


def test_deterministic():
    x, y, z, _ = box_and_tree_scene(seed=6)
    grid = Grid.from_points(x, y, 0.3)
    assert np.array_equal(ground_surface(x, y, z, grid), ground_surface(x, y, z, grid))


@pytest.mark.parametrize("seed", [0, 6])
def test_dtm_alone_is_the_dtm_of_the_classifying_run(seed):
    # want_ground=False (the batch's ground blocks) skips the per-point flags and retests only the cells
    # whose decisions may have changed in the last pass: the same DTM bit for bit, on a sloped scene with
    # objects and noise
    x, y, z, _ = box_and_tree_scene(seed=seed)
    z = z + 0.05 * (x - 500.0) + np.random.default_rng(seed).normal(0.0, 0.03, z.size)
    extent = Grid.from_bounds(490.0, 1990.0, 569.9, 2069.9, 0.3)
    full = ground_model(x, y, z, extent=extent)
    alone = ground_model(x, y, z, extent=extent, want_ground=False)
    assert full.ground.size == x.size and full.ground.any() and alone.ground.size == 0
    assert alone.grid == full.grid and np.array_equal(alone.dtm, full.dtm)
    assert np.array_equal(alone.low_outlier, full.low_outlier)


def test_points_just_below_the_refined_surface_are_ground_in_the_final_pass():
    # 0.45 m under a flat plane: beyond the 0.3 m tolerance but within 2x, and not a low outlier (2.5 m);
    # the fixed band (noise_band_k 0: with the measured-noise band, see below, 2x is 2x the noise band)
    rng = np.random.default_rng(5)
    x, y, z = plane(8_000, 40.0, rng)
    x = np.r_[x, 520.2]
    y = np.r_[y, 2020.2]
    z = np.r_[z, 9.55]
    fixed = GroundConfig(noise_band_k=0.0)
    default = ground_model(x, y, z, fixed)
    symmetric = ground_model(x, y, z, fixed.model_copy(update={"below_factor": 1.0}))
    assert not default.low_outlier[-1]
    assert default.ground[-1] and not symmetric.ground[-1]
    # above the surface the tolerance is unchanged: 0.45 m above is an object with either setting
    z[-1] = 10.45
    assert not ground_model(x, y, z, fixed).ground[-1]
    assert np.array_equal(default.ground[:-1], symmetric.ground[:-1])


# ---------------------------------------------------------------------------------------------- thin plate
def test_thin_plate_fill_is_exact_on_a_plane_and_keeps_known_cells():
    rr, cc = np.meshgrid(np.arange(60), np.arange(50), indexing="ij")
    truth = 3.0 + 0.5 * rr - 0.25 * cc
    known = np.ones(truth.shape, dtype=bool)
    known[10:24, 12:30] = False  # a building
    known[40:43, 5:45] = False  # a long narrow gap
    known[50, 20] = False  # one cell
    start = fill_gaps(np.where(known, truth, 0.0), known, iterations=0)  # nearest cell: far off the plane
    filled = fill_gaps_biharmonic(start, known, reach=20)
    assert np.array_equal(filled[known], truth[known])
    assert np.abs(filled - truth).max() < 1e-9
    # reach 0 changes nothing; cells beyond the reach keep their value
    assert np.array_equal(fill_gaps_biharmonic(start, known, reach=0), start)
    part = fill_gaps_biharmonic(start, known, reach=2)
    assert part[17, 21] == start[17, 21] and part[10, 12] != start[10, 12]


def test_thin_plate_fill_continues_a_ridge_that_the_harmonic_fill_flattens():
    # a ridge along the rows, sides of slope 0.6 per cell, its crown (8 cells wide) missing
    rr, cc = np.meshgrid(np.arange(40), np.arange(60), indexing="ij")
    truth = 10.0 - 0.6 * np.abs(cc - 30.0)
    known = np.abs(cc - 30) > 4
    harmonic = fill_gaps(np.where(known, truth, 0.0), known, iterations=400)
    thin_plate = fill_gaps_biharmonic(harmonic, known, reach=8)
    crest = (slice(5, 35), 30)
    assert np.abs(harmonic[crest] - 7.0).max() < 1e-3  # flat between the sides: 3 m too low
    # the sides' slopes carried on into a cubic cap (7 + 2 * 0.6 * 10 / 8 = 8.5 in 1-D), under the kink
    assert (thin_plate[crest] > 8.2).all() and (thin_plate[crest] < truth[crest]).all()


@pytest.mark.parametrize("shift", [0, 12])
def test_thin_plate_fill_depends_only_on_the_cells_around_it(shift):
    rng = np.random.default_rng(2)
    rows, cols = 140, 150
    rr, cc = np.meshgrid(np.arange(rows), np.arange(cols), indexing="ij")
    values = 5.0 + 0.1 * rr + np.sin(cc / 9.0) + rng.normal(0.0, 0.05, (rows, cols))
    known = rng.random((rows, cols)) > 0.2  # scattered one-cell gaps
    known[20:30, 25:45] = False  # buildings
    known[70:78, 90:130] = False
    known[40:120, 40:110] &= rng.random((80, 70)) > 0.6  # sparse data: one large gap, solved in windows
    start = fill_gaps(values, known, iterations=30)
    whole = fill_gaps_biharmonic(start, known, reach=6, origin=(1000, -300), shift=shift)
    # a crop on the same lattice, cut 13 rows and 17 columns in: the interior must agree bit for bit
    r0, c0 = 13, 17
    crop = fill_gaps_biharmonic(start[r0:, c0:], known[r0:, c0:], reach=6, origin=(1000 - r0, -300 + c0),
                                shift=shift)
    margin = 24 + 6 + 4  # a window, the reach and the stencil
    assert np.array_equal(crop[margin:, margin:], whole[r0 + margin:, c0 + margin:])
    assert not np.array_equal(whole, start)


def test_embankment_with_steep_sides_is_ground_and_a_building_of_its_size_is_not():
    # a 100 m embankment, crown 8 m wide and 5 m high, sides at 45 degrees (the openings cut it off),
    # beside a 40 m x 15 m building as tall: the refined surface grows back over the one, not the other
    rng = np.random.default_rng(3)
    n = 40_000
    x = rng.uniform(500.0, 700.0, n)
    y = rng.uniform(2000.0, 2100.0, n)
    rise = np.clip(5.0 - np.maximum(np.abs(y - 2050.0) - 4.0, np.abs(x - 620.0) - 50.0), 0.0, 5.0)
    z = 10.0 + 0.02 * (x - 500.0) + rise + rng.normal(0.0, 0.02, n)
    building = (x > 560) & (x < 600) & (y > 2010) & (y < 2025)
    z[building] += 5.0
    ground = ground_model(x, y, z).ground
    assert ground[rise > 4.9].mean() > 0.99
    assert not ground[building].any()
    assert filter_scores(~building, ground)["total_error_percent"] < 0.5
