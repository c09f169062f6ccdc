"""Benchmark of the batch job against ``classify``: the same points as one merged file and as tiles.

Usage::

    .venv/bin/python scripts/bench_batch.py [--points 5000000] [--sizes 50,200,1000] [--work /tmp/bench_batch]
                                            [--runs sync,default,local1,local2,ext1,ext2] [--cost]
                                            [--snapshot DIR [--base REV]] [--real DIR | --no-real]

A synthetic survey (``synth.aerial``, a 2 km x 120 m strip of about ``--points`` points, so that 1 km tiles
are more than one) is written once as one LAZ file, then cut on lattices of each ``--sizes`` (metres) into
LAZ tiles holding the same point records. A model (default features and network, ``asprs`` classes) is
trained once on a part of it (not timed). Then, in one run of this script, each measurement in a fresh
process, timed from its start to its exit (imports, numba caches, model load, cluster start included), with
its CPU seconds (the process and its children; for ``ext*`` also the cluster's processes during the run):

* ``classify`` of the merged file (``aerialmap classify FILE --model M --no-probabilities``): the baseline;
* ``aerialmap run`` of the tiles with the same products (``vehicle: null``, ``output.dtm: true``: classes,
  DTM and geometry layer per tile, plus their mosaics, which classify does not make). With ``--cost`` the
  jobs also write ``ugv`` cost rasters and the baseline is ``classify`` + ``costmap`` of the merged file
  (the seconds of the two processes added).
* runs: ``sync`` (this process), ``default`` (no ``--scheduler``: what users get; ``auto`` resolves to
  ``sync`` on 2 cores or fewer), ``localN`` (a LocalCluster of N workers sharing the cores: one worker on
  2 cores gets both), ``extN`` (an external ``dask scheduler`` and N ``dask worker --nthreads 1`` processes
  with ``NUMBA_NUM_THREADS=1``, worker i pinned to core i by ``taskset``, the timed client pinned to the
  same N cores, the cluster started and its workers registered before the timed run): ``ext2 / ext1`` is
  the scale-out from one core to two, ``local2 / local1`` is not (both use every core).

Printed per tiling: seconds, CPU seconds, points/s, the ratio to ``classify`` (wall and CPU), and
``local2 / local1``, ``ext2 / ext1``; peak memory per worker (the largest ``VmHWM`` a tile or ground block
of the run reports, and that above a warm-up baseline (a sync run of the smallest tile) per point of the
largest unit of work with its halo and of the largest ground block with its halo; for 1 km tiles the
smallest tile is itself large, so that baseline is too high); the run report's job stages and the number
of units. Then the same for real LiDAR HD tiles (by default ``../shared/data/lidar/ign_tiles``): copies of
them side by side as ``bench_pipeline.py`` makes them (``--points`` points), cut at 200 m and 50 m. The load
average of the machine is printed before and after every measurement: the machine may be shared, ratios
are only meaningful within one run. ``--snapshot DIR`` times a copy of the package, so that edits of the
checkout during the run (a shared tree) neither change what is timed nor make processes recompile their
numba kernels; with ``--base REV`` a second copy holds the package at git revision ``REV`` (the files under
``--base-paths``, default ``aerialmap/batch``, that differ), timed by the runs named ``NAME@base``
(``--runs sync,sync@base,sync,sync@base``: old against new in one run, alternating). ``classify`` in
``--runs`` times the baseline again there (``--runs sync,classify,sync,classify,sync``): each run's ratio
is to the ``classify`` timed last before it (its row's ``classify_seconds``), so a machine whose speed
drifts during the run (a shared host) is compared within minutes. The last line is one JSON object of
every figure.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import resource
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
REAL_TILES = HERE.parents[0].parent / "shared" / "data" / "lidar" / "ign_tiles"
# -P: the working directory is not put first on sys.path (with -c or -m it is), so the package imported is
# the --snapshot copy (PYTHONPATH) or the installed one, never the checkout the script runs from by accident
CLI = [sys.executable, "-P", "-c", "from aerialmap.cli import entry; entry()"]


def load() -> str:
    return " ".join(f"{v:.1f}" for v in os.getloadavg())


def make_strip(path: Path, points: int, seed: int = 2) -> Path:
    """A synthetic 2 km x 120 m survey of about ``points`` points as one LAZ file (made once)."""
    if path.exists():
        return path
    from aerialmap.io.synth import write_survey
    from aerialmap.synth.aerial import POINTS_PER_PULSE, SurveyConfig, make_survey

    w, h = 2000.0, 120.0
    density = points / (w * h * POINTS_PER_PULSE)
    cfg = SurveyConfig(size_m=(w, h), origin=(500000.0, 4100000.0), density_per_m2=density, seed=seed)
    path.parent.mkdir(parents=True, exist_ok=True)
    return write_survey(make_survey(cfg), path)


def cut(merged: Path, size: float, folder: Path) -> list[Path]:
    """The merged file's point records cut on a lattice of ``size`` m (origin 0, 0) into LAZ tiles."""
    import laspy
    import numpy as np

    done = folder / "done.json"
    if done.is_file():
        return [Path(p) for p in json.loads(done.read_text())]
    folder.mkdir(parents=True, exist_ok=True)
    las = laspy.read(str(merged))
    ix = np.floor(np.asarray(las.x) / size).astype(np.int64)
    iy = np.floor(np.asarray(las.y) / size).astype(np.int64)
    key = (ix - ix.min()) * (iy.max() - iy.min() + 1) + (iy - iy.min())
    order = np.argsort(key, kind="stable")
    ks, starts = np.unique(key[order], return_index=True)
    paths = []
    for _k, a, b in zip(ks, starts, list(starts[1:]) + [order.size], strict=True):
        sel = np.sort(order[a:b])  # the file's own order inside each tile
        x0 = int(ix[sel[0]]) * size
        y0 = int(iy[sel[0]]) * size
        out = laspy.LasData(las.header)
        out.points = las.points[sel]
        p = folder / f"t_{int(x0)}_{int(y0)}.laz"
        out.write(str(p))
        paths.append(p)
    done.write_text(json.dumps([str(p) for p in paths]))
    return paths


def job_file(folder: Path, tiles: Path, out: Path, model: Path, cost: bool = False) -> Path:
    """The job: by default the products ``classify`` writes (classes, DTM, geometry layer), no cost;
    ``cost``: the ``ugv`` cost rasters too (and no DTM), as a survey job would run."""
    import yaml

    doc = {"tiles": str(tiles / "*.laz"), "train": {"model": str(model)}, "output": {"dir": str(out)}}
    if cost:
        doc["vehicle"] = "ugv"
    else:
        doc["vehicle"] = None
        doc["output"]["dtm"] = True
    path = folder / "job.yaml"
    path.write_text(yaml.safe_dump(doc))
    return path


def children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def group_cpu(pgids: set[int]) -> float:
    """CPU seconds of the live processes of the process groups ``pgids`` (and of their reaped children)."""
    tick = os.sysconf("SC_CLK_TCK")
    total = 0.0
    for st in Path("/proc").glob("[0-9]*/stat"):
        try:
            f = st.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(f[2]) in pgids:  # fields after the name: state ppid pgrp ...; utime stime cutime cstime
            total += sum(int(v) for v in f[11:15]) / tick
    return total


LAST_CPU: list[float] = [0.0]  # CPU seconds of the last timed command (and of its cluster's processes)


def timed(cmd: list[str], env: dict | None = None, cluster=None) -> tuple[float, str]:
    before = load()
    c0 = children_cpu() + (cluster.cpu() if cluster else 0.0)
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
    wall = time.perf_counter() - t0
    LAST_CPU[0] = children_cpu() + (cluster.cpu() if cluster else 0.0) - c0
    if proc.returncode != 0:
        raise SystemExit(f"failed: {' '.join(c for c in cmd if c not in CLI)}\n{proc.stderr[-3000:]}")
    return wall, f"{before} -> {load()}"


DASK = [sys.executable, "-P", "-m"]


def pin(cores: str) -> list[str]:
    """``taskset -c CORES`` (nothing when taskset is missing)."""
    return ["taskset", "-c", cores] if shutil.which("taskset") else []


@contextlib.contextmanager
def external_cluster(work: Path, n: int, base_env: dict | None = None):
    """An external Dask scheduler and ``n`` workers of ONE core each (``dask worker --nthreads 1``,
    ``NUMBA_NUM_THREADS=1``, worker ``i`` pinned to core ``i``), started (workers registered) before the timed
    run and stopped after it; yields the scheduler address and the cores of the job (``0`` .. ``n - 1``),
    which the timed client is pinned to as well, so that one worker has one core for the whole job."""
    from distributed import Client

    sfile = work / "scheduler.json"
    sfile.unlink(missing_ok=True)
    env = dict(base_env or os.environ, NUMBA_NUM_THREADS="1", OMP_NUM_THREADS="1")
    cores = f"0-{n - 1}"
    logs = open(work / "cluster.log", "w")  # noqa: SIM115 - closed below
    procs = [subprocess.Popen(pin(cores) + DASK + ["distributed.cli.dask_scheduler", "--scheduler-file",
                                                   str(sfile), "--no-dashboard", "--host", "127.0.0.1"],
                              stdout=logs, stderr=logs, env=env, start_new_session=True)]
    try:
        for _ in range(600):
            if sfile.is_file():
                break
            time.sleep(0.1)
        procs += [subprocess.Popen(pin(str(i)) + DASK + ["distributed.cli.dask_worker", "--scheduler-file",
                                                         str(sfile), "--nthreads", "1", "--nworkers", "1",
                                                         "--no-dashboard", "--memory-limit", "4GB",
                                                         "--preload", "aerialmap.batch.tilework"],
                                   stdout=logs, stderr=logs, env=env, start_new_session=True)
                  for i in range(n)]
        with Client(scheduler_file=str(sfile), timeout="60s") as c:
            c.wait_for_workers(n, timeout=120)
            address = c.scheduler.address
        pgids = {p.pid for p in procs}

        class Cluster:
            def cpu(self) -> float:
                return group_cpu(pgids)
        yield address, cores, Cluster()
    finally:
        for p in reversed(procs):
            with contextlib.suppress(ProcessLookupError):
                os.killpg(p.pid, signal.SIGTERM)
        for p in procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()
        logs.close()


BASE_PATH: list[str] = []  # --base: the folder holding the base revision's copy of the package


def run_env(r: str) -> dict:
    """The environment of run ``r``: ``NAME@base`` times the base revision's copy of the package."""
    env = dict(os.environ)
    env.pop("AERIALMAP_SCHEDULER", None)
    if r.endswith("@base"):
        if not BASE_PATH:
            raise SystemExit(f"run {r}: give --base REV (with --snapshot)")
        env["PYTHONPATH"] = os.pathsep.join([BASE_PATH[0]] + [v for v in [os.environ.get("PYTHONPATH")] if v])
    return env


def timeline(rep: dict) -> dict:
    """Seconds from the job's start (its report's ``started``): the ground blocks' spans, the first unit's
    start, the last unit's end and the end of the run (mosaics, catalog: what follows the units)."""
    t0 = rep.get("started") or 0.0
    units = {(t["started"], t["ended"]) for t in rep["tiles"] if t.get("started")}
    if not t0 or not units:
        return {}
    blocks = [(round(b["started"] - t0, 2), round(b["ended"] - t0, 2)) for b in rep.get("blocks", [])
              if b.get("started")]
    return {"blocks": blocks, "first_unit": round(min(u[0] for u in units) - t0, 2),
            "units_end": round(max(u[1] for u in units) - t0, 2), "end": round(rep.get("seconds", 0.0), 2)}


def run_tiling(name: str, merged: Path, paths: list[Path], model: Path, work: Path, runs: list[str],
               classify_row: dict, baseline_rss: int, cost: bool = False) -> list[dict]:
    rows = []
    n = classify_row["points"]
    for r in runs:
        if r == "classify":  # the baseline timed again: the runs after it are compared with this one
            classify_row = classify_merged(name, merged, model, work, n, cost=cost)
            rows.append(classify_row)
            continue
        out = work / f"out_{name}_{r.replace('@', '_')}"
        shutil.rmtree(out, ignore_errors=True)  # a first run: every tile, mosaic and catalog made
        cfg = job_file(work, paths[0].parent, out, model, cost=cost)
        base = CLI + ["run", str(cfg), "--force", "-q"]
        env = run_env(r)
        kind = r.split("@")[0]
        if kind.startswith("ext"):  # an external cluster of one-core workers, started before the timed run
            with external_cluster(work, int(kind[3:]), env) as (address, cores, cluster):
                wall, ld = timed(pin(cores) + base + ["--scheduler", address], env=env, cluster=cluster)
        else:
            sched = {"sync": ["--scheduler", "sync"], "default": []}.get(kind)
            if sched is None:  # localN: a LocalCluster of N workers sharing the cores
                sched = ["--scheduler", "local", "--workers", kind[5:]]
            wall, ld = timed(base + sched, env=env)
        rep = json.loads((out / "report.json").read_text())
        tiles = rep["tiles"]
        blocks = rep.get("blocks", [])
        peak = max([t.get("peak_rss", 0) for t in tiles] + [b.get("peak_rss") or 0 for b in blocks])
        tile_pts = max(t["halo_points"] for t in tiles)
        block_pts = max([b.get("points") or 0 for b in blocks] + [0])
        row = {"tiling": name, "run": r, "tiles": len(tiles), "points": n, "seconds": round(wall, 2),
               "cpu_seconds": round(LAST_CPU[0], 1), "classify_seconds": classify_row["seconds"],
               "cpu_ratio_to_classify": round(classify_row["cpu_seconds"] / max(LAST_CPU[0], 1e-9), 2),
               "points_per_s": round(n / wall), "ratio_to_classify": round(classify_row["seconds"] / wall, 2),
               "peak_rss_mb": round(peak / 2**20), "largest_tile_with_halo_points": tile_pts,
               "largest_ground_block_points": block_pts,
               "bytes_per_point_tile": round((peak - baseline_rss) / max(tile_pts, 1)),
               "bytes_per_point_block": round((peak - baseline_rss) / max(block_pts, 1)) if block_pts else None,
               "blocks": len(blocks), "units": len({t.get("unit") or t["name"] for t in tiles}),
               "stages": {k: round(v, 1) for k, v in rep.get("stages", {}).items()}, "load": ld}
        row["timeline"] = timeline(rep)
        rows.append(row)
        print(f"  {name:>10s} run {r:7s} {len(tiles):4d} tiles {wall:7.1f} s ({LAST_CPU[0]:5.1f} CPU s) "
              f"{n / wall / 1e6:6.2f} M pts/s "
              f"x{row['ratio_to_classify']:.2f} of classify (CPU x{row['cpu_ratio_to_classify']:.2f}); "
              f"peak {row['peak_rss_mb']} MB "
              f"({row['bytes_per_point_tile']} B/pt of {tile_pts:,} tile+halo pts; ground blocks {len(blocks)}, "
              f"largest {block_pts:,} pts; {row['units']} units) stages {row['stages']} load {ld}; "
              f"timeline {row['timeline']}", flush=True)
    by = {r["run"]: r for r in rows}
    for one, two in (("local1", "local2"), ("ext1", "ext2")):
        if one in by and two in by:
            by[two][f"ratio_to_{one}"] = round(by[one]["seconds"] / by[two]["seconds"], 2)
            what = "one-core workers (external cluster)" if one == "ext1" else "local workers (all cores each)"
            print(f"  {name:>10s} {two} / {one}: x{by[two][f'ratio_to_{one}']:.2f} ({what})", flush=True)
    return rows


def classify_merged(name: str, merged: Path, model: Path, work: Path, points: int, cost: bool = False) -> dict:
    """``classify`` of the merged file; with ``cost`` also ``costmap`` of its classes (``ugv``), the two
    processes' seconds added: the same products as a job with a vehicle."""
    out = work / f"classify_{name}"
    wall, ld = timed(CLI + ["classify", str(merged), "--model", str(model), "--out", str(out),
                            "--no-probabilities", "--overwrite", "-q"])
    cpu = LAST_CPU[0]
    what = "classify merged file"
    if cost:
        w2, ld2 = timed(CLI + ["costmap", str(out / "classes.tif"), "--out", str(out / "cost.tif"),
                               "--vehicle", "ugv", "--overwrite", "--no-preview"])
        wall, ld, what, cpu = wall + w2, f"{ld}; {ld2}", "classify + costmap merged file", cpu + LAST_CPU[0]
    row = {"tiling": name, "run": "classify" + ("+costmap" if cost else ""), "points": points,
           "seconds": round(wall, 2), "cpu_seconds": round(cpu, 1), "points_per_s": round(points / wall), "load": ld}
    print(f"  {name:>10s} {what} {wall:7.1f} s ({cpu:5.1f} CPU s) {points / wall / 1e6:6.2f} M pts/s load {ld}",
          flush=True)
    return row


def warm_baseline(paths: list[Path], model: Path, work: Path, cost: bool = False) -> int:
    """Peak memory of a worker that ran the job on the smallest tile alone (imports, numba, model)."""
    small = min(paths, key=lambda p: p.stat().st_size)
    folder = work / "warm_tiles"
    shutil.rmtree(folder, ignore_errors=True)
    folder.mkdir(parents=True)
    shutil.copy(small, folder / small.name)
    out = work / "warm_out"
    timed(CLI + ["run", str(job_file(work, folder, out, model, cost)), "--force", "-q", "--scheduler", "sync"])
    rep = json.loads((out / "report.json").read_text())
    return max([t.get("peak_rss", 0) for t in rep["tiles"]] + [b.get("peak_rss") or 0 for b in rep["blocks"]])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--points", type=int, default=5_000_000)
    p.add_argument("--sizes", default="50,200,1000")
    p.add_argument("--runs", default="sync,default,local1,local2,ext1,ext2")
    p.add_argument("--cost", action="store_true", help="the jobs also write ugv cost rasters (classify does not)")
    p.add_argument("--work", default="/tmp/bench_batch")
    p.add_argument("--real", default=str(REAL_TILES))
    p.add_argument("--no-real", action="store_true")
    p.add_argument("--real-sizes", default="200,50")
    p.add_argument("--snapshot", metavar="DIR",
                   help="copy the aerialmap package (and its numba caches) to DIR and time that copy: edits of "
                        "the tree during the run (a shared checkout) then neither change what is timed nor make "
                        "a process recompile its kernels")
    p.add_argument("--base", metavar="REV",
                   help="with --snapshot: also a copy of the package at git revision REV (the snapshot with the "
                        "files under --base-paths that differ taken from REV), timed by the runs named NAME@base, "
                        "e.g. --runs sync,sync@base,sync,sync@base: old against new in one run, alternating")
    p.add_argument("--base-paths", default="aerialmap/batch",
                   help="with --base: the paths whose files are taken from REV (default aerialmap/batch: other "
                        "files, e.g. other engineers' uncommitted kernels in a shared checkout, stay the same in "
                        "both copies)")
    args = p.parse_args()
    if args.base and not args.snapshot:
        raise SystemExit("--base needs --snapshot DIR")
    if args.snapshot:
        snap = Path(args.snapshot)
        shutil.rmtree(snap / "aerialmap", ignore_errors=True)
        shutil.copytree(HERE.parent / "aerialmap", snap / "aerialmap")  # copy2: mtimes kept, caches valid
        if args.base:
            base_root = snap / "base"
            shutil.rmtree(base_root, ignore_errors=True)
            shutil.copytree(snap / "aerialmap", base_root / "aerialmap")
            changed = subprocess.run(["git", "-C", str(HERE.parent), "diff", "--name-only", args.base, "--",
                                      *args.base_paths.split(",")],
                                     capture_output=True, text=True, check=True).stdout.split()
            for rel in changed:
                shown = subprocess.run(["git", "-C", str(HERE.parent), "show", f"{args.base}:{rel}"],
                                       capture_output=True)
                dest = base_root / rel
                if shown.returncode != 0:  # not in REV
                    dest.unlink(missing_ok=True)
                    continue
                dest.parent.mkdir(parents=True, exist_ok=True)
                dest.write_bytes(shown.stdout)
            BASE_PATH.append(str(base_root))
            print(f"base {args.base}: {len(changed)} files differ ({', '.join(changed[:8])})", flush=True)
        os.environ["PYTHONPATH"] = os.pathsep.join([str(snap)] + [v for v in [os.environ.get("PYTHONPATH")] if v])
        print(f"timing the copy of the package in {snap}", flush=True)
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    runs = args.runs.split(",")
    import laspy
    from bench_pipeline import mosaic

    result: dict = {"cpu_count": os.cpu_count(), "load_start": load(), "rows": []}
    print(f"bench_batch: {os.cpu_count()} cores, load {load()}", flush=True)
    surveys = [("synthetic", make_strip(work / f"strip_{args.points}.laz", args.points),
                [float(s) for s in args.sizes.split(",") if s])]  # --sizes "": the real tiles only
    real = Path(args.real)
    if not args.no_real and real.is_dir() and sorted(real.glob("*.la[sz]")):
        files = [str(f) for f in sorted(real.glob("*.la[sz]"))]
        surveys.append(("lidarhd", mosaic(files, args.points, work / f"real_{args.points}.laz"),
                        [float(s) for s in args.real_sizes.split(",") if s]))
    for label, merged, sizes in surveys:
        n = int(laspy.open(str(merged)).header.point_count)
        model = work / f"model_{label}.pt"
        if not model.exists():
            subprocess.run([sys.executable, "-c", f"import sys; sys.path.insert(0, {str(HERE)!r}); "
                            f"from bench_pipeline import train; train({str(merged)!r}, {str(model)!r})"],
                           check=True, capture_output=True)
        print(f"{label}: {n:,} points in {merged}", flush=True)
        for size in sizes:
            name = f"{label}_{int(size)}m"
            paths = cut(merged, size, work / f"tiles_{label}_{int(size)}")
            base = warm_baseline(paths, model, work, args.cost)
            cl = classify_merged(name, merged, model, work, n, args.cost)
            result["rows"].append(cl)
            result["rows"] += run_tiling(name, merged, paths, model, work, runs, cl, base, args.cost)
    result["load_end"] = load()
    print(json.dumps(result))


if __name__ == "__main__":
    main()
