"""Benchmark of ``aerialmap classify``: points per second and peak memory, stage by stage.

Usage: python scripts/bench_pipeline.py [--sizes 1000000,10000000] [--work out/bench] [--real DIR]

Synthetic surveys (LAZ, point format 7 with colour) are generated once into --work, and a model is trained
on each (separate processes, not timed). A warm-up classify of a 200 000-point survey runs first, so that
numba's one-time compilation after an install (cached from then on) is not charged to the first size.
Each size is then measured in a fresh process: first the
baseline, decoding the file with laspy alone (the floor any reader pays), then the whole ``aerialmap
classify`` job as the CLI runs it on one file (the file's decode started in a helper process,
``io.pointcloud.start_read``; ``AERIALMAP_READ_HELPER=0`` reads it in the process instead; read -> sort ->
PCA || ground -> geometry layer -> features -> 2 context iterations -> classes.tif, dtm.tif, geometry.tif,
probabilities.tif, classes.png) with the seconds, CPU seconds (all threads, and the helper process in the
read's) and peak resident memory (sampled every 5 ms, whole process, libraries included) of every stage.
Ratios are against the decode-only baseline of the same process. A second table compares the PCA
methods (exact radius kernel, cell moments, open3d on the smallest size).
Then, when --real names a folder of real tiles (by default the LiDAR HD samples in
../shared/data/lidar/ign_tiles, skipped when absent), the same job runs on a mosaic of copies of those tiles
as large as the largest size: real files compress about 2.7 times better than the synthetic survey, whose
16-bit colours carry independent noise, so their decode floor is lower and their density differs.
On the real mosaic the whole process is also timed as users run it (``aerialmap classify FILE --model lidarhd``
through the CLI's entry point in a fresh process: start-up, imports, numba's cache loads and the model
included), with its CPU seconds and the load average, and the start-up alone (a fresh process importing
what ``classify`` imports).
``--against DIR --file F --model M`` only times ``aerialmap classify F --model M --no-probabilities`` as a whole
process, alternately with this checkout and the one in DIR (e.g. a git worktree of an earlier commit with a
symlink to the venv), ``--reps`` runs of each: wall, CPU seconds (its child processes included), the load.
The last line printed is one JSON object: ``points_per_second``, ``peak_rss_bytes`` and ``bytes_per_point``
of classify on the largest synthetic size, and the same for the real mosaic under ``real_mosaic`` (with
``whole_process`` there).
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

WARM_UP_POINTS = 200_000
REAL_TILES = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "lidar" / "ign_tiles"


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
        from aerialmap.io.synth import write_survey
        from aerialmap.synth.aerial import config_for_points, make_survey

        write_survey(make_survey(config_for_points(n, seed=1)), path)
    return path


def train(path: str, model_path: str) -> dict:
    """Train the default model on ~10 % of the survey (5 m blocks) with its own classes as labels."""
    import numpy as np

    from aerialmap.classes import load_class_list
    from aerialmap.classify.context import train_cell_model
    from aerialmap.classify.labels import labels_from_asprs
    from aerialmap.features.stack import FeatureConfig, compute_features
    from aerialmap.grid import Grid
    from aerialmap.io.cellmodel import write_cell_model
    from aerialmap.io.pointcloud import read_points

    cloud = read_points(path)
    cfg = FeatureConfig()
    grid = Grid.from_points(cloud.x, cloud.y, cfg.cell_size, cloud.crs)
    cube = compute_features(cloud, grid, cfg)
    classes = load_class_list("asprs")
    lab = labels_from_asprs(cloud.x, cloud.y, cloud.classification, grid, classes)
    rng = np.random.default_rng(0)
    blocks = rng.random((grid.rows // 17 + 1, grid.cols // 17 + 1)) < 0.1
    mask = np.kron(blocks, np.ones((17, 17), bool))[: grid.rows, : grid.cols]
    train_lab = np.where(mask, lab, -1).astype(np.int16)
    present = [i for i in range(len(classes.names)) if ((train_lab == i) & cube.valid).any()]
    remap = np.full(len(classes.names) + 1, -1, np.int16)
    remap[present] = np.arange(len(present))
    train_lab = np.where(train_lab >= 0, remap[np.clip(train_lab, 0, None)], -1).astype(np.int16)
    t0 = time.perf_counter()
    model = train_cell_model([cube], [train_lab], [classes.names[i] for i in present], feature_config=cfg)
    write_cell_model(model_path, model)
    return {"train_seconds": time.perf_counter() - t0, "cells": grid.size}


def measure_classify(path: str, model_path: str, out: str) -> dict:
    """Decode-only baseline, then the whole ``aerialmap classify`` job, in this (fresh) process."""

    import resource

    import laspy

    from aerialmap.io.pointcloud import start_read
    from aerialmap.jobs.classify import classify_tool
    from aerialmap.pipeline import Timings
    from aerialmap.util import keep_freed_memory

    keep_freed_memory()  # as the CLI does
    sampler = PeakSampler()
    t0 = time.perf_counter()
    with laspy.open(path, laz_backend=laspy.LazBackend.LazrsParallel) as r:
        n_dec = sum(len(r.read_points(2_000_000)) for _ in range(-(-r.header.point_count // 2_000_000)))
    base = time.perf_counter() - t0
    sampler.window()
    rows: list[tuple[str, float, float, int]] = []

    def cpu_now() -> float:  # this process's threads and the read's helper process (once it has ended)
        ru = resource.getrusage(resource.RUSAGE_CHILDREN)
        return time.process_time() + ru.ru_utime + ru.ru_stime

    cpu = [cpu_now()]

    def hook(name: str) -> None:
        c = cpu_now()
        rows.append((name, 0.0, c - cpu[0], sampler.window()))
        cpu[0] = c

    timings = Timings(hook=hook)
    t0 = time.perf_counter()
    cpu[0] = cpu_now()
    # as the CLI: the file's decode started in a helper process (AERIALMAP_READ_HELPER=0: read here), the
    # job with its PNG preview
    reading = start_read(path, classification=False)
    helped = reading.helped
    r = classify_tool(path, model_path, out, timings=timings, reading=reading)
    dt = time.perf_counter() - t0
    peak = max(p for *_, p in rows)
    sampler.stop()
    rows = [(name, timings.stages[name], c, p) for name, _, c, p in rows]
    return {"points": r["points"], "decoded": n_dec, "baseline_seconds": base, "seconds": dt,
            "peak_rss_bytes": peak, "rows": rows, "cells": r["cells"], "read_helper": helped}


def measure_pca(path: str, with_open3d: bool) -> dict:
    """Seconds of the PCA methods on one file (the same sorted points and grid)."""
    import numpy as np

    from aerialmap.features.geometry import pca_moments, pca_open3d
    from aerialmap.features.stack import FeatureConfig, pca_rows, sort_points
    from aerialmap.grid import Grid
    from aerialmap.io.pointcloud import read_points

    cloud = read_points(path)
    cfg = FeatureConfig()
    grid = Grid.from_points(cloud.x, cloud.y, cfg.cell_size, cloud.crs)
    out = {}
    sp = sort_points(cloud, grid, cfg, ("pca",), None)
    idx = np.repeat(np.arange(grid.size), np.diff(sp.start))
    buf = np.empty(grid.shape + (3,), dtype=np.float32)
    pca_rows(sp, cfg, 0, 1, buf[:1], 0)  # compile both outside the timing
    pca_moments(sp.x[:1000], sp.y[:1000], sp.z[:1000], idx[:1000], grid, radius_m=cfg.pca_radius_m)
    t0 = time.perf_counter()
    pca_rows(sp, cfg, 0, grid.rows, buf, 0)
    out["radius (numba)"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    pca_moments(sp.x, sp.y, sp.z, None, grid, radius_m=cfg.pca_radius_m, start=sp.start)
    out["moments"] = time.perf_counter() - t0
    rates = {k: len(cloud) / v for k, v in out.items()}
    if with_open3d:
        # open3d's KD-tree is far slower: timed on the first 100 000 points in cell order (a compact block)
        part = slice(0, min(len(cloud), 100_000))
        sub = Grid.from_points(sp.x[part], sp.y[part], cfg.cell_size, cloud.crs)
        t0 = time.perf_counter()
        pca_open3d(sp.x[part], sp.y[part], sp.z[part], sub.flat_index(sp.x[part], sp.y[part]), sub,
                   radius_m=cfg.pca_radius_m)
        rates["open3d"] = (part.stop - part.start) / (time.perf_counter() - t0)
    return {"points": len(cloud), "points_per_second": rates}


CLI = "from aerialmap.cli import entry; entry()"
STARTUP = ("import aerialmap.cli as c; c._register_for(['classify']); import aerialmap.jobs.classify, "
           "aerialmap.io.raster")


def _timed(cmd: list[str]) -> tuple[float, float]:
    """Wall and CPU seconds (all threads) of a command in a fresh process."""
    import resource

    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    res = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if res.returncode != 0:
        raise SystemExit(f"error: {' '.join(cmd[:4])}... failed: {res.stderr[-400:]}")
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)


def whole_process(path: str, model: str, out: str, reps: int = 2) -> dict:
    """``aerialmap classify`` as users run it, in fresh processes (best of ``reps``), and the start-up alone."""
    import shutil

    runs, starts = [], []
    for _ in range(reps):
        shutil.rmtree(out, ignore_errors=True)
        load = os.getloadavg()[0]
        runs.append((*_timed([sys.executable, "-c", CLI, "classify", path, "--model", model, "-o", out, "-q"]), load))
        starts.append(_timed([sys.executable, "-c", STARTUP]))
    wall, cpu, load = min(runs)
    return {"seconds": wall, "cpu_seconds": cpu, "load": load, "startup_seconds": min(starts)[0],
            "startup_cpu_seconds": min(starts)[1]}


def paired(path: str, model: str, against: str, work: Path, reps: int = 3) -> dict:
    """``aerialmap classify FILE --model M --no-probabilities`` in fresh processes, alternately with this
    checkout and with the one in ``against`` (its aerialmap first on PYTHONPATH, e.g. a git worktree of the
    commit before a change): wall and CPU seconds (its child processes included) and the load average of
    each run, and the medians."""
    import resource
    import shutil
    import statistics

    env_new = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    env_old = dict(os.environ, PYTHONPATH=str(Path(against).resolve()))
    out: dict[str, list] = {"new": [], "old": []}
    for i in range(reps):
        for name, env in (("old", env_old), ("new", env_new)) if i % 2 == 0 else (("new", env_new), ("old", env_old)):
            dest = work / f"paired_{name}"
            shutil.rmtree(dest, ignore_errors=True)
            r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
            load = os.getloadavg()[0]
            t0 = time.perf_counter()
            res = subprocess.run([sys.executable, "-c", CLI, "classify", path, "--model", model, "--no-probabilities",
                                  "-o", str(dest), "-q"], env=env, capture_output=True, text=True)
            wall = time.perf_counter() - t0
            if res.returncode != 0:
                raise SystemExit(f"error: classify with {name} failed: {res.stderr[-400:]}")
            r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
            cpu = (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)
            out[name].append((wall, cpu, load))
            print(f"{name}: wall {wall:6.2f} s, CPU {cpu:6.2f} s, load {load:4.1f}", flush=True)
    return {k: {"wall_median": statistics.median(w for w, _, _ in v),
                "cpu_median": statistics.median(c for _, c, _ in v), "runs": v} for k, v in out.items()}


def _child(args: list[str]) -> dict:
    cmd = [sys.executable, __file__, "--child", *args]
    res = subprocess.run(cmd, capture_output=True, text=True, check=True)
    return json.loads(res.stdout.strip().splitlines()[-1])


def _prepare(n: int, work: Path) -> tuple[str, Path]:
    """The survey of ``n`` points and a model trained on it (both made once, kept in ``work``)."""
    print(f"generating {n:,} points ...", file=sys.stderr, flush=True)
    path = str(generate(n, work))
    model = work / f"model_{n}.aerialmap"
    if not model.exists():
        print(f"training a model on {n:,} points ...", file=sys.stderr, flush=True)
        _child(["train", path, str(model)])
    return path, model


def warm_up(work: Path, n: int = WARM_UP_POINTS) -> None:
    """One classify of a small survey in a fresh process before anything is timed.

    numba compiles every kernel the first time it runs after an install and caches the machine code next to
    the sources; later processes load it. Without this the first size measured would carry that one-time
    cost (about 9 s on this VM) instead of the steady state a user sees from the second job on.
    """
    path, model = _prepare(n, work)
    t0 = time.perf_counter()
    _child(["classify", path, str(model), str(work / f"classify_{n}")])
    print(f"warm-up: classify of {n:,} points in a fresh process {time.perf_counter() - t0:.2f} s (on the first "
          "run after an install this includes numba compiling its kernels, cached from then on)")


def mosaic(files: list[str], n: int, path: Path) -> Path:
    """A tile of at least ``n`` points made of copies of real LAS/LAZ tiles, side by side (made once).

    Real files compress far better than the synthetic survey (their colours and intensities are correlated
    from point to point), so the decode floor and the density differ; the copies keep that compression.
    Each copy of the files' union is shifted by whole multiples of its width and height.
    """
    if path.exists():
        return path
    import laspy
    import numpy as np

    las = [laspy.read(f) for f in files]
    h0 = las[0].header
    if any(x.header.point_format != h0.point_format for x in las):
        raise SystemExit(f"error: {', '.join(files)} mix point formats; pass tiles of one format")
    ints = [np.concatenate([np.round((getattr(x, c) - h0.offsets[k]) / h0.scales[k]).astype(np.int64)
                            for x in las]) for k, c in enumerate("xyz")]
    recs = np.concatenate([x.points.array for x in las])
    width = int(ints[0].max() - ints[0].min()) + 1
    height = int(ints[1].max() - ints[1].min()) + 1
    copies = -(-n // len(recs))
    nx = int(np.ceil(np.sqrt(copies)))
    parts = []
    for c in range(copies):
        a = recs.copy()
        a["X"], a["Y"], a["Z"] = ints[0] + (c % nx) * width, ints[1] + (c // nx) * height, ints[2]
        parts.append(a)
    hdr = laspy.LasHeader(point_format=h0.point_format, version=h0.version)
    hdr.scales, hdr.offsets = h0.scales, h0.offsets
    hdr.vlrs.extend(v for v in h0.vlrs if not isinstance(v, laspy.vlrs.known.ExtraBytesVlr))
    out = laspy.LasData(hdr, points=laspy.ScaleAwarePointRecord(np.concatenate(parts), h0.point_format,
                                                                  h0.scales, h0.offsets))
    out.update_header()
    tmp = path.with_suffix(".part.laz")
    out.write(str(tmp), laz_backend=laspy.LazBackend.LazrsParallel)
    tmp.replace(path)
    return path


def report(cl: dict, title: str) -> dict:
    """Print one classify measurement as a table; return its summary."""
    pts = cl["points"]
    pps = pts / cl["seconds"]
    read = "helper process" if cl.get("read_helper") else "in process"
    print(f"\n{title}: {pts:,} points, {cl['cells']:,} cells (cpu count {os.cpu_count()}, load "
          f"{os.getloadavg()[0]:.1f}); baseline: laspy decode {cl['baseline_seconds']:.2f} s "
          f"({pts / cl['baseline_seconds'] / 1e6:.2f} M points/s); read by {read}")
    print(f"{'stage':14s} {'seconds':>8s} {'cpu s':>7s} {'M pts/s':>8s} {'x decode':>9s} {'peak MB':>8s} "
          f"{'B/point':>8s}")
    for name, dt, c, peak in cl["rows"]:
        print(f"{name:14s} {dt:8.2f} {c:7.2f} {pts / max(dt, 1e-9) / 1e6:8.2f} {dt / cl['baseline_seconds']:9.2f} "
              f"{peak / 2**20:8.0f} {peak / pts:8.0f}")
    print(f"{'classify*':14s} {cl['seconds']:8.2f} {'':7s} {pps / 1e6:8.2f} "
          f"{cl['seconds'] / cl['baseline_seconds']:9.2f} {cl['peak_rss_bytes'] / 2**20:8.0f} "
          f"{cl['peak_rss_bytes'] / pts:8.0f}")
    print("* whole 'aerialmap classify' job: read, ground, features, 2 context iterations, rasters written")
    return {"points": pts, "points_per_second": round(pps), "peak_rss_bytes": cl["peak_rss_bytes"],
            "bytes_per_point": round(cl["peak_rss_bytes"] / pts, 1), "read_helper": bool(cl.get("read_helper"))}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", default="1000000,10000000")
    ap.add_argument("--work", default="out/bench")
    ap.add_argument("--real", default=str(REAL_TILES),
                    help="folder of real LAS/LAZ tiles: a mosaic of their copies, as large as the largest size, "
                         "is measured too (skipped when the folder is absent or the value is empty)")
    ap.add_argument("--child", nargs="*")
    ap.add_argument("--against", help="a checkout of another commit (e.g. a git worktree): only time 'aerialmap "
                    "classify' of --file with --model, whole process, alternately with this checkout and that one")
    ap.add_argument("--file", help="with --against: the LAS/LAZ file")
    ap.add_argument("--model", help="with --against: the model file")
    ap.add_argument("--reps", type=int, default=3, help="with --against: runs of each")
    a = ap.parse_args(argv)
    if a.against:
        if not (a.file and a.model):
            raise SystemExit("error: --against needs --file and --model")
        work = Path(a.work)
        work.mkdir(parents=True, exist_ok=True)
        import laspy

        with laspy.open(a.file) as r:
            n = int(r.header.point_count)
        res = paired(a.file, a.model, a.against, work, a.reps)
        for k in ("old", "new"):
            v = res[k]
            print(f"{k}: median wall {v['wall_median']:.2f} s, CPU {v['cpu_median']:.2f} s, "
                  f"{n / v['wall_median'] / 1e6:.2f} M points/s ({n:,} points)")
        print(json.dumps({"points": n, **res}))
        return 0
    if a.child:
        kind, *rest = a.child
        fn = {"train": train, "classify": measure_classify,
              "pca": lambda p, o3d: measure_pca(p, o3d == "1")}[kind]
        print(json.dumps(fn(*rest)))
        return 0
    work = Path(a.work)
    work.mkdir(parents=True, exist_ok=True)
    sizes = [int(s) for s in a.sizes.split(",")]
    warm_up(work)
    final = None
    for n in sizes:
        path, model = _prepare(n, work)
        cl = _child(["classify", path, str(model), str(work / f"classify_{n}")])
        final = report(cl, "synthetic survey")
        pc = _child(["pca", path, "1" if n == min(sizes) else "0"])
        base = pc["points_per_second"]["radius (numba)"]
        print("PCA method       M pts/s  x radius (time)")
        for name, rate in pc["points_per_second"].items():
            print(f"{name:15s} {rate / 1e6:8.3f} {base / rate:9.2f}")
    files = sorted(str(f) for f in Path(a.real).glob("*.la[sz]")) if a.real else []
    if files:
        n = max(sizes)
        print(f"mosaic of {len(files)} real tiles in {a.real} to {n:,} points ...", file=sys.stderr, flush=True)
        path = mosaic(files, n, work / f"real_mosaic_{n}.laz")
        model = work / f"model_real_{n}.aerialmap"
        if not model.exists():
            print("training a model on the mosaic ...", file=sys.stderr, flush=True)
            _child(["train", str(path), str(model)])
        cl = _child(["classify", str(path), str(model), str(work / f"classify_real_{n}")])
        real = report(cl, f"mosaic of real tiles ({a.real})")
        wp = whole_process(str(path), "lidarhd", str(work / f"cli_real_{n}"))
        pts = cl["points"]
        print(f"{'whole process':14s} {wp['seconds']:8.2f} {wp['cpu_seconds']:7.2f} {pts / wp['seconds'] / 1e6:8.2f} "
              f"{wp['seconds'] / cl['baseline_seconds']:9.2f}  (aerialmap classify --model lidarhd, fresh "
              f"process, best of 2, load {wp['load']:.1f}); start-up alone {wp['startup_seconds']:.2f} s, "
              f"{wp['startup_cpu_seconds']:.2f} CPU s")
        real["whole_process"] = {"points_per_second": round(pts / wp["seconds"]), **{k: round(v, 3)
                                 for k, v in wp.items()}}
        final["real_mosaic"] = real
    print(json.dumps(final))
    return 0


if __name__ == "__main__":
    sys.exit(main())
