"""Route scores (aerialmap.plan.score) on hand-checked grids: regret, intrusions, unreachable pairs."""

import math

import numpy as np
import pytest
from skimage.graph import MCP_Geometric

from aerialmap.plan.score import RoutePairsError, draw_pairs, intrusion_length, route_scores

INF = np.inf
R2 = math.sqrt(2.0)


def test_intrusion_length_shares_each_step_between_its_two_cells():
    imp = np.zeros((3, 4), bool)
    imp[1, 1] = True
    # straight through the impassable cell: half of the step in, half of the step out
    assert intrusion_length(np.array([[1, 0], [1, 1], [1, 2]]), imp, cell_size=2.0) == pytest.approx(2.0)
    # a diagonal step into it and a straight one out: (2 * sqrt 2) / 2 + 2 / 2
    assert intrusion_length(np.array([[0, 0], [1, 1], [1, 2]]), imp, cell_size=2.0) == pytest.approx(R2 + 1)
    # a path that stays outside, and a single cell
    assert intrusion_length(np.array([[0, 0], [0, 1], [0, 2]]), imp, cell_size=2.0) == 0.0
    assert intrusion_length(np.array([[1, 1]]), imp, cell_size=2.0) == 0.0


def _hidden_wall():
    """2 x 7 cells of 5 m. Row 0 is open but for a wall cell at column 3; row 1 is impassable but for the
    gap (1, 3) under the wall. Only (0, 0) and (0, 6) lie 30 m apart, so every pair is that one."""
    true = np.ones((2, 7))
    true[0, 3] = INF
    true[1, :] = INF
    true[1, 3] = 1.0
    pred = true.copy()
    pred[0, 3] = 1.0  # the predicted map hides the wall
    return pred, true


def test_hidden_wall_is_an_intrusion_of_the_right_length():
    pred, true = _hidden_wall()
    s = route_scores(pred, true, np.isinf(true), cell_size=5.0, pairs=4, seed=0, min_distance_m=30.0)
    assert s.pairs == 4 and s.unreachable == 0
    for r in s.routes:
        assert {r.start, r.goal} == {(0, 0), (0, 6)}
        assert r.path_rc[:, 0].tolist() == [0] * 7  # straight through the hidden wall
        assert r.intrusion_m == pytest.approx(5.0)  # half of the step in, half of the step out
        assert math.isinf(r.price)
        # the best route on the true map dips through the gap: 4 straight steps and 2 diagonal ones
        assert r.best_price == pytest.approx(4 * 5.0 + 2 * 5.0 * R2)
    d = s.to_dict()
    assert d["obstacle_intrusions"] == 4 and d["obstacle_intrusion_percent"] == 100.0
    assert d["infinite_price"] == 4 and d["infinite_price_percent"] == 100.0
    assert d["regret_routes"] == 0 and d["median_regret_percent"] is None
    assert d["mean_intrusion_m"] == pytest.approx(5.0)
    # below the threshold it is not an intrusion (but the route still has an infinite price)
    s2 = route_scores(pred, true, np.isinf(true), cell_size=5.0, pairs=2, seed=0, min_distance_m=30.0,
                      intrusion_m=5.5)
    assert s2.intrusions == 0 and s2.to_dict()["infinite_price"] == 2


def test_identical_maps_give_zero_regret_and_no_intrusion():
    rng = np.random.default_rng(3)
    true = rng.choice([40.0, 100.0, 180.0, INF], p=[0.5, 0.25, 0.2, 0.05], size=(60, 70))
    s = route_scores(true, true, np.isinf(true), cell_size=0.5, pairs=25, seed=1)
    d = s.to_dict()
    assert d["pairs"] == 25 and d["planned"] == 25 and d["unreachable"] == 0
    assert d["median_regret_percent"] == pytest.approx(0.0, abs=1e-9)
    assert d["mean_regret_percent"] == pytest.approx(0.0, abs=1e-9)
    assert d["obstacle_intrusions"] == 0 and d["infinite_price"] == 0
    for r in s.routes:
        assert np.hypot(r.start[0] - r.goal[0], r.start[1] - r.goal[1]) * 0.5 >= 20.0
        assert np.isfinite(true[r.start]) and np.isfinite(true[r.goal])
        # the best price is MCP_Geometric's on the true cost
        mcp = MCP_Geometric(true, sampling=(0.5, 0.5))
        acc, _ = mcp.find_costs([r.start])
        assert r.best_price == pytest.approx(acc[r.goal])
        assert r.price == pytest.approx(r.best_price)


def test_regret_hand_computed_on_3x3():
    """Cells of 10 m; corners (0, 2) and (2, 0) impassable, so the only pair 28.3 m apart is (0,0)-(2,2).
    Truly the centre costs 10: the best route goes round it (10 + 10 sqrt 2 + 10 = 34.14). The predicted
    map says the centre costs 1 and its four neighbours 5: the route crosses the centre (2 diagonal steps),
    which on the true map costs 2 * (1 + 10) / 2 * 10 sqrt 2 = 155.56."""
    true = np.array([[1, 1, INF], [1, 10, 1], [INF, 1, 1]], dtype=float)
    pred = np.array([[1, 5, INF], [5, 1, 5], [INF, 5, 1]], dtype=float)
    s = route_scores(pred, true, np.isinf(true), cell_size=10.0, pairs=3, seed=0, min_distance_m=20 * R2)
    best, price = 20 + 10 * R2, 110 * R2
    for r in s.routes:
        assert {r.start, r.goal} == {(0, 0), (2, 2)}
        assert r.path_rc.tolist() in ([[0, 0], [1, 1], [2, 2]], [[2, 2], [1, 1], [0, 0]])
        assert r.best_price == pytest.approx(best) and r.price == pytest.approx(price)
        assert r.intrusion_m == 0.0
    d = s.to_dict()
    assert d["median_regret_percent"] == pytest.approx(100 * (price / best - 1), abs=1e-3)  # 355.63 %
    assert d["mean_regret_percent"] == pytest.approx(100 * (price / best - 1), abs=1e-3)
    assert d["obstacle_intrusions"] == 0


def test_regret_hand_computed_on_5x5_detour():
    """5 x 5 cells of 5 m: row 2 open at cost 1, cells (1, 1..3) at cost 2, the rest impassable, so the only
    pairs 20 m apart are (2, 0)-(2, 4). The predicted map closes (2, 2) and row 1: the pair is unreachable
    (not an intrusion). Opening row 1 on the predicted map at cost 3 gives a hand-priced detour."""
    true = np.full((5, 5), INF)
    true[2, :] = 1.0
    true[1, 1:4] = 2.0
    pred = true.copy()
    pred[2, 2] = INF
    pred[1, 1:4] = INF
    s = route_scores(pred, true, np.isinf(true), cell_size=5.0, pairs=2, seed=0, min_distance_m=20.0)
    d = s.to_dict()
    assert d["unreachable"] == 2 and d["planned"] == 0 and d["obstacle_intrusion_percent"] is None
    pred[1, 1:4] = 3.0
    s = route_scores(pred, true, np.isinf(true), cell_size=5.0, pairs=2, seed=0, min_distance_m=20.0)
    # planned (cheapest on the predicted map): (2,0), (2,1), (1,2), (2,3), (2,4): two straight steps on
    # row 2 and two diagonal ones over (1, 2); priced on the true map 2 * 5 + 2 * (1 + 2) / 2 * 5 sqrt 2;
    # the best route is row 2 straight: 4 * 5 = 20
    price = 2 * 5 + 2 * 1.5 * 5 * R2
    for r in s.routes:
        path = r.path_rc.tolist() if r.start == (2, 0) else r.path_rc[::-1].tolist()
        assert path == [[2, 0], [2, 1], [1, 2], [2, 3], [2, 4]]
        assert r.price == pytest.approx(price) and r.best_price == pytest.approx(20.0)
    assert s.to_dict()["median_regret_percent"] == pytest.approx(100 * (price / 20 - 1), abs=1e-3)


def test_pairs_on_a_predicted_obstacle_are_unreachable_not_intrusions():
    true = np.ones((3, 10))
    pred = true.copy()
    pred[:, 0] = INF  # the predicted map closes the start column
    s = route_scores(pred, true, np.zeros(true.shape, bool), cell_size=5.0, pairs=5, seed=2,
                     min_distance_m=45.0)
    assert s.unreachable == 5 and s.intrusions == 0 and s.to_dict()["unreachable_percent"] == 100.0


def test_no_pairs_is_a_one_line_error():
    with pytest.raises(RoutePairsError, match="no truly passable cell.*--route-pairs 0"):
        draw_pairs(np.full((50, 50), INF), np.ones((50, 50), bool), cell_size=0.3, pairs=3, seed=0)
    with pytest.raises(RoutePairsError, match="20 m apart.*--route-pairs 0"):
        route_scores(np.ones((40, 40)), np.ones((40, 40)), np.zeros((40, 40), bool), cell_size=0.3, pairs=3,
                     seed=0)  # 12 m x 12 m
    # two open patches 30 m apart but not connected: no pair either
    true = np.full((1, 101), INF)
    true[0, :10] = true[0, -10:] = 1.0
    with pytest.raises(RoutePairsError):
        draw_pairs(true, np.isfinite(true), cell_size=0.3, pairs=2, seed=0)
    assert route_scores(np.ones((4, 4)), np.ones((4, 4)), np.zeros((4, 4), bool), cell_size=0.3, pairs=0,
                        seed=0).to_dict()["pairs"] == 0


def test_draw_is_seeded():
    true = np.ones((80, 80))
    a = draw_pairs(true, np.ones_like(true, bool), cell_size=0.5, pairs=10, seed=4)
    b = draw_pairs(true, np.ones_like(true, bool), cell_size=0.5, pairs=10, seed=4)
    c = draw_pairs(true, np.ones_like(true, bool), cell_size=0.5, pairs=10, seed=5)
    assert a == b and a != c
