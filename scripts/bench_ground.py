"""Speed and memory of the ground models on synthetic scenes of 1 M and 10 M points.

Each scene is rolling terrain with box buildings and trees (canopy returns plus some ground returns under
them), about 18 points per square metre (1.6 points per 0.3 m cell, as in the papers' survey). For each
method it prints the wall and CPU time of ``ground_surface`` onto the 0.3 m feature grid (filter + DTM),
points per CPU second (the code is single-threaded; CPU time is steadier than wall time on a shared
machine), the peak resident memory added during the call, and the CPU-time ratio to the ``lowest``
baseline measured in the same process. The last line is one JSON object with all figures.

Usage: ``python scripts/bench_ground.py [--sizes 1000000 10000000] [--repeat 2] [--shuffle]``
"""

from __future__ import annotations

import argparse
import json
import threading
import time
from functools import partial

import numpy as np
import psutil

from aerialmap.features.ground import GroundConfig, classify_ground, ground_surface
from aerialmap.grid import Grid

DENSITY = 18.0  # points per square metre


def make_scene(n: int, seed: int = 0, *, shuffle: bool = False
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(x, y, z, is_ground)`` of a synthetic scene with about ``n`` points.

    Points come in acquisition order (scan lines 0.5 m apart, each swept along x), as in a LAS file;
    ``shuffle`` gives them in random order instead (the worst case for memory locality).
    """
    rng = np.random.default_rng(seed)
    side = float(np.sqrt(n / DENSITY))
    x = rng.uniform(1000.0, 1000.0 + side, n)
    y = rng.uniform(5000.0, 5000.0 + side, n)
    ground_z = 100.0 + 0.05 * (x - 1000.0) + 3.0 * np.sin((x - 1000.0) / 40.0) * np.cos((y - 5000.0) / 55.0)
    z = ground_z + rng.normal(0.0, 0.03, n)
    is_ground = np.ones(n, dtype=bool)
    # buildings: 8-20 m squares, 4-12 m tall, on a 45 m lattice
    step = 45.0
    for bx in np.arange(1010.0, 1000.0 + side - 20.0, step):
        for by in np.arange(5010.0, 5000.0 + side - 20.0, step):
            w, d, h = rng.uniform(8, 20), rng.uniform(8, 20), rng.uniform(4, 12)
            inside = (x >= bx) & (x < bx + w) & (y >= by) & (y < by + d)
            z[inside] = ground_z[inside] + h
            is_ground[inside] = False
    # trees: 60 % canopy returns in round crowns between the buildings
    cx = rng.uniform(1000.0, 1000.0 + side, int(side * side / 400.0))
    cy = rng.uniform(5000.0, 5000.0 + side, cx.size)
    cell = np.floor(x / 6.0).astype(np.int64) * 1_000_003 + np.floor(y / 6.0).astype(np.int64)
    tree_cell = np.floor(cx / 6.0).astype(np.int64) * 1_000_003 + np.floor(cy / 6.0).astype(np.int64)
    in_tree = np.isin(cell, tree_cell) & is_ground & (rng.random(n) < 0.6)
    z[in_tree] += rng.uniform(3.0, 12.0, int(in_tree.sum()))
    is_ground[in_tree] = False
    order = rng.permutation(n) if shuffle else np.lexsort((x, np.floor(y / 0.5)))
    return x[order], y[order], z[order], is_ground[order]


def _measure(fn, repeat: int) -> tuple[float, float, int]:
    """Best wall time and best CPU time over ``repeat`` calls, and the peak RSS increase (bytes) seen."""
    proc = psutil.Process()
    base = proc.memory_info().rss
    peak = [base]
    done = threading.Event()

    def watch() -> None:
        while not done.is_set():
            peak[0] = max(peak[0], proc.memory_info().rss)
            time.sleep(0.005)

    t = threading.Thread(target=watch, daemon=True)
    t.start()
    best = best_cpu = float("inf")
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        best = min(best, time.perf_counter() - t0)
        best_cpu = min(best_cpu, time.process_time() - c0)
    done.set()
    t.join()
    return best, best_cpu, max(peak[0] - base, 0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[1_000_000, 10_000_000])
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--shuffle", action="store_true", help="points in random order instead of scan order")
    args = ap.parse_args()
    results = []
    print(f"{'points':>10} {'method':>7} {'wall s':>7} {'cpu s':>7} {'Mpts/s':>8} {'peak MB':>8} {'B/pt':>6} "
          f"{'x lowest':>8} {'err %':>6}")
    for n in args.sizes:
        x, y, z, truth = make_scene(n, shuffle=args.shuffle)
        grid = Grid.from_points(x, y, 0.3)
        classify_ground(x[:20000], y[:20000], z[:20000])  # compile the numba kernels outside the timing
        cpu_times = {}
        for method in ("lowest", "smrf"):
            cfg = GroundConfig(method=method)
            sec, cpu, peak = _measure(partial(ground_surface, x, y, z, grid, cfg), args.repeat)
            cpu_times[method] = cpu
            pred = classify_ground(x, y, z, cfg)
            err = 100.0 * float(np.mean(pred != truth))
            row = {"points": n, "method": method, "seconds": round(sec, 3), "cpu_seconds": round(cpu, 3),
                   "points_per_second": round(n / cpu), "peak_rss_bytes": int(peak),
                   "bytes_per_point": round(peak / n, 1),
                   "speed_vs_lowest": round(cpu_times["lowest"] / cpu, 3), "total_error_percent": round(err, 2)}
            results.append(row)
            print(f"{n:>10} {method:>7} {sec:>7.3f} {cpu:>7.3f} {n / cpu / 1e6:>8.2f} {peak / 1e6:>8.0f} "
                  f"{peak / n:>6.1f} {row['speed_vs_lowest']:>8.2f} {err:>6.2f}")
    print(json.dumps({"ground_bench": results}))


if __name__ == "__main__":
    main()
