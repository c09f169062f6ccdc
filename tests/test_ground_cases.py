"""The ground filter on synthetic scenes with known ground, one per hard case of the ISPRS filter test that
the shared samples show only a little of (issue 17): steep slopes with vegetation, terrain discontinuities
(an embankment and a quarry), a bridge with its ramps, low points under buildings, very sparse data.

Each scene labels every point ground or not; the filter's total error (ISPRS definition) must stay under a
bound it meets (measured, plus a margin), and beat two simpler filters on the same scene where they fail
(the papers' ``lowest`` surface, and the classic SMRF of Pingel et al. without this filter's refinement),
so that the bound is not one that anything would meet.
"""

from __future__ import annotations

import functools

import numpy as np
import pytest

from aerialmap.features import ground
from aerialmap.features.ground import GroundConfig, filter_scores, ground_model

# Pingel et al.'s classic SMRF settings as measured in docs/ground.md (no refinement, no outlier test)
CLASSIC = GroundConfig(cell_size_m=1.0, max_window_m=18.0, slope=0.15, elevation_threshold_m=0.5,
                       elevation_scaler=1.25, refine_passes=0, below_factor=1.0, opening_offset_m=0.0,
                       low_outlier_m=1e6, biharmonic_fill_m=0.0, noise_band_k=0.0, final_passes=1)
X0, Y0 = 600_000.0, 5_400_000.0  # UTM-like coordinates, as real files have


def _scatter(rng, n, w, h):
    return X0 + rng.uniform(0, w, n), Y0 + rng.uniform(0, h, n)


def _trees(rng, x, y, z_ground, ground, centres, radius, height, frac=0.6):
    """Turn a share of the pulses under each crown into canopy returns (not ground)."""
    z = z_ground.copy()
    for cx, cy in centres:
        r = np.hypot(x - cx, y - cy)
        hit = (r < radius) & (rng.random(x.size) < frac)
        top = height * (1 - 0.5 * (r[hit] / radius) ** 2)
        z[hit] = z_ground[hit] + top * rng.uniform(0.35, 1.0, int(hit.sum()))
        ground[hit] = False
    return z


def steep_forested_slope(seed=0):
    """100 x 80 m: a valley side rising at 0.7 (35 degrees) with a gully, 3 points/m2, 14 trees 8-15 m
    tall on it and shrubs 0.5-2 m."""
    rng = np.random.default_rng(seed)
    x, y = _scatter(rng, 24_000, 100.0, 80.0)
    u, v = x - X0, y - Y0
    zg = 200.0 + 0.7 * u + 3.0 * np.sin(v / 12.0) + rng.normal(0, 0.03, x.size)
    ground = np.ones(x.size, dtype=bool)
    centres = [(X0 + rng.uniform(10, 90), Y0 + rng.uniform(10, 70)) for _ in range(14)]
    z = _trees(rng, x, y, zg, ground, centres, radius=4.0, height=rng.uniform(8, 15))
    shrub = ground & (rng.random(x.size) < 0.04)
    z[shrub] = zg[shrub] + rng.uniform(0.5, 2.0, int(shrub.sum()))
    ground[shrub] = False
    return x, y, z, ground


def embankment_and_quarry(seed=0):
    """160 x 120 m of flat ground (z 50) with a road embankment (4 m high, crown 8 m wide, sides 1:1.2)
    across it, a quarry pit 7 m deep with a vertical face and a 3.5 m bench, 35 m or more from the data's
    edges, and 2 buildings; 2 points/m2. (A rim narrower than the opening's half-window, 18 m, between a
    pit and the data's edge is cut off with the pit's surroundings: docs/ground.md.)"""
    rng = np.random.default_rng(seed)
    x, y = _scatter(rng, 38_400, 160.0, 120.0)
    u, v = x - X0, y - Y0
    z = 50.0 + rng.normal(0, 0.03, x.size)
    d = np.abs(u - 40.0)  # embankment along y at u = 40
    z += np.clip(4.0 - np.maximum(d - 4.0, 0) / 1.2, 0, 4.0)
    pit = (u > 80) & (u < 120) & (v > 35) & (v < 85)  # vertical face on the west, a 3.5 m bench
    z[pit] -= np.where(u[pit] < 90, 3.5, 7.0)
    ground = np.ones(x.size, dtype=bool)
    for bx, by in ((10.0, 10.0), (55.0, 95.0)):
        b = (u > bx) & (u < bx + 14) & (v > by) & (v < by + 12)
        z[b] = 50.0 + 6.0 + rng.normal(0, 0.03, int(b.sum()))
        ground[b] = False
    return x, y, z, ground


def bridge_and_ramps(seed=0):
    """140 x 60 m: a road on ramps (ground, slope 0.08) up to a 6 m high bridge deck (object) spanning a
    30 m wide cutting whose floor lies under it; few points reach the floor under the deck; 3 points/m2."""
    rng = np.random.default_rng(seed)
    x, y = _scatter(rng, 25_200, 140.0, 60.0)
    u, v = x - X0, y - Y0
    z = 20.0 + rng.normal(0, 0.03, x.size)
    # the embanked ramps (crown 10 m wide, sides 1:1.5) rise 0.08 towards the bridge: 3.6 m at the abutments
    rise = np.where(u < 70, 0.08 * np.clip(u - 10.0, 0, 45), 0.08 * np.clip(130.0 - u, 0, 45))
    side = np.maximum(np.abs(v - 30.0) - 5.0, 0) / 1.5
    cutting = (u >= 55) & (u <= 85)
    z += np.where(cutting, 0.0, np.clip(rise - side, 0, None))
    z[cutting] -= 2.4  # the floor under the bridge, 6 m below the deck
    deck = cutting & (np.abs(v - 30.0) < 5.0)
    ground = np.ones(x.size, dtype=bool)
    keep = ~deck | (rng.random(x.size) < 0.9)  # 10 % of the pulses under the deck are lost (no floor hit)
    z[deck] = 20.0 + 3.6 + rng.normal(0, 0.03, int(deck.sum()))
    ground[deck] = False
    return x[keep], y[keep], z[keep], ground[keep]


def buildings_with_low_points(seed=0):
    """100 x 100 m gently sloping (0.05) ground, 6 buildings 8-15 m wide and 5-12 m tall, and 120 low
    points (multipath) 3 to 20 m under the roofs and the ground beside them; 3 points/m2."""
    rng = np.random.default_rng(seed)
    x, y = _scatter(rng, 30_000, 100.0, 100.0)
    u, v = x - X0, y - Y0
    zg = 30.0 + 0.05 * u + rng.normal(0, 0.03, x.size)
    z = zg.copy()
    ground = np.ones(x.size, dtype=bool)
    rects = []
    for i in range(6):
        bx, by = 8 + 30 * (i % 3) + rng.uniform(0, 5), 15 + 45 * (i // 3) + rng.uniform(0, 10)
        w, h, t = rng.uniform(8, 15), rng.uniform(8, 15), rng.uniform(5, 12)
        b = (u > bx) & (u < bx + w) & (v > by) & (v < by + h)
        z[b] = 30.0 + 0.05 * (bx + w / 2) + t + rng.normal(0, 0.03, int(b.sum()))
        ground[b] = False
        rects.append((bx, by, w, h))
    low = np.zeros(x.size, dtype=bool)
    for bx, by, w, h in rects:  # 20 per building, on and around it
        near = np.flatnonzero((u > bx - 4) & (u < bx + w + 4) & (v > by - 4) & (v < by + h + 4))
        pick = rng.choice(near, 20, replace=False)
        low[pick] = True
    z[low] = zg[low] - rng.uniform(3.0, 20.0, int(low.sum()))
    ground[low] = False
    return x, y, z, ground


def sparse_rolling_terrain(seed=0):
    """200 x 200 m rolling terrain (amplitude 8 m, slopes up to 0.4) at 0.3 points/m2 (most 1.5 m cells
    empty) with 8 buildings and a wood of 60 trees in which 1 pulse in 5 reaches the ground."""
    rng = np.random.default_rng(seed)
    x, y = _scatter(rng, 12_000, 200.0, 200.0)
    u, v = x - X0, y - Y0
    zg = 100.0 + 8.0 * np.sin(u / 25.0) * np.cos(v / 30.0) + rng.normal(0, 0.05, x.size)
    z = zg.copy()
    ground = np.ones(x.size, dtype=bool)
    for i in range(8):
        bx, by = 15 + 45 * (i % 4) + rng.uniform(0, 8), 20 + 90 * (i // 4) + rng.uniform(0, 20)
        w, h = rng.uniform(10, 20), rng.uniform(10, 20)
        b = (u > bx) & (u < bx + w) & (v > by) & (v < by + h)
        base = 100.0 + 8.0 * np.sin((bx + w / 2) / 25.0) * np.cos((by + h / 2) / 30.0)
        z[b] = base + rng.uniform(4, 10) + rng.normal(0, 0.05, int(b.sum()))
        ground[b] = False
    centres = [(X0 + rng.uniform(110, 190), Y0 + rng.uniform(45, 85)) for _ in range(60)]
    z = _trees(rng, x, y, z, ground, centres, radius=3.5, height=14.0, frac=0.8)
    return x, y, z, ground


SCENES = {
    # name: (scene, bound on the total error %, bound on kappa); measured with the defaults in the comment
    # (threshold 0.33 m and 3 final passes since issue 17's third round; before them in brackets)
    "steep_forested_slope": (steep_forested_slope, 2.0, 0.85),  # 1.09 %, kappa 0.926 (1.10, 0.925)
    "embankment_and_quarry": (embankment_and_quarry, 1.0, 0.8),  # 0.48 %, 0.864 (0.50, 0.860)
    # the deck is an object, the ramps ground; each final pass grows the surface a little further onto the
    # deck's ends, where it meets the ramps without a break: 1.14 %, 0.834, type II 9.8 % (0.94, 0.871)
    "bridge_and_ramps": (bridge_and_ramps, 1.5, 0.8),
    "buildings_with_low_points": (buildings_with_low_points, 0.3, 0.98),  # 0.003 %, 0.9998 (two rounds of
    # the low-outlier test: 5.27 %, 0.732; below)
    "sparse_rolling_terrain": (sparse_rolling_terrain, 0.5, 0.95),  # 0.042 %, 0.997
}


@functools.cache
def _scores(scene, config: GroundConfig | None) -> dict:
    """Scores of a filter on a scene (each pair run once per session: the two tests share them)."""
    x, y, z, truth = scene()
    model = ground_model(x, y, z, config or GroundConfig())
    return filter_scores(truth, model.ground)


@pytest.mark.parametrize("name", sorted(SCENES))
def test_hard_case_scene_total_error_within_bound(name):
    scene, bound, kappa = SCENES[name]
    s = _scores(scene, None)
    assert s["total_error_percent"] < bound, s
    assert s["kappa"] > kappa, s
    # the bound is not met by calling everything ground (total error = the share of objects)
    assert 100.0 * s["object_points"] / s["points"] > bound


@pytest.mark.parametrize("name", sorted(SCENES))
def test_hard_case_scene_beats_simpler_filters(name):
    scene, bound, _ = SCENES[name]
    ours = _scores(scene, None)["total_error_percent"]
    lowest = _scores(scene, GroundConfig(method="lowest"))["total_error_percent"]
    classic = _scores(scene, CLASSIC)["total_error_percent"]
    assert ours < classic and lowest > bound, (ours, lowest, classic)


def test_clustered_low_points_are_peeled_by_more_outlier_rounds(monkeypatch):
    # the low-outlier test (a cell more than 2.5 m under the third-lowest cell minimum of its 7.5 m window)
    # finds isolated multipath points; two or more low cells in one window hide each other. Each round
    # runs on the points the rounds before left, so more rounds peel a cluster deepest first: with the
    # two rounds of before, 23 of the 120 low points stayed in and pulled the surface down (5.27 %)
    x, y, z, truth = buildings_with_low_points()
    low = z < 30.0 + 0.05 * (x - X0) - 2.9
    model = ground_model(x, y, z)
    assert model.low_outlier[low].mean() > 0.9 and not model.low_outlier[~low].any()
    monkeypatch.setattr(ground, "LOW_OUTLIER_ROUNDS", 2)
    before = ground_model(x, y, z)
    assert before.low_outlier[low].mean() < 0.85
    s_before = filter_scores(truth, before.ground)
    assert s_before["total_error_percent"] > 3.0 > SCENES["buildings_with_low_points"][1], s_before
