"""Benchmark of the route scores (aerialmap.plan.score.route_scores): seconds for N pairs on a tile.

Usage: python scripts/bench_route_score.py [--cells 167] [--pairs 100] [--repeat 3]

A 50 m LiDAR HD tile at 0.3 m is 167 x 167 cells. The map is synthetic but shaped like a classified tile:
rectangular buildings (impassable) on ground, with blobs of trees and grass; the "predicted" map shifts
every class edge by one cell and flips 5 % of the cells, so routes differ and some cross buildings. The
first run compiles the planner's kernels (numba caches them) and is not timed. Prints seconds per run and
one JSON line.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
from scipy import ndimage


def tile(cells: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    cost = np.full((cells, cells), 40.0)
    blobs = ndimage.gaussian_filter(rng.normal(size=(cells, cells)), 6)
    cost[blobs > 0.02] = 180.0
    cost[(blobs < -0.03)] = 100.0
    for _ in range(max(1, cells * cells // 3000)):
        r, c = rng.integers(0, cells - 30, 2)
        h, w = rng.integers(8, 30, 2)
        cost[r:r + h, c:c + w] = np.inf
    pred = np.roll(cost, 1, axis=1)
    flip = rng.random(cost.shape) < 0.05
    pred[flip] = rng.choice([40.0, 100.0, 180.0], size=int(flip.sum()))
    return pred, cost


def main(argv=None) -> int:
    from aerialmap.plan.score import route_scores

    ap = argparse.ArgumentParser()
    ap.add_argument("--cells", type=int, default=167)
    ap.add_argument("--pairs", type=int, default=100)
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args(argv)
    pred, true = tile(a.cells)
    route_scores(pred, true, np.isinf(true), cell_size=0.3, pairs=2, seed=0)  # compile, not timed
    times = []
    for i in range(a.repeat):
        t0 = time.perf_counter()
        s = route_scores(pred, true, np.isinf(true), cell_size=0.3, pairs=a.pairs, seed=i)
        times.append(time.perf_counter() - t0)
        d = s.to_dict()
        print(f"run {i + 1}: {times[-1]:.2f} s for {d['pairs']} pairs on {a.cells} x {a.cells} cells "
              f"(median regret {d['median_regret_percent']} %, intrusions {d['obstacle_intrusion_percent']} %)")
    print(json.dumps({"cells": a.cells, "pairs": a.pairs, "seconds_best": round(min(times), 3),
                      "seconds_per_pair": round(min(times) / a.pairs, 4)}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
