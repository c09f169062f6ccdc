"""Benchmark of the aerial pipeline: points per second and peak memory per stage, for 1 M and 10 M points.

Usage: python scripts/bench_pipeline.py [--sizes 1000000,10000000] [--work out/bench]

Synthetic surveys are generated once into --work (a separate process, so generation does not count). Each
size is then measured in a fresh process: stages read, bin, ground, PCA, windows, train, classify, write, with
points/s and the peak resident memory reached during each stage (sampled every 5 ms). The whole-pipeline line
is ``aerialmap classify``'s work (read -> ground -> features -> 2 context iterations -> class raster) with a
model trained beforehand. The last line printed is one JSON object: ``points_per_second`` and
``peak_rss_bytes`` of classify on the largest size, plus ``bytes_per_point``. Ratios are against the
whole-pipeline throughput of the same run (a stage at ratio 0.2 takes a fifth of the pipeline's time).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path


class PeakSampler:
    """Samples this process's RSS in a thread; ``window()`` gives the peak since the last call."""

    def __init__(self, interval: float = 0.005):
        import psutil

        self.proc = psutil.Process()
        self.interval = interval
        self.peak = self.proc.memory_info().rss
        self._stop = threading.Event()
        self.t = threading.Thread(target=self._run, daemon=True)
        self.t.start()

    def _run(self):
        while not self._stop.is_set():
            self.peak = max(self.peak, self.proc.memory_info().rss)
            time.sleep(self.interval)

    def window(self) -> int:
        p = max(self.peak, self.proc.memory_info().rss)
        self.peak = self.proc.memory_info().rss
        return p

    def stop(self):
        self._stop.set()


def generate(n: int, work: Path) -> Path:
    path = work / f"survey_{n}.laz"
    if not path.exists():
        from aerialmap.synth.aerial import config_for_points, make_survey, write_survey

        write_survey(make_survey(config_for_points(n, seed=1)), path)
    return path


def measure(path: str, model_path: str) -> dict:
    """Run every stage on one file in this process; returns the per-stage table and the classify figures."""
    import numpy as np

    from aerialmap.classes import load_class_list
    from aerialmap.classify.context import train_cell_model
    from aerialmap.classify.labels import labels_from_asprs
    from aerialmap.features import ground as gr
    from aerialmap.features.geometry import pca_radius
    from aerialmap.features.stack import FeatureConfig, compute_features, raw_cell_features
    from aerialmap.features.window import window_mean_std
    from aerialmap.grid import Grid
    from aerialmap.io.pointcloud import read_points
    sampler = PeakSampler()
    rows = []

    def stage(name, fn):
        sampler.window()
        t0 = time.perf_counter()
        out = fn()
        rows.append((name, time.perf_counter() - t0, sampler.window()))
        return out

    cloud = stage("read", lambda: read_points(path))
    n = len(cloud)
    cfg = FeatureConfig()
    grid = Grid.from_points(cloud.x, cloud.y, cfg.cell_size, cloud.crs)
    idx = stage("bin", lambda: grid.bin_points(cloud.x, cloud.y))
    dtm = stage("ground", lambda: gr.ground_surface(cloud.x, cloud.y, cloud.z, grid, cfg.ground))
    stage("pca", lambda: pca_radius(cloud.x, cloud.y, cloud.z, idx, grid, radius_m=cfg.pca_radius_m))
    raw, names, _, _ = raw_cell_features(cloud, grid, cfg, dtm=dtm)
    stage("windows", lambda: window_mean_std(raw, size=cfg.window, min_valid=cfg.min_valid))
    cube = compute_features(cloud, grid, cfg)
    classes = load_class_list("asprs")
    lab = labels_from_asprs(cloud.x, cloud.y, cloud.classification, grid, classes)
    rng = np.random.default_rng(0)
    blocks = rng.random((grid.rows // 17 + 1, grid.cols // 17 + 1)) < 0.1  # ~10 % of 5 m blocks
    mask = np.kron(blocks, np.ones((17, 17), bool))[: grid.rows, : grid.cols]
    train_lab = np.where(mask, lab, -1).astype(np.int16)
    present = [i for i in range(len(classes.names)) if ((train_lab == i) & cube.valid).any()]
    remap = np.full(len(classes.names) + 1, -1, np.int16)
    remap[present] = np.arange(len(present))
    train_lab = np.where(train_lab >= 0, remap[np.clip(train_lab, 0, None)], -1).astype(np.int16)
    model = stage("train", lambda: train_cell_model([cube], [train_lab], [classes.names[i] for i in present],
                                                    feature_config=cfg))
    stage("classify", lambda: model.predict_cube(cube))
    model.save(model_path)
    sampler.stop()
    return {"points": n, "rows": [(name, dt, peak) for name, dt, peak in rows]}


def measure_classify(path: str, model_path: str, out: str) -> dict:
    """The whole ``aerialmap classify`` job on one tile, in a fresh process."""
    from aerialmap.pipeline import classify_tool

    sampler = PeakSampler()
    t0 = time.perf_counter()
    r = classify_tool(path, model_path, out, preview=False)
    dt = time.perf_counter() - t0
    sampler.stop()
    return {"points": r["points"], "seconds": dt, "peak_rss_bytes": sampler.window()}


def _child(args: list[str]) -> dict:
    cmd = [sys.executable, __file__, "--child", *args]
    res = subprocess.run(cmd, capture_output=True, text=True, check=True)
    return json.loads(res.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", default="1000000,10000000")
    ap.add_argument("--work", default="out/bench")
    ap.add_argument("--child", nargs="*")
    a = ap.parse_args(argv)
    if a.child:
        kind, *rest = a.child
        r = measure(*rest) if kind == "stages" else measure_classify(*rest)
        print(json.dumps(r))
        return 0
    work = Path(a.work)
    work.mkdir(parents=True, exist_ok=True)
    sizes = [int(s) for s in a.sizes.split(",")]
    final = None
    for n in sizes:
        print(f"generating {n:,} points ...", file=sys.stderr, flush=True)
        path = str(generate(n, work))
        model = str(work / f"model_{n}.pt")
        st = _child(["stages", path, model])
        cl = _child(["classify", path, model, str(work / f"classify_{n}")])
        pps = cl["points"] / cl["seconds"]
        print(f"\n{st['points']:,} points (cpu count {os.cpu_count()})")
        print(f"{'stage':10s} {'seconds':>8s} {'M points/s':>11s} {'ratio':>7s} {'peak RSS MB':>12s} {'B/point':>8s}")
        for name, dt, peak in st["rows"]:
            print(f"{name:10s} {dt:8.2f} {st['points'] / dt / 1e6:11.2f} {dt / cl['seconds']:7.2f} "
                  f"{peak / 2**20:12.0f} {peak / st['points']:8.0f}")
        print(f"{'classify*':10s} {cl['seconds']:8.2f} {pps / 1e6:11.2f} {1.0:7.2f} "
              f"{cl['peak_rss_bytes'] / 2**20:12.0f} {cl['peak_rss_bytes'] / cl['points']:8.0f}")
        print("* whole 'aerialmap classify' job: read, ground, features, 2 context iterations, class raster")
        final = {"points": cl["points"], "points_per_second": round(pps), "peak_rss_bytes": cl["peak_rss_bytes"],
                 "bytes_per_point": round(cl["peak_rss_bytes"] / cl["points"], 1)}
    print(json.dumps(final))
    return 0


if __name__ == "__main__":
    sys.exit(main())
