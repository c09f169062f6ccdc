"""A batch worker's warm-up: the compiled kernels of a unit of tiles loaded before its first task.

numba loads a kernel's machine code from its cache at the kernel's first call in a process (its first
kernel about 0.45 CPU s for numba's target registries, each further one tens of milliseconds; about
1 CPU s for everything a tile job calls). A Dask worker would pay that inside its first store, ground block
and unit, on the job's critical path and once per worker. :func:`warm_up_worker` instead runs a tiny batch
job (two synthetic tiles of 30 m x 30 m, the built-in model) in this process, in a temporary folder removed
afterwards, when the worker starts (``dask worker --preload aerialmap.batch.tilework``; the workers of a
local cluster, which start with the run, skip it): the stores, the ground filter, the features, the chain
and the writers then run on the job's data with their kernels loaded. Kernels of a dtype the warm-up did
not meet (a point format without colour, say) still load at their first call, as before. Only a head
start: a failure is logged at debug level and ignored. ``AERIALMAP_WORKER_WARMUP=0`` turns it off.
"""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
import tempfile
import time
from pathlib import Path
from unittest import mock

from ..io.early import READ_HELPER_ENV

log = logging.getLogger(__name__)

WARMUP_ENV = "AERIALMAP_WORKER_WARMUP"
_done = {"seconds": None}


def warm_up_worker() -> float | None:
    """Run the tiny job once per process; returns its seconds (``None``: off, already done or failed)."""
    if _done["seconds"] is not None or os.environ.get(WARMUP_ENV, "1") == "0":
        return None
    t0 = time.perf_counter()
    tmp = Path(tempfile.mkdtemp(prefix="aerialmap-warmup-"))
    try:
        # the stores decoded in this process, as a Dask worker's are (no helper processes)
        with _quiet(), mock.patch.dict(os.environ, {READ_HELPER_ENV: "0"}):
            _tiny_job(tmp)
    except Exception:  # noqa: BLE001 - only a head start: the real tasks load what they need
        log.debug("the worker's warm-up failed", exc_info=True)
        return None
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    _done["seconds"] = time.perf_counter() - t0
    log.debug("worker warm-up: %.2f s", _done["seconds"])
    return _done["seconds"]


def _tiny_job(d: Path) -> None:
    from ..io.synth import write_survey
    from ..synth.aerial import SurveyConfig, make_tiles
    from .config import JobConfig
    from .runner import run_job

    tiles = make_tiles(SurveyConfig(size_m=(60.0, 30.0), origin=(500000.0, 4100000.0), density_per_m2=6.0,
                                    seed=1), 2, 1)
    (d / "tiles").mkdir()
    for i, t in enumerate(tiles):
        # format 8: intensity, returns, RGB and NIR, the fields (and dtypes) of most aerial surveys
        write_survey(t, d / "tiles" / f"t{i}.laz", point_format=8)
    cfg = JobConfig.model_validate({"tiles": str(d / "tiles"), "vehicle": None, "train": {"model": "lidarhd"},
                                    "output": {"dir": str(d / "out"), "dtm": True}})
    report = run_job(cfg, scheduler="sync")
    if not report.ok:
        raise RuntimeError("the warm-up job failed")


@contextlib.contextmanager
def _quiet():
    """The tiny job's log records and warnings are not the worker's."""
    import warnings

    root = logging.getLogger("aerialmap")
    level = root.level
    root.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            yield
    finally:
        root.setLevel(level)
