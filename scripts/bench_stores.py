"""Benchmark of the batch's point stores alone: the tiles of a folder decoded into stores by two threads
(as the in-process scheduler writes them), in this process or with a :class:`~aerialmap.io.pointcloud.
DecodePool` of two helper processes, alternating; wall and CPU seconds (this process and its helpers).

    .venv/bin/python scripts/bench_stores.py /tmp/bench_batch/tiles_synthetic_50 [--rounds 3]

Run it under the bench lock (``flock /tmp/aerialmap_bench.lock ...``); the load average is printed.
"""

from __future__ import annotations

import argparse
import os
import resource
import shutil
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path


def cpu() -> float:
    s, c = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return s.ru_utime + s.ru_stime + c.ru_utime + c.ru_stime


def one(stores, helpers: bool) -> tuple[float, float, int]:
    from aerialmap.batch.execute import _decode_pool
    from aerialmap.batch.tilework import run_store

    for st in stores:
        shutil.rmtree(st.folder, ignore_errors=True)
    os.environ["AERIALMAP_READ_HELPER"] = "1" if helpers else "0"
    t0, c0 = time.perf_counter(), cpu()
    pool = _decode_pool(stores)
    try:
        with ThreadPoolExecutor(max_workers=2) as ex:
            docs = list(ex.map(lambda st: run_store(st, pool), stores))
    finally:
        helped = pool.helped if pool is not None else 0
        if pool is not None:
            pool.close()
    assert all(d["ok"] for d in docs)
    return time.perf_counter() - t0, cpu() - c0, helped


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("tiles", type=Path)
    p.add_argument("--rounds", type=int, default=3)
    args = p.parse_args()
    from aerialmap.batch.tiles import build_index, store_key
    from aerialmap.batch.tilework import StoreTask

    paths = sorted(args.tiles.glob("*.la[sz]"))
    index = build_index(paths)
    work = Path(tempfile.mkdtemp(prefix="bench_stores_"))
    stores = sorted([StoreTask(tile=t, folder=str(work / t.name), key=store_key(t, index.crs, 0.5), crs=index.crs,
                               cell_size=0.5) for t in index.tiles], key=lambda st: -st.tile.count)
    print(f"{len(stores)} stores, {sum(st.tile.count for st in stores):,} points; load {os.getloadavg()}",
          flush=True)
    one(stores, True)  # warm-up (page cache, numba kernels)
    for _ in range(args.rounds):
        for helpers in (False, True):
            wall, c, helped = one(stores, helpers)
            print(f"  {'helpers' if helpers else 'in-process':10s} {wall:6.2f} s wall {c:6.2f} CPU s "
                  f"({helped} files by the helpers) load {os.getloadavg()[0]:.1f}", flush=True)
    shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
