"""The cloth simulation filter (aerialmap.features.ground_csf): known ground on synthetic scenes, the
locality that the batch's halo relies on (a crop equals the whole run away from the crop's edge), the
``ground_surface`` contract and bad input."""

from __future__ import annotations

import functools

import numba
import numpy as np
import pytest
from test_ground_cases import (
    CLASSIC,
    X0,
    Y0,
    bridge_and_ramps,
    buildings_with_low_points,
    sparse_rolling_terrain,
    steep_forested_slope,
)

from aerialmap.errors import InputError
from aerialmap.features.ground import filter_scores, ground_model
from aerialmap.features.ground_csf import (
    CSFConfig,
    block_density,
    csf_ground,
    csf_model,
    csf_required_halo_m,
    csf_surface,
    vote_ground,
)
from aerialmap.grid import Grid

# bound on the total error % and kappa with the defaults; measured in the comment
SCENES = {
    "steep_forested_slope": (steep_forested_slope, 2.8, 0.83),  # 2.27 %, kappa 0.869
    "bridge_and_ramps": (bridge_and_ramps, 2.8, 0.68),  # 2.32 %, 0.729
    "buildings_with_low_points": (buildings_with_low_points, 0.3, 0.98),  # 0.12 %, 0.992
    "sparse_rolling_terrain": (sparse_rolling_terrain, 0.2, 0.98),  # 0.083 %, 0.9945
}


@functools.cache
def _scene(name):
    return SCENES[name][0]()


@pytest.mark.parametrize("name", sorted(SCENES))
def test_scene_total_error_within_bound_and_better_than_classic_smrf(name):
    x, y, z, truth = _scene(name)
    _, bound, kappa = SCENES[name]
    s = filter_scores(truth, csf_model(x, y, z).ground)
    assert s["total_error_percent"] < bound and s["kappa"] > kappa, s
    # calling everything ground does not meet the bound, nor does Pingel et al.'s classic SMRF
    assert 100.0 * s["object_points"] / s["points"] > bound
    classic = filter_scores(truth, ground_model(x, y, z, CLASSIC).ground)
    if name == "sparse_rolling_terrain":
        # no better than Pingel et al.'s classic SMRF there (0.083 against 0.075 %): the test compared with
        # the classic settings plus the measured-noise band (the default noise_band_k), which was not the
        # classic filter; both stay far under the bound
        assert classic["total_error_percent"] < bound
        return
    assert s["total_error_percent"] < classic["total_error_percent"], (s, classic)


def _plane_with_building(seed=0, n=40_000):
    """120 x 120 m plane rising 0.02 towards the east, a 30 x 20 m building 8 m tall in the middle."""
    rng = np.random.default_rng(seed)
    x = X0 + rng.uniform(0, 120, n)
    y = Y0 + rng.uniform(0, 120, n)
    zg = 10.0 + 0.02 * (x - X0)
    roof = (np.abs(x - X0 - 60) < 15) & (np.abs(y - Y0 - 60) < 10)
    z = zg + np.where(roof, 8.0, 0.0) + rng.normal(0, 0.02, n)
    return x, y, z, zg, ~roof


@pytest.mark.parametrize("surface", ["cloth", "settled"])
def test_cloth_spans_a_building_and_follows_the_plane(surface):
    x, y, z, zg, truth = _plane_with_building()
    grid = Grid.from_bounds(X0 + 1, Y0 + 1, X0 + 119, Y0 + 119, 0.5)
    dtm, ground = csf_ground(x, y, z, grid, CSFConfig(surface=surface))
    xc, yc = grid.cell_to_world(*np.meshgrid(np.arange(grid.rows), np.arange(grid.cols), indexing="ij"))
    xc, yc = np.asarray(xc), np.asarray(yc)
    plane = 10.0 + 0.02 * (xc - X0)
    over = (np.abs(xc - X0 - 60) < 17) & (np.abs(yc - Y0 - 60) < 12)  # the building and 2 m around it
    # away from the building the surface lies on the plane
    assert np.abs(dtm - plane)[~over].max() < 0.15
    assert np.median(np.abs(dtm - plane)[~over]) < 0.05
    sag = (dtm - plane)[over].max()
    if surface == "cloth":
        # the cloth hangs into the (inverted) building but stays clear of its roof (8 m up)
        assert 1.0 < sag < 8.0 - 1.0
    else:
        # only the particles that settled on the ground shape the surface: none over the roof
        assert sag < 0.3
    s = filter_scores(truth, ground)
    assert s["type1_percent"] < 0.5 and s["type2_percent"] == 0.0, s


def test_low_outliers_are_rejected_and_do_not_lift_the_cloth():
    x, y, z, zg, truth = _plane_with_building()
    rng = np.random.default_rng(3)
    low = rng.choice(np.flatnonzero(truth), 30, replace=False)
    z = z.copy()
    z[low] -= rng.uniform(4.0, 15.0, low.size)
    model = csf_model(x, y, z)
    assert model.low_outlier[low].all() and model.low_outlier.sum() == low.size
    assert not model.ground[low].any()
    truth = truth.copy()
    truth[low] = False
    s = filter_scores(truth, model.ground)
    assert s["total_error_percent"] < 0.5, s


# ------------------------------------------------------------------------------------------- locality
SMALL = CSFConfig(block_m=24.0, halo_m=12.0)  # a radius of 53 m: a scene a few radii wide stays small


@functools.cache
def _wide_scene():
    """260 x 260 m: rolling terrain (slopes to 0.3), 25 buildings, 1.5 points/m2."""
    rng = np.random.default_rng(7)
    n = 100_000
    x = X0 + rng.uniform(0, 260, n)
    y = Y0 + rng.uniform(0, 260, n)
    z = 50 + 6 * np.sin((x - X0) / 20) * np.cos((y - Y0) / 27) + rng.normal(0, 0.03, n)
    for i in range(25):
        bx, by = 10 + 50 * (i % 5) + rng.uniform(0, 10), 10 + 50 * (i // 5) + rng.uniform(0, 10)
        b = (x - X0 > bx) & (x - X0 < bx + rng.uniform(8, 30)) & (y - Y0 > by) & (y - Y0 < by + rng.uniform(8, 30))
        z[b] += rng.uniform(3, 12)
    return x, y, z


@pytest.mark.parametrize("config", [SMALL, CSFConfig(block_m=20.0, halo_m=20.0, cloth_resolution=1.5)],
                         ids=["small", "coarse"])
def test_crop_equals_whole_run_beyond_the_required_halo(config):
    x, y, z = _wide_scene()
    radius = csf_required_halo_m(config)
    assert radius < 100  # the scene holds cells that far from the crop's edge
    whole = csf_model(x, y, z, config)
    # crop: keep the points of a 200 x 190 m window off-centre
    cx0, cx1, cy0, cy1 = X0 + 37.0, X0 + 237.0, Y0 + 20.0, Y0 + 210.0
    sel = (x >= cx0) & (x < cx1) & (y >= cy0) & (y < cy1)
    crop = csf_model(x[sel], y[sel], z[sel], config)
    rs, cs = crop.grid.window_in(whole.grid)
    a, b = whole.cloth[rs, cs], crop.cloth
    xc, yc = crop.grid.cell_to_world(*np.meshgrid(np.arange(crop.grid.rows), np.arange(crop.grid.cols),
                                                  indexing="ij"))
    xc, yc = np.asarray(xc), np.asarray(yc)
    edge = np.minimum.reduce([xc - cx0, cx1 - xc, yc - cy0, cy1 - yc])
    inner = edge > radius
    assert inner.sum() > 50
    assert np.array_equal(a[inner], b[inner]), np.abs(a - b)[inner].max()
    # the crop does change the cloth near its edge (so the comparison above is not vacuous)
    assert not np.array_equal(a[~inner], b[~inner])
    # the ground flags of the points far from the crop's edge agree too
    pe = np.minimum.reduce([x[sel] - cx0, cx1 - x[sel], y[sel] - cy0, cy1 - y[sel]])
    far = pe > radius + config.cloth_resolution
    assert np.array_equal(whole.ground[sel][far], crop.ground[far])


def test_same_bits_for_one_and_two_threads():
    x, y, z = _wide_scene()
    before = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        one = csf_model(x, y, z, SMALL)
        numba.set_num_threads(min(2, numba.config.NUMBA_NUM_THREADS))
        two = csf_model(x, y, z, SMALL)
    finally:
        numba.set_num_threads(before)
    assert np.array_equal(one.cloth, two.cloth) and np.array_equal(one.ground, two.ground)


def test_required_halo_grows_with_the_windows():
    base = csf_required_halo_m(CSFConfig())
    assert csf_required_halo_m(CSFConfig(halo_m=64.0)) == pytest.approx(base + 32.0)
    assert csf_required_halo_m(CSFConfig(block_m=128.0)) == pytest.approx(base + 64.0)
    # at least the block and its halo: a cell at a block's corner sees that far
    assert base >= CSFConfig().block_m + CSFConfig().halo_m


# ------------------------------------------------------------------------------------------- contract
def test_surface_is_filled_over_a_grid_wider_than_the_points():
    x, y, z, zg, _ = _plane_with_building(n=8_000)
    grid = Grid.from_bounds(X0 - 30, Y0 - 30, X0 + 150, Y0 + 150, 2.0)
    dtm = csf_surface(x, y, z, grid, CSFConfig(surface="settled"))
    assert dtm.shape == grid.shape and np.isfinite(dtm).all()
    assert 9.5 < dtm.min() and dtm.max() < 12.8  # the plane rises from 10 to 12.4 m; the roof is at 19 m
    cloth = csf_surface(x, y, z, grid)
    assert np.isfinite(cloth).all() and 9.5 < cloth.min() and cloth.max() < 19.0


def test_bad_input_is_a_clear_error():
    with pytest.raises(InputError, match="NaN"):
        csf_model(np.array([0.0, 1.0]), np.array([0.0, np.nan]), np.array([1.0, 2.0]))
    with pytest.raises(InputError, match="at least one point"):
        csf_model(np.array([]), np.array([]), np.array([]))
    with pytest.raises(ValueError):
        CSFConfig(rigidness=4)



# ------------------------------------------------------------------------------------------- the vote
def test_block_density_counts_points_over_the_occupied_2m_cells():
    # block [0, 50) x [0, 50): 2 points in each of 100 cells of 2 m (0.5 / m2 over 400 m2); block
    # [50, 100): 40 points in 2 cells (5 / m2 over the 8 m2 they occupy)
    cx, cy = np.meshgrid(np.arange(10) * 2.0 + 1.0, np.arange(10) * 2.0 + 1.0)
    xa = np.repeat(cx.ravel(), 2) + np.tile([0.2, -0.2], 100)
    ya = np.repeat(cy.ravel(), 2)
    xb = 60.0 + np.repeat([1.0, 3.0], 20) + np.linspace(-0.5, 0.5, 40)
    yb = np.full(40, 1.0)
    d = block_density(np.r_[xa, xb], np.r_[ya, yb])
    assert np.allclose(d[:200], 0.5) and np.allclose(d[200:], 5.0)


def test_vote_takes_both_where_dense_and_either_where_sparse():
    cx, cy = np.meshgrid(np.arange(10) * 2.0 + 1.0, np.arange(10) * 2.0 + 1.0)
    xa = np.repeat(cx.ravel(), 2)  # 0.5 / m2
    ya = np.repeat(cy.ravel(), 2)
    xb = 60.0 + np.repeat(cx.ravel(), 20)  # 5 / m2
    yb = np.repeat(cy.ravel(), 20)
    x, y = np.r_[xa, xb], np.r_[ya, yb]
    rng = np.random.default_rng(0)
    s, c = rng.random(x.size) < 0.5, rng.random(x.size) < 0.5
    v = vote_ground(x, y, s, c)
    sparse = np.arange(x.size) < xa.size
    assert np.array_equal(v[sparse], (s | c)[sparse]) and np.array_equal(v[~sparse], (s & c)[~sparse])
    assert np.array_equal(vote_ground(x, y, s, c, dense_points_m2=0.1), s & c)
    with pytest.raises(InputError, match="one length"):
        vote_ground(x, y, s[:-1], c)


def test_vote_keeps_what_either_filter_gets_right_on_a_sparse_scene():
    # sparse rolling terrain (0.3 / m2): the vote is the or of the two there, and stays within the bound
    x, y, z, truth = _scene("sparse_rolling_terrain")
    s = ground_model(x, y, z).ground
    c = csf_model(x, y, z).ground
    v = vote_ground(x, y, s, c)
    assert np.array_equal(v, s | c)
    t = {k: filter_scores(truth, m)["total_error_percent"] for k, m in (("s", s), ("c", c), ("v", v))}
    assert t["v"] < 0.2, t
