"""Benchmark of the batch job: throughput with 1 and 2 local workers, and peak memory for 4 vs 16 tiles.

Usage::

    .venv/bin/python scripts/bench_batch.py [--points 20000000] [--tiles 16] [--workers 1,2]
                                            [--tile-points 150000] [--out /tmp/bench_batch]

Throughput: a synthetic survey of ``--points`` points split into ``--tiles`` LAZ tiles is classified and
priced by ``run_job`` (model given, so training is not timed) on a Dask LocalCluster with each worker count;
points per second of the whole job (index, tiles, mosaics) and per stage (summed over tiles, per worker)
are printed, with the ratio to the first worker count as the baseline of the same process.

Memory: surveys of 4 and of 16 tiles of ``--tile-points`` points each are run by ``scheduler: sync`` in a
fresh child process; its peak RSS (``VmHWM``), against the peak of a warm-up job on a small cut (imports,
model, numba compilation), shows whether memory grows with the survey (it must not: a tile is read with its
halo by bounding box, nothing survey-wide is held).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import resource
import subprocess
import sys
import time
import warnings
from pathlib import Path

log = logging.getLogger("bench_batch")


def make_survey_tiles(folder: Path, points: int, tiles: int, seed: int = 0) -> tuple[list[Path], int]:
    """A square synthetic survey of about ``points`` points split into ``tiles`` (a square number) tiles."""
    from aerialmap.synth.aerial import config_for_points, make_tiles, write_survey

    n = int(round(math.sqrt(tiles)))
    if n * n != tiles:
        raise SystemExit(f"--tiles must be a square number, got {tiles}")
    folder.mkdir(parents=True, exist_ok=True)
    marker = folder / "done.json"
    if marker.is_file():
        d = json.loads(marker.read_text())
        if d["points_requested"] == points and d["tiles"] == tiles:
            return [Path(p) for p in d["paths"]], d["points"]
    parts = make_tiles(config_for_points(points, seed=seed), n, n)
    paths = [write_survey(t, folder / f"tile_{i:03d}.laz") for i, t in enumerate(parts)]
    total = sum(len(t) for t in parts)
    marker.write_text(json.dumps({"points_requested": points, "tiles": tiles, "points": total,
                                  "paths": [str(p) for p in paths]}))
    return paths, total


def train_small_model(tile: Path, out: Path, ground: str = "smrf") -> Path:
    """Default features (with the ``ground`` method) and network, trained briefly: inference cost is real."""
    from aerialmap.classify.context import ModelConfig
    from aerialmap.classify.mlp import MLPConfig
    from aerialmap.features.ground import GroundConfig
    from aerialmap.features.stack import FeatureConfig
    from aerialmap.pipeline import PipelineConfig, train_tool

    if out.is_file():
        return out
    cfg = PipelineConfig(classes="default", features=FeatureConfig(ground=GroundConfig(method=ground)),
                         model=ModelConfig(mlp=MLPConfig(steps=400)))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        train_tool([tile], out, config=cfg, truth="asprs")
    return out


def job(tiles: Path, out: Path, model: Path, scheduler: str, workers: int | None = None):
    from aerialmap.batch.config import JobConfig

    return JobConfig.model_validate({
        "tiles": str(tiles), "train": {"model": str(model)}, "vehicle": "ugv",
        "output": {"dir": str(out)}, "run": {"scheduler": scheduler, "workers": workers}})


def throughput(args) -> list[dict]:
    from aerialmap.batch.runner import run_job

    root = Path(args.out)
    paths, total = make_survey_tiles(root / f"survey_{args.points}_{args.tiles}", args.points, args.tiles)
    model = train_small_model(paths[len(paths) // 2], root / f"model_{args.ground}.pt", args.ground)
    rows = []
    for w in [int(v) for v in args.workers.split(",")]:
        t0 = time.perf_counter()
        rep = run_job(job(paths[0].parent, root / f"out_w{w}", model, "local", w), force=True)
        wall = time.perf_counter() - t0
        if not rep.ok:
            raise SystemExit(f"job failed: {rep.summary()}")
        stages: dict[str, float] = {}
        for t in rep.tiles:
            for k, v in t.stages.items():
                stages[k] = stages.get(k, 0.0) + v
        halo = max(t.halo_points for t in rep.tiles)
        rows.append({"workers": w, "points": total, "tiles": len(paths), "seconds": round(wall, 2),
                     "ground": args.ground, "largest_tile_with_halo_points": halo,
                     "points_per_s": round(total / wall), "job_stages_s": {k: round(v, 2) for k, v in
                                                                           rep.stages.items()},
                     "tile_stage_points_per_s_per_worker": {k: round(total / v) for k, v in stages.items()
                                                            if v > 0}})
        log.info("%d worker(s): %d points in %.1f s", w, total, wall)
    base = rows[0]["points_per_s"]
    for r in rows:
        r["ratio_to_first"] = round(r["points_per_s"] / base, 2)
    return rows


def peak_rss_kib() -> int:
    """Peak resident memory of this process (``VmHWM``: reset by exec, unlike ``ru_maxrss``, which a child
    inherits from the parent that forked it)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1])
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss


def child_memory(cfg_path: str) -> None:
    """Run one job in this (fresh) process with the sync scheduler; print its peak RSS as JSON."""
    from aerialmap.batch.config import JobConfig
    from aerialmap.batch.runner import run_job

    cfg = JobConfig.model_validate(json.loads(Path(cfg_path).read_text()))
    # warm-up on a small cut of the first tile: imports, model, numba compilation (a fixed cost, not a
    # per-tile one); its peak is the baseline the real job's peak is compared with
    from aerialmap.io.pointcloud import read_info, read_points, write_las

    first = cfg.tile_paths()[0]
    b = read_info(first).bounds
    small = write_las(Path(cfg.output.dir) / "warmup" / "small.laz",
                      read_points(first, bbox=(b[0], b[1], b[0] + 20.0, b[1] + 20.0)), point_format=7)
    run_job(cfg.model_copy(update={"tiles": str(small), "output": cfg.output.model_copy(
        update={"dir": Path(cfg.output.dir) / "warmup" / "out"})}), force=True)
    base_kib = peak_rss_kib()
    t0 = time.perf_counter()
    rep = run_job(cfg, force=True)
    peak_kib = peak_rss_kib()
    print(json.dumps({"ok": rep.ok, "seconds": round(time.perf_counter() - t0, 2),
                      "points": rep.points_processed(), "baseline_rss_mb": round(base_kib / 1024, 1),
                      "peak_rss_mb": round(peak_kib / 1024, 1),
                      "largest_tile_with_halo_points": max(t.halo_points for t in rep.tiles)}))


def memory(args) -> list[dict]:
    root = Path(args.out)
    rows = []
    for n in (4, 16):
        paths, total = make_survey_tiles(root / f"mem_{n}", args.tile_points * n, n, seed=1)
        model = train_small_model(paths[0], root / f"model_mem_{args.memory_ground}.pt", args.memory_ground)
        cfg = root / f"mem_{n}.json"
        cfg.write_text(job(paths[0].parent, root / f"mem_out_{n}", model, "sync").model_dump_json())
        res = subprocess.run([sys.executable, __file__, "--child-memory", str(cfg)], capture_output=True,
                             text=True, check=True)
        d = json.loads(res.stdout.strip().splitlines()[-1])
        d.update({"tiles": n, "points_per_tile": total // n, "ground": args.memory_ground})
        rows.append(d)
        log.info("%d tiles: peak RSS %.0f MB", n, d["peak_rss_mb"])
    return rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--points", type=int, default=20_000_000)
    p.add_argument("--tiles", type=int, default=16)
    p.add_argument("--workers", default="1,2")
    p.add_argument("--tile-points", type=int, default=150_000)
    p.add_argument("--ground", choices=["smrf", "lowest"], default="smrf", help="ground method (throughput)")
    p.add_argument("--memory-ground", choices=["smrf", "lowest"], default="lowest",
                   help="ground method of the memory runs: 'lowest' has a 14 m halo, so tiles of a few 100 k "
                        "points are much wider than their halo (smrf's is about 84 m)")
    p.add_argument("--out", default="/tmp/bench_batch")
    p.add_argument("--skip-throughput", action="store_true")
    p.add_argument("--skip-memory", action="store_true")
    p.add_argument("--child-memory", help=argparse.SUPPRESS)
    args = p.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    logging.getLogger("laspy").setLevel(logging.CRITICAL)
    logging.getLogger("distributed").setLevel(logging.WARNING)
    if args.child_memory:
        child_memory(args.child_memory)
        return
    result = {}
    if not args.skip_throughput:
        result["throughput"] = throughput(args)
    if not args.skip_memory:
        result["memory"] = memory(args)
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
