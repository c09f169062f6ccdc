"""The rover wavefront planner on hand-checked cases and against the optimal grid cost."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import ndimage

from aerialmap.errors import NoPathFound
from aerialmap.plan import get_planner, path_cost
from aerialmap.plan.dstar_lite import dstar_plan
from aerialmap.plan.wavefront import wavefront_plan, wavefront_values


def test_binary_flood_fill_hand_checked():
    cost = np.ones((3, 3))
    cost[1, 1] = np.inf
    wave = wavefront_values(cost, (2, 2), cell_size=1.0, weighted=False)
    expected = np.array([[4, 3, 2], [3, np.inf, 1], [2, 1, 0]])
    np.testing.assert_array_equal(wave, expected)
    # Descent from (0, 0): down to (1, 0) (value 3), diagonally to (2, 1) (value 1), then the goal.
    path, total = wavefront_plan(cost, (0, 0), (2, 2), cell_size=1.0, weighted=False)
    assert path.tolist() == [[0, 0], [1, 0], [2, 1], [2, 2]]
    assert total == pytest.approx(2 + math.sqrt(2))


def test_weighted_wave_values_hand_checked():
    # 4-connected moves cost the mean of the two cells: (1+3)/2 = 2, then + (3+1)/2 = 4.
    wave = wavefront_values(np.array([[1.0, 3.0, 1.0]]), (0, 2), cell_size=1.0)
    np.testing.assert_allclose(wave, [[4.0, 2.0, 0.0]])


def test_descent_uses_diagonals_and_reports_eight_connected_cost():
    cost = np.full((6, 6), 2.0)
    path, total = wavefront_plan(cost, (0, 0), (5, 5), cell_size=0.5)
    assert path.tolist() == [[i, i] for i in range(6)]
    assert total == pytest.approx(5 * 2.0 * math.sqrt(2) * 0.5)


def test_never_cheaper_than_optimal_and_valid():
    rng = np.random.default_rng(11)
    for _ in range(20):
        cost = rng.uniform(1, 20, (25, 30))
        cost[rng.random(cost.shape) < 0.2] = np.inf
        cost[0, 0] = cost[24, 29] = 1.0
        labels, _ = ndimage.label(np.isfinite(cost))  # the wave is 4-connected
        if labels[0, 0] != labels[24, 29]:
            with pytest.raises(NoPathFound, match="never reaches"):
                wavefront_plan(cost, (0, 0), (24, 29), cell_size=1.0)
            continue
        opt = dstar_plan(cost, (0, 0), (24, 29), cell_size=1.0)[1]
        path, total = get_planner("wavefront")(cost, (0, 0), (24, 29), cell_size=1.0)
        assert total >= opt * (1 - 1e-12)
        assert np.all(np.isfinite(cost[path[:, 0], path[:, 1]]))
        assert np.all(np.abs(np.diff(path, axis=0)).max(axis=1) == 1)
        assert total == pytest.approx(path_cost(cost, path, cell_size=1.0))


def test_end_cells_impassable():
    cost = np.ones((3, 3))
    cost[0, 0] = np.nan
    with pytest.raises(NoPathFound, match="start cell"):
        wavefront_plan(cost, (0, 0), (2, 2), cell_size=1.0)
