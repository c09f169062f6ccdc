"""Seconds and CPU seconds of the radius PCA kernel against earlier kernels, in one process.

Reads a LAS/LAZ file (default: the 10 M point synthetic tile of ``scripts/bench_pipeline.py``), sorts its
points by 0.3 m cell as ``aerialmap classify`` does, then runs in turn the current ``radius_features_rows``,
the kernel the band scan replaced (a per-point scan with a branch per candidate and libm's acos/cos, copied
below as the baseline) and, with ``--against REV`` (repeatable), the kernel module of a git revision
(``aerialmap/features/_pca_kernels.py`` as committed there, e.g. ``HEAD``), on the whole grid into
pre-touched buffers, best of ``--repeat`` runs. Prints wall and CPU seconds (all threads), the ratios of
each kernel to the current one, and the largest difference of the three features from the current kernel
(they may differ by rounding only; ``bit-equal`` says whether the float32 outputs are identical).

Usage: ``python scripts/bench_pca.py [FILE ...] [--repeat 3] [--radius 0.6] [--against HEAD] [--threads 1]``
"""

from __future__ import annotations

import argparse
import importlib.util
import math
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numba as nb
import numpy as np

from aerialmap.features._pca_kernels import _eig3, radius_features_rows
from aerialmap.features.stack import FeatureConfig, sort_points
from aerialmap.grid import Grid
from aerialmap.io.pointcloud import read_points

DEFAULT = "out/bench/survey_10000000.laz"
KERNEL_PATH = "aerialmap/features/_pca_kernels.py"
REPO = Path(__file__).resolve().parents[1]


def kernel_at(rev: str, tmp: str):
    """``radius_features_rows`` of the kernel module as committed at git revision ``rev``, imported from a copy
    in ``tmp`` (registered in ``sys.modules`` first, so numba's cache of it loads)."""
    src = subprocess.run(["git", "show", f"{rev}:{KERNEL_PATH}"], cwd=REPO, check=True, capture_output=True,
                         text=True).stdout
    name = "bench_pca_kernels_" + "".join(c if c.isalnum() else "_" for c in rev)
    path = Path(tmp) / f"{name}.py"
    path.write_text(src)
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod.radius_features_rows


@nb.njit(parallel=True, nogil=True)
def baseline_radius_features_rows(xs, ys, zs, start, row_lo, row_hi, rows, cols, reach, radius, min_points, out,
                                  o_pca, cell_size, x0=0.0, y0=0.0):
    """The kernel before the band scan (commit 4ed3fb8): per point and neighbouring row, a scan of the
    cells the ball's chord reaches, one branch per candidate, eigenvalues by acos/cos."""
    r2 = radius * radius
    eps = 1e-6
    inv_cell = 1.0 / cell_size
    for rr in nb.prange(row_hi - row_lo):
        row = row_lo + rr
        r_a = max(0, row - reach)
        r_b = min(rows, row + reach + 1)
        for col in range(cols):
            cell = row * cols + col
            a, b = start[cell], start[cell + 1]
            c_a = max(0, col - reach)
            c_b = min(cols, col + reach + 1)
            acc0 = 0.0
            acc1 = 0.0
            acc2 = 0.0
            used = 0
            for i in range(a, b):
                px, py, pz = xs[i], ys[i], zs[i]
                n = 0
                sx = sy = sz = 0.0
                sxx = sxy = sxz = syy = syz = szz = 0.0
                for r in range(r_a, r_b):
                    y_lo = (rows - r - 1) * cell_size
                    y_hi = y_lo + cell_size
                    qy = py - y0
                    dy = y_lo - qy if qy < y_lo else (qy - y_hi if qy > y_hi else 0.0)
                    dy = max(dy - eps, 0.0)
                    if dy > radius:
                        continue
                    w = math.sqrt(r2 - dy * dy) + eps
                    lo = max(c_a, int(math.floor((px - x0 - w) * inv_cell)))
                    hi = min(c_b - 1, int(math.floor((px - x0 + w) * inv_cell)))
                    if hi < lo:
                        continue
                    j0 = start[r * cols + lo]
                    j1 = start[r * cols + hi + 1]
                    for j in range(j0, j1):
                        dx = xs[j] - px
                        dy2 = ys[j] - py
                        dz = zs[j] - pz
                        if dx * dx + dy2 * dy2 + dz * dz <= r2:
                            n += 1
                            sx += dx
                            sy += dy2
                            sz += dz
                            sxx += dx * dx
                            sxy += dx * dy2
                            sxz += dx * dz
                            syy += dy2 * dy2
                            syz += dy2 * dz
                            szz += dz * dz
                if n < min_points:
                    continue
                inv = 1.0 / n
                mx, my, mz = sx * inv, sy * inv, sz * inv
                e0, e1, e2 = _eig3(sxx * inv - mx * mx, sxy * inv - mx * my, sxz * inv - mx * mz,
                                   syy * inv - my * my, syz * inv - my * mz, szz * inv - mz * mz)
                e0 = max(e0, 0.0)
                e1 = max(e1, 0.0)
                e2 = max(e2, 0.0)
                tot = e0 + e1 + e2
                if tot <= 0.0:
                    continue
                acc0 += e2 / tot
                acc1 += (e0 - e1) / tot
                acc2 += (e1 - e2) / tot
                used += 1
            if used == 0:
                out[rr, col, o_pca] = np.nan
                out[rr, col, o_pca + 1] = np.nan
                out[rr, col, o_pca + 2] = np.nan
            else:
                out[rr, col, o_pca] = acc0 / used
                out[rr, col, o_pca + 1] = acc1 / used
                out[rr, col, o_pca + 2] = acc2 / used


def bench_file(path: str, repeat: int, radius: float, against: dict) -> dict:
    """Best-of-``repeat`` seconds of every kernel on one file and the largest difference from the current one."""
    cloud = read_points(path)
    cfg = FeatureConfig(pca_radius_m=radius)
    grid = Grid.from_points(cloud.x, cloud.y, cfg.cell_size, cloud.crs)
    sp = sort_points(cloud, grid, cfg, ("pca",), None, release=True)
    reach = int(np.ceil(radius / grid.cell_size))
    kernels = {"current": radius_features_rows, "baseline": baseline_radius_features_rows, **against}
    outs = {k: np.zeros(grid.shape + (3,), dtype=np.float32) for k in kernels}  # touched before timing
    best = {k: (math.inf, math.inf) for k in kernels}

    def run(kernel, out, lo, hi):
        kernel(sp.x, sp.y, sp.z, sp.start, lo, hi, grid.rows, grid.cols, reach, radius, 3, out, 0,
               float(grid.cell_size), float(grid.xmin), float(grid.ymin))

    for name, kernel in kernels.items():
        run(kernel, outs[name][:1], 0, 1)  # compile outside the timing
    for _ in range(repeat):
        for name, kernel in kernels.items():
            t0, c0 = time.perf_counter(), time.process_time()
            run(kernel, outs[name], 0, grid.rows)
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
            best[name] = (min(best[name][0], wall), min(best[name][1], cpu))
    cur = outs["current"]
    rows = []
    for name in kernels:
        a = outs[name]
        same_nan = bool(np.array_equal(np.isnan(a), np.isnan(cur)))
        diff = (float(np.nanmax(np.abs(a.astype(np.float64) - cur))) if same_nan and (~np.isnan(a)).any()
                else math.nan)
        rows.append({"kernel": name, "s": best[name][0], "cpu_s": best[name][1],
                     "ratio_s": best[name][0] / best["current"][0], "ratio_cpu": best[name][1] / best["current"][1],
                     "same_nan": same_nan, "max_abs_diff": diff,
                     "bit_equal": bool(np.array_equal(a.view(np.uint32), cur.view(np.uint32)))})
    return {"file": Path(path).name, "points": len(sp.x), "cells": grid.size, "kernels": rows}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("files", nargs="*", default=[DEFAULT])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--radius", type=float, default=0.6)
    ap.add_argument("--against", action="append", default=[], metavar="REV",
                    help=f"also time {KERNEL_PATH} as committed at this git revision (repeatable)")
    ap.add_argument("--threads", type=int, default=None, help="numba threads (at most NUMBA_NUM_THREADS)")
    a = ap.parse_args(argv)
    if a.threads:
        nb.set_num_threads(a.threads)
    with tempfile.TemporaryDirectory() as tmp:
        against = {rev: kernel_at(rev, tmp) for rev in a.against}
        print(f"numba threads: {nb.get_num_threads()}; best of {a.repeat}; ratios: kernel / current")
        print("| file | points | kernel | s | CPU s | ratio s | ratio CPU | M points/s | max diff | bit-equal |")
        print("|---|---|---|---|---|---|---|---|---|---|")
        worst = 0.0
        for f in a.files:
            r = bench_file(f, a.repeat, a.radius, against)
            for k in r["kernels"]:
                print(f"| {r['file']} | {r['points']:,} | {k['kernel']} | {k['s']:.3f} | {k['cpu_s']:.3f} | "
                      f"{k['ratio_s']:.2f} | {k['ratio_cpu']:.2f} | {r['points'] / k['s'] / 1e6:.2f} | "
                      f"{k['max_abs_diff']:.2e} | {'yes' if k['bit_equal'] else 'no'} |", flush=True)
                if not k["same_nan"]:
                    print(f"{r['file']}: {k['kernel']} and the current kernel disagree on which cells are NaN",
                          file=sys.stderr)
                    return 1
                worst = max(worst, k["max_abs_diff"])
    print(f"largest difference of the features from the current kernel: {worst:.2e}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
