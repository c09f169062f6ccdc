"""Execution of a batch run: the point stores, ground blocks and units of tiles on local cores or a Dask
cluster.

Units of tiles are independent tasks (:class:`~aerialmap.batch.tilework.UnitTask`) run by Dask distributed:
by default on a ``LocalCluster`` of worker *processes* on this machine (all cores), or on an existing
cluster given by its scheduler address. Dask rather than ``concurrent.futures``: one code path for one
machine and many; a worker that dies (killed, out of memory) is restarted by its nanny and its tasks are
rescheduled on the others, whereas a dead ``ProcessPoolExecutor`` worker breaks the whole pool; and
per-worker memory limits come for free. ``scheduler="sync"`` runs the tasks in this process.
"""

from __future__ import annotations

import contextlib
import logging
import os
import threading
import uuid
from collections.abc import Callable
from pathlib import Path

from ..errors import ConfigError
from .jobfile import AUTO_IN_PROCESS_CORES, SCHEDULER_ENV, default_scheduler, resolve_scheduler  # noqa: F401
from .report import TileRecord
from .tiles import store_status
from .tilework import GroundTask, StoreTask, TileTask, UnitTask, process_unit, run_ground, run_store, start_unit
from .warmup import WARMUP_ENV

log = logging.getLogger(__name__)

TileFunction = Callable[[TileTask], dict]


def _error_record(task: TileTask, message: str) -> dict:
    return TileRecord(name=task.tile.name, path=str(task.tile.path), status="error", points=task.tile.count,
                      error=message).to_dict()


# a local worker given two threads (one worker on two cores or more) runs at most one unit of tiles at a
# time (this resource) and a point store or a ground block beside it, as the sync scheduler overlaps them
TILE_RESOURCE = "tile"
# imported by every local worker as it starts (``dask worker --preload`` the same for a cluster of your own)
PRELOAD = "aerialmap.batch.tilework"


@contextlib.contextmanager
def dask_client(scheduler: str, *, workers: int | None = None, memory_limit: str | None = None, client=None):
    """A Dask client on a new LocalCluster (``scheduler == 'local'``) or on the scheduler at an address
    (``client``: one already connected there, e.g. the early reads'; it stays open).

    A local worker's compiled kernels get ``cores / workers`` threads; a worker with two cores or more
    gets two task threads and the :data:`TILE_RESOURCE` (one unit at a time), so that the mostly serial
    ground filter and the decoding of point stores run beside the tiles' parallel kernels."""
    from distributed import Client, LocalCluster

    if scheduler == "local":
        n = workers or os.cpu_count() or 1
        # each worker's compiled kernels share the cores with the other workers: no oversubscription
        cores = max(1, (os.cpu_count() or 1) // n)
        # no warm-up job (batch.warmup): these workers start with the run, so loading the kernels in it would
        # delay their first tasks as much as their first calls do (it pays where workers stand ready)
        env = {"NUMBA_NUM_THREADS": str(cores), "OMP_NUM_THREADS": str(cores), WARMUP_ENV: "0"}
        extra = {"resources": {TILE_RESOURCE: 1}} if cores >= 2 else {}
        with _quiet_shutdown(), LocalCluster(n_workers=n, threads_per_worker=2 if cores >= 2 else 1,
                                             processes=True, dashboard_address=None,
                                             memory_limit=memory_limit or "auto", silence_logs=logging.CRITICAL,
                                             env=env, preload=[PRELOAD], **extra) as cluster, \
                Client(cluster) as client:
            yield client
        return
    if client is not None:
        yield client
        return
    try:
        client = Client(scheduler, timeout="20s")
    except (OSError, TimeoutError, ValueError) as err:
        raise ConfigError(f"cannot reach the Dask scheduler at {scheduler} ({err}); start one with "
                          f"'dask scheduler', workers with 'dask worker {scheduler}'") from None
    with client:
        yield client


@contextlib.contextmanager
def _quiet_shutdown():
    """Silence the connection errors Dask logs while a local cluster closes after a successful run
    (``CommClosedError`` tracebacks of workers whose scheduler is already gone)."""
    names = ("distributed", "distributed.core", "distributed.comm", "distributed.worker", "distributed.nanny",
             "distributed.scheduler", "distributed.batched", "tornado.application", "asyncio")
    loggers = [logging.getLogger(n) for n in names]
    levels = [lg.level for lg in loggers]
    for lg in loggers:
        lg.setLevel(logging.CRITICAL)
    try:
        yield
    finally:
        for lg, lv in zip(loggers, levels, strict=True):
            lg.setLevel(lv)


def _after(fn: TileFunction | None, unit: UnitTask, *_dependencies,
           ground_ready: Callable[[], object] | None = None) -> list[dict]:
    """Run a unit once the ground block and the point stores it reads are done (Dask passes their
    results, which the unit reads from the files they wrote); ``fn``: the tile function of a unit of one.
    ``ground_ready`` (in-process): returns once the unit's ground block is done; the unit reads, sorts and
    runs its PCA kernel before it waits (:func:`~aerialmap.batch.tilework.process_unit`)."""
    if fn is None:
        return process_unit(unit, ground_ready)
    if ground_ready is not None:
        ground_ready()
    return [fn(unit.tasks[0])]


def execute(units: list[UnitTask], *, scheduler: str = "local", workers: int | None = None,
            memory_limit: str | None = None, tile_function: TileFunction | None = None,
            on_result: Callable[[TileTask, dict], None], stores: list[StoreTask] | None = None,
            grounds: list[GroundTask] | None = None, block_of: dict[str, str] | None = None,
            on_ground: Callable[[dict], None] | None = None, early=None) -> int:
    """Run the point stores, the ground blocks, then the units of tiles, and call
    ``on_result(task, record_dict)`` as each tile finishes; returns the worker count.

    Each kind runs largest first; a unit waits only for its own ground block and the stores it reads
    (``block_of``: tile name -> ground block name). A unit whose worker died more often than the
    scheduler allows (``distributed.scheduler.allowed-failures``) is reported as failed with the reason;
    the others go on. ``tile_function`` (units of one tile only) runs each tile instead of
    :func:`~aerialmap.batch.tilework.process_tile`. ``early``: the files decoded since before the run: an
    :class:`~aerialmap.io.early.EarlyReads` (in-process) or a :class:`~aerialmap.batch.early_dask.
    ClusterEarlyReads` on the Dask scheduler ``scheduler`` (its client is used when still connected);
    closed here in any case.
    """
    stores, grounds, block_of = stores or [], grounds or [], block_of or {}
    stores = sorted(stores, key=lambda st: -st.tile.count)
    grounds = sorted(grounds, key=lambda g: -g.points)
    units = sorted(units, key=lambda u: -u.points)
    from .early_dask import ClusterEarlyReads

    if scheduler == "sync":
        if isinstance(early, ClusterEarlyReads):  # (started for another scheduler)
            early.close()
            early = None
        _execute_sync(units, tile_function, on_result, stores, grounds, block_of, on_ground, early)
        return 1

    on_cluster = early if (isinstance(early, ClusterEarlyReads) and early.address == scheduler
                           and early.connected()) else None
    if early is not None and on_cluster is None:
        early.close()
    from distributed import as_completed
    from distributed.scheduler import KilledWorker

    with contextlib.ExitStack() as stack:
        if on_cluster is not None:
            stack.callback(on_cluster.close)
            on_cluster.prefer([st.tile.path for st in stores])
        client = stack.enter_context(dask_client(scheduler, workers=workers, memory_limit=memory_limit,
                                                 client=on_cluster.client if on_cluster else None))
        info = client.scheduler_info().get("workers", {})
        n_workers = len(info)
        if not units:
            return n_workers
        limited = bool(info) and all(TILE_RESOURCE in (w.get("resources") or {}) for w in info.values())
        res = {"resources": {TILE_RESOURCE: 1}} if limited else {}
        run_id = uuid.uuid4().hex[:8]
        # priorities: a ground block as soon as its stores are written (before the other stores: the
        # mostly serial filter then runs beside the decoding), the stores in the order the blocks need
        # them, then the units; the largest of each first
        rank = {}
        for i, g in enumerate(grounds):
            for n in g.stores:
                rank.setdefault(n, i)
        # a store whose file a worker decoded early takes those records as its argument (Dask weighs
        # their bytes: it runs the store where they are, and frees them once the store ran). A decode that
        # killed its workers fails its store as the store's own read of that file would.
        sf = {}
        for st in stores:
            early_rec = on_cluster.take(st.tile.path) if on_cluster is not None else None
            sf[st.tile.name] = client.submit(
                run_store, st, *([] if early_rec is None else [early_rec]), key=f"store-{st.tile.name}-{run_id}",
                pure=False,
                priority=2 * 2**40 + (len(grounds) - rank.get(st.tile.name, len(grounds))) * 2**34 + st.tile.count)
            early_rec = None  # held by the store's task only
        gf = {}
        for g in grounds:
            deps = [sf[n] for n in g.stores if n in sf and any(t.name == n for t in g.tiles)]
            gf[g.name] = client.submit(_after_ground, g, *deps, key=f"ground-{g.name}-{run_id}", pure=False,
                                       priority=3 * 2**40 + g.points)
        futures = {}
        for u in units:
            blocks = {block_of[t.tile.name] for t in u.tasks if block_of.get(t.tile.name) in gf}
            deps = [gf[b] for b in sorted(blocks)]
            reads = {n.name for t in u.tasks for n in t.neighbours if t.stores and n.name in t.stores}
            deps += [sf[n] for n in sorted(reads) if n in sf]
            name = u.name or u.tasks[0].tile.name
            fut = client.submit(_after, tile_function, u, *deps, key=f"unit-{name}-{run_id}", pure=False,
                                priority=2**40 + u.points, **res)
            futures[fut] = u
        for fut in as_completed(futures):
            u = futures[fut]
            try:
                results = fut.result()
            except KilledWorker:
                results = [_error_record(t, "the workers processing this tile died repeatedly (out of memory? "
                                            "raise the worker memory limit or use smaller tiles)")
                           for t in u.written]
            except Exception as err:  # noqa: BLE001 - report any worker-side failure for this unit
                results = [_error_record(t, f"{type(err).__name__}: {err}") for t in u.written]
            for t, r in zip(u.written, results, strict=True):
                on_result(t, r)
            fut.release()
        if on_ground:
            for f in gf.values():
                with contextlib.suppress(Exception):  # a block whose worker died is reported by its tiles
                    on_ground(f.result())
        if on_cluster is not None:
            with contextlib.suppress(Exception):
                on_cluster.used = sum(bool(d.get("early")) for d in client.gather(list(sf.values()), errors="skip"))
            log.debug("%d of %d point stores took their records decoded early", on_cluster.used, len(sf))
        del sf, gf
    return n_workers


def _execute_sync(units: list[UnitTask], fn: TileFunction | None, on_result, stores: list[StoreTask],
                  grounds: list[GroundTask], block_of: dict[str, str], on_ground, early=None) -> None:
    """In this process: the point stores two at a time (a small file decodes on one core), in the order
    the first ground block, then the units in their run order, need them; each ground block in a thread,
    one after the other, as soon as its stores are written (beside the decoding of the others); the units
    one at a time, block after block, each block's in spatial order, each as soon as the stores it reads
    are written: it reads, sorts and runs its PCA kernel while its block's ground may still run, and waits
    for the block's raster only then (the ground filter is mostly serial, the tiles' kernels use every
    core: as ``classify`` runs its ground model beside the PCA kernel). The next block's ground runs
    beside the units of the blocks done. A unit's tiles are written (rasters, then sidecars) in a writer
    thread while the next unit computes (one unit written at a time; units of up to
    :data:`WRITE_BEHIND_POINTS` points). ``early`` (the files decoded since
    the command started) is told which files the stores need, and closed with the store threads' helpers."""
    from concurrent.futures import ThreadPoolExecutor

    from ..features import ground as _ground  # noqa: F401 - numba and the filter, here before the threads use them

    units = sorted(units, key=_spatial_order(units))
    # the blocks largest first, as given (the smallest first saved no measurable time on 200 m and 50 m
    # tiles and cost 50-115 MB of peak memory, the large block's ground then running beside whole units)
    order = [g.name for g in grounds]
    run_order = sorted(units, key=lambda u: order.index(_block(u, block_of)) if _block(u, block_of) in order
                       else len(order))  # stable: each block's units stay in spatial order
    rank = {}
    for i, g in enumerate(grounds):  # the stores in the order the ground blocks need them
        for n in g.stores:
            rank.setdefault(n, i)
    need = {}
    for i, u in enumerate(run_order):  # then in the order the units read them
        for n in _reads(u):
            need.setdefault(n, i)
    stores = sorted(stores, key=lambda st: (rank.get(st.tile.name, len(grounds)),
                                            need.get(st.tile.name, len(run_order))))
    pool = _decode_pool(stores, early)
    if early is not None:  # the files decoded early first: their records are freed soonest (a store of
        # them only fills, sorts and writes), whichever block needs them
        stores = sorted(stores, key=lambda st: not early.holds(st.tile.path))
    with contextlib.ExitStack() as stack:
        if pool is not None:
            stack.callback(pool.close)
        store_pool = stack.enter_context(ThreadPoolExecutor(max_workers=2))
        ground_pool = stack.enter_context(ThreadPoolExecutor(max_workers=1))
        sf = {st.tile.name: store_pool.submit(run_store, st, pool) for st in stores}
        if pool is not None:  # the helpers stop once every store is written
            left = [len(sf)]
            lock = threading.Lock()

            def stored(_f) -> None:
                with lock:
                    left[0] -= 1
                    last = left[0] == 0
                if last:
                    pool.close()

            for f in sf.values():
                f.add_done_callback(stored)

        def wait_stores(names) -> None:
            for n in names:
                if n in sf:
                    sf[n].result()

        def ground(g: GroundTask) -> dict:
            wait_stores(g.stores)
            return run_ground(g)

        futures = {g.name: ground_pool.submit(ground, g) for g in grounds}
        reported: set[str] = set()

        def report_grounds(done_only: bool) -> None:  # in block order, each once, as they finish
            for g in grounds:
                f = futures[g.name]
                if g.name in reported:
                    continue
                if done_only and not f.done():
                    return
                reported.add(g.name)
                with contextlib.suppress(Exception):  # a block that raised is reported by its tiles
                    doc = f.result()
                    if on_ground:
                        on_ground(doc)

        writer = stack.enter_context(ThreadPoolExecutor(max_workers=1))
        writing = None  # (unit, future) of the unit being written in the writer thread

        def flush() -> None:  # the unit being written, once written, reported
            nonlocal writing
            if writing is not None:
                u, f = writing
                writing = None
                for t, r in zip(u.written, f.result(), strict=True):
                    on_result(t, r)

        for u in run_order:
            wait_stores([n for t in u.tasks for n in (t.stores or {})])
            b = _block(u, block_of)
            ready = futures[b].result if b in futures else None
            behind = fn is None and u.points <= WRITE_BEHIND_POINTS
            if not behind:  # a large unit computes with nothing else held
                flush()
            if fn is None:  # computed here; a small one written in the writer thread while the next computes
                finish = start_unit(u, ready)
            else:
                done = _after(fn, u, ground_ready=ready)
                finish = lambda done=done: done  # noqa: E731
            flush()
            if behind:
                writing = (u, writer.submit(finish))
            else:
                for t, r in zip(u.written, finish(), strict=True):
                    on_result(t, r)
            finish = done = None  # a unit written behind: its outputs held by the writer's task only
            report_grounds(done_only=True)
        flush()
        report_grounds(done_only=False)


# the in-process scheduler writes a unit of up to this many points in its writer thread while it computes the
# next one (a 200 m tile's writes took 0.10 s of its unit's 0.26 s, on fewer cores than the compute); a larger
# unit's outputs (e.g. 90 MB of geometry layer for a 1 km tile) would be held beside the next unit's peak, so
# it is written before the next starts
WRITE_BEHIND_POINTS = 1_000_000


def _decode_pool(stores: list[StoreTask], early=None):
    """Helper processes decoding the LAZ files of the stores to write (:class:`~aerialmap.io.pointcloud.
    DecodePool`: two, one per store thread, for the small files; and ``early``, the files decoded since the
    command started, told which files the stores need), or None when there is nothing for them."""
    from ..io.pointcloud import POOL_MAX_POINTS, DecodePool

    laz = [st for st in stores if str(st.tile.path).lower().endswith(".laz")
           and store_status(Path(st.folder), st.key) is None]
    if early is not None:
        early.prefer([st.tile.path for st in laz])  # the files not needed are dropped
        if not early.size:
            early.close()
            early = None
    small = [st for st in laz if 0 < st.tile.count <= POOL_MAX_POINTS]
    if not small and early is None:
        return None
    pool = DecodePool(min(2, len(small)), early=early)
    return pool if pool.size else None


def _reads(unit: UnitTask) -> list[str]:
    """The point stores a unit reads (its tiles' and their neighbours')."""
    return sorted({n for t in unit.tasks for n in (t.stores or {})})


def _spatial_order(units: list[UnitTask]) -> Callable[[UnitTask], tuple]:
    """Sort key of units from the north-west, row-major: by the band of :data:`~aerialmap.batch.mosaic.
    CHUNK` cells holding a unit's north edge, then west to east, so that consecutive units are neighbours
    (the order the early geometry mosaic needed; kept as a fixed, reproducible order). Outputs never depend
    on this order."""
    from ..grid import Grid
    from .mosaic import CHUNK

    grids = {id(u): [Grid.from_dict(t.tile_grid) for t in u.tasks] for u in units}
    if not grids:
        return lambda u: ()
    top = max(g.ymax for gs in grids.values() for g in gs)
    band = CHUNK * next(iter(grids.values()))[0].cell_size

    def key(u: UnitTask) -> tuple:
        gs = grids[id(u)]
        return (int((top - max(g.ymax for g in gs)) // band), min(g.xmin for g in gs), -u.points)

    return key


def _block(unit: UnitTask, block_of: dict[str, str]) -> str | None:
    return block_of.get(unit.tasks[0].tile.name)


def _after_ground(task: GroundTask, *_stores) -> dict:
    return run_ground(task)

