"""Benchmark of D* Lite against skimage's MCP_Geometric, and of its incremental replanning, in one process.

For each grid size (default 1000 x 1000 and 4000 x 4000) a seeded random cost map is built: costs uniform in
40..180 per metre (the ugv profile's range) with random rectangular obstacles (about 8 % of the cells), or,
with ``--map classes``, smooth class patches (road 40 / grass 100 / tree 180 / building impassable). Start and
goal lie near opposite corners, in the largest connected passable region.

* ``first_plan_ratio`` = D* Lite first-plan time (construction + search) / MCP_Geometric time for the
  same start and goal (``find_costs([start], [goal])``, i.e. ``route_through_array``, which also stops at the
  goal).
* ``replan_ratio`` = time of ``update_cells`` + ``plan`` after a 20 x 20-cell obstacle appears on the
  current path / first-plan time. The obstacle is centred on the path ``--ahead`` cells in front of the
  vehicle (what a vehicle's sensors would find; the case D* Lite is built for); the table also shows
  obstacles at 25 % and 50 % of the path, where more of the search tree hangs behind the obstacle. After
  each measurement the obstacle is removed again (and the plan repaired, untimed), so the placements are
  independent.
* peak memory: the process's peak resident set, and the bytes D* Lite's arrays hold.

Times are the best of ``--repeat`` runs (the machine is shared). The last line printed is one JSON object
with ``first_plan_ratio`` and ``replan_ratio`` for the largest grid.

    .venv/bin/python scripts/bench_plan.py [--sizes 1000 4000] [--repeat 3] [--map uniform|classes]
        [--compare N [--compare-size 150] [--ompl-time 2]]   (also: planner costs relative to D* Lite)
"""

from __future__ import annotations

import argparse
import json
import resource
import time

import numpy as np
from scipy import ndimage
from skimage.graph import MCP_Geometric

from aerialmap.plan.dstar_lite import DStarLite

CELL = 0.3
BLOCK = 20


def make_map(n: int, kind: str, seed: int = 0) -> np.ndarray:
    """A seeded ``n x n`` cost map (cost per metre, ``inf`` impassable)."""
    rng = np.random.default_rng(seed)
    if kind == "classes":
        f = ndimage.gaussian_filter(rng.standard_normal((n, n)), 4)
        q = np.quantile(f, [0.3, 0.65, 0.9])
        return np.choose(np.digitize(f, q), [40.0, 100.0, 180.0, np.inf])
    cost = rng.uniform(40.0, 180.0, (n, n))
    target = 0.08 * n * n
    covered = 0
    while covered < target:
        r, c = rng.integers(0, n, 2)
        h, w = rng.integers(n // 200 + 2, n // 25 + 4, 2)
        block = cost[r:r + h, c:c + w]
        covered += int(np.isfinite(block).sum())
        block[...] = np.inf
    return cost


def ends(cost: np.ndarray) -> tuple[tuple[int, int], tuple[int, int]]:
    """Start near the top-left and goal near the bottom-right corner, both in the largest passable region."""
    n = cost.shape[0]
    lab, _ = ndimage.label(np.isfinite(cost), structure=np.ones((3, 3)))
    big = int(np.argmax(np.bincount(lab.ravel())[1:]) + 1)
    rr, cc = np.nonzero(lab == big)

    def near(r: float, c: float) -> tuple[int, int]:
        i = int(np.argmin((rr - r) ** 2 + (cc - c) ** 2))
        return int(rr[i]), int(cc[i])

    return near(0.02 * n, 0.02 * n), near(0.98 * n, 0.98 * n)


def best_of(fn, repeat: int):
    times, out = [], None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return min(times), out


def block_cells(path: np.ndarray, index: int, shape: tuple[int, int],
                protect) -> tuple[np.ndarray, np.ndarray]:
    r, c = path[min(index, len(path) - 1)]
    r0, c0 = max(int(r) - BLOCK // 2, 0), max(int(c) - BLOCK // 2, 0)
    rr, cc = np.mgrid[r0:min(r0 + BLOCK, shape[0]), c0:min(c0 + BLOCK, shape[1])]
    keep = np.ones(rr.shape, dtype=bool)
    for p in protect:
        keep &= ~((rr == p[0]) & (cc == p[1]))
    return rr[keep], cc[keep]


def bench(n: int, kind: str, repeat: int, ahead: int) -> dict:
    cost = make_map(n, kind)
    start, goal = ends(cost)
    t_mcp, cum = best_of(lambda: MCP_Geometric(cost, sampling=(CELL, CELL)).find_costs([start], [goal])[0],
                         repeat)
    mcp_cost = float(cum[goal])
    del cum

    def first():
        d = DStarLite(cost, start, goal, cell_size=CELL)
        return d, d.plan()

    t_first, (d, (path, total)) = best_of(first, repeat)
    if abs(total - mcp_cost) > 1e-9 * mcp_cost:
        raise SystemExit(f"D* Lite cost {total} differs from MCP_Geometric {mcp_cost}")
    state_bytes = sum(a.nbytes for a in (d._cost, d._g, d._rhs, d._hk1, d._hk2, d._hnode, d._pos))
    row = {"size": n, "mcp_s": t_mcp, "dstar_first_s": t_first, "first_plan_ratio": t_first / t_mcp,
           "expanded_first": d.last_expanded, "path_cells": len(path), "dstar_state_mb": state_bytes / 2**20}
    placements = {"ahead": ahead, "quarter": len(path) // 4, "half": len(path) // 2}
    for name, index in placements.items():
        rr, cc = block_cells(path, index, cost.shape, (start, goal))
        old = cost[rr, cc].copy()
        times = []
        for _ in range(repeat):
            t0 = time.perf_counter()
            d.update_cells(rr, cc, np.inf)
            new_path, new_cost = d.plan()
            times.append(time.perf_counter() - t0)
            expanded = d.last_expanded
            d.update_cells(rr, cc, old)
            d.plan()
        blocked = cost.copy()
        blocked[rr, cc] = np.inf
        ref = float(MCP_Geometric(blocked, sampling=(CELL, CELL)).find_costs([start], [goal])[0][goal])
        if abs(new_cost - ref) > 1e-9 * ref:
            raise SystemExit(f"replanned cost {new_cost} differs from MCP_Geometric {ref} ({name})")
        del blocked
        row[f"replan_{name}_s"] = min(times)
        row[f"replan_{name}_ratio"] = min(times) / t_first
        row[f"replan_{name}_expanded"] = expanded
    row["replan_ratio"] = row["replan_ahead_ratio"]
    row["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return row


def compare_planners(n: int, maps: int, time_limit: float) -> list[dict]:
    """Costs of the wavefront and of each working OMPL planner relative to D* Lite (the grid optimum)."""
    from aerialmap.plan.ompl_planner import ALGORITHMS, ompl_solve
    from aerialmap.plan.wavefront import wavefront_plan

    out = []
    for seed in range(maps):
        cost = make_map(n, "classes", seed=100 + seed)
        start, goal = ends(cost)
        _, opt = DStarLite(cost, start, goal, cell_size=CELL).plan()
        for weighted in (True, False):
            _, w = wavefront_plan(cost, start, goal, cell_size=CELL, weighted=weighted)
            out.append({"map": seed, "planner": "wavefront" + ("" if weighted else " (binary)"),
                        "grid_ratio": w / opt, "continuous_ratio": float("nan"), "s": float("nan")})
        for algo in ALGORITHMS:
            try:
                r = ompl_solve(cost, start, goal, cell_size=CELL, time_limit=time_limit, algorithm=algo)
                out.append({"map": seed, "planner": f"ompl {algo}", "grid_ratio": r.cost / opt,
                            "continuous_ratio": r.continuous_cost / opt, "s": r.solve_time})
            except Exception as err:  # noqa: BLE001 - a failed planner is a result of the comparison
                out.append({"map": seed, "planner": f"ompl {algo}", "grid_ratio": float("nan"),
                            "continuous_ratio": float("nan"), "s": time_limit, "error": str(err)})
    return out


def print_comparison(rows: list[dict], n: int, time_limit: float) -> None:
    names = list(dict.fromkeys(r["planner"] for r in rows))
    print(f"planner costs / D* Lite cost on {n}x{n} class maps ({len({r['map'] for r in rows})} maps, "
          f"OMPL {time_limit:g} s each; median, and failures)")
    print(f"{'planner':>24} {'grid cost':>10} {'continuous':>10} {'failed':>7}")
    for name in names:
        rs = [r for r in rows if r["planner"] == name]
        g = np.array([r["grid_ratio"] for r in rs])
        c = np.array([r["continuous_ratio"] for r in rs])
        ok = np.isfinite(g)
        gm = f"{np.median(g[ok]):10.3f}" if ok.any() else f"{'-':>10}"
        cm = f"{np.median(c[ok]):10.3f}" if np.isfinite(c).any() else f"{'-':>10}"
        print(f"{name:>24} {gm} {cm} {int((~ok).sum()):>7}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[1000, 4000])
    ap.add_argument("--repeat", type=int, default=3, help="runs per measurement (best is kept)")
    ap.add_argument("--map", choices=["uniform", "classes"], default="uniform")
    ap.add_argument("--ahead", type=int, default=60,
                    help="cells along the path from the vehicle to the obstacle")
    ap.add_argument("--compare", type=int, default=0, metavar="N",
                    help="first compare wavefront and OMPL planner costs with D* Lite on N small maps")
    ap.add_argument("--compare-size", type=int, default=150)
    ap.add_argument("--ompl-time", type=float, default=2.0, help="OMPL time limit in the comparison")
    args = ap.parse_args()

    warm = np.ones((8, 8))
    DStarLite(warm, (0, 0), (7, 7), cell_size=1.0).plan()  # compile (or load) the numba kernels first

    if args.compare:
        print_comparison(compare_planners(args.compare_size, args.compare, args.ompl_time), args.compare_size,
                         args.ompl_time)
    rows = []
    for n in args.sizes:
        rows.append(bench(n, args.map, args.repeat if n <= 2000 else 1, args.ahead))
    head = (f"{'grid':>11} {'MCP s':>8} {'D* first s':>10} {'first/MCP':>9} {'replan s':>9} {'ratio':>7} "
            f"{'@25% ratio':>10} {'@50% ratio':>10} {'D* MB':>7} {'peak RSS MB':>11}  "
            f"expanded: first / replan / @25% / @50%")
    print(f"map: {args.map}, cell {CELL} m, {BLOCK}x{BLOCK} obstacle {args.ahead} cells ahead on the path")
    print(head)
    for r in rows:
        print(f"{r['size']:>5}x{r['size']:<5} {r['mcp_s']:8.3f} {r['dstar_first_s']:10.3f} "
              f"{r['first_plan_ratio']:9.3f} {r['replan_ahead_s']:9.4f} {r['replan_ahead_ratio']:7.4f} "
              f"{r['replan_quarter_ratio']:10.4f} {r['replan_half_ratio']:10.4f} {r['dstar_state_mb']:7.0f} "
              f"{r['peak_rss_mb']:11.0f}  {r['expanded_first']} / {r['replan_ahead_expanded']} / "
              f"{r['replan_quarter_expanded']} / {r['replan_half_expanded']}")
    last = rows[-1]
    print(json.dumps({"size": last["size"], "map": args.map,
                      "first_plan_ratio": round(last["first_plan_ratio"], 4),
                      "replan_ratio": round(last["replan_ratio"], 5),
                      "replan_ratio_quarter_path": round(last["replan_quarter_ratio"], 5),
                      "replan_ratio_half_path": round(last["replan_half_ratio"], 5),
                      "replan_expanded_ratio": round(last["replan_ahead_expanded"] / last["expanded_first"],
                                                     5),
                      "mcp_s": round(last["mcp_s"], 3), "dstar_first_s": round(last["dstar_first_s"], 3),
                      "peak_rss_mb": round(last["peak_rss_mb"], 1)}))


if __name__ == "__main__":
    main()
