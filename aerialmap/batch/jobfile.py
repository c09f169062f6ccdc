"""What is known of a batch job before its heavy modules load: the scheduler it runs on, its tile files.

Only the standard library (and the job's YAML) here: ``aerialmap run`` asks :func:`early_job` which LAZ
files to start decoding in a helper process (:class:`aerialmap.io.early.EarlyReads`) while the command
imports the classification's modules (numba, scipy, the kernels), about a second on one core.
"""

from __future__ import annotations

import glob
import os
from pathlib import Path

from ..errors import ConfigError

LAS_SUFFIXES = (".las", ".laz")

SCHEDULER_ENV = "AERIALMAP_SCHEDULER"

# ``auto`` runs in this process up to this many cores: on 2 cores a LocalCluster of two workers cost 6.5 CPU s
# more than the in-process run for a 5 M point survey (three processes' start, imports and kernel loads), and
# was 1.3-1.5x slower (docs/batch.md, 2026-12-22, third round)
AUTO_IN_PROCESS_CORES = 2


def default_scheduler(configured: str | None = None) -> str:
    """The scheduler when none is given on the command line.

    ``$AERIALMAP_SCHEDULER`` (e.g. a cluster address), else ``configured`` (the job config's), else ``auto``.
    """
    return os.environ.get(SCHEDULER_ENV) or configured or "auto"


def resolve_scheduler(scheduler: str, workers: int | None = None, cores: int | None = None) -> str:
    """``auto``: ``sync`` (this process, its kernels on every core) on a machine of at most
    :data:`AUTO_IN_PROCESS_CORES` cores when no worker count is asked for, else ``local`` (a LocalCluster);
    any other scheduler is returned as it is."""
    if scheduler != "auto":
        return scheduler
    cores = cores or os.cpu_count() or 1
    return "sync" if workers is None and cores <= AUTO_IN_PROCESS_CORES else "local"


def _is_url(item) -> bool:
    return isinstance(item, str) and item[:8].lower().startswith(("http://", "https://"))


def find_tiles(spec: str | list[str]) -> list[Path]:
    """Expand a folder, a glob or a list of files/globs to the sorted unique LAS/LAZ files it names."""
    items = [spec] if isinstance(spec, str) else list(spec)
    found: list[Path] = []
    for item in items:
        if _is_url(item):  # read by range requests or fetched into the cache when read
            from ..io import remote

            found.append(remote.as_source(item))
            continue
        p = Path(item)
        if p.is_dir():
            found += [q for q in p.iterdir() if q.is_file() and q.suffix.lower() in LAS_SUFFIXES]
        elif glob.has_magic(item):
            found += [Path(q) for q in glob.glob(item, recursive=True)
                      if Path(q).is_file() and Path(q).suffix.lower() in LAS_SUFFIXES]
        elif p.exists():
            found.append(p)
        else:
            raise ConfigError(f"tiles: {item} does not exist (give a folder, a glob or LAS/LAZ files)")
    unique = sorted({q.resolve() for q in found}, key=str)
    if not unique:
        raise ConfigError(f"tiles: no .las/.laz file found in {spec!r}; check the folder or glob")
    return unique


def is_address(scheduler: str) -> bool:
    """A Dask scheduler's address (``tcp://host:8786``, ``host:8786``, ``tls://...``): not ``sync``, ``local``
    or ``auto``, as the run takes it."""
    return scheduler not in ("sync", "local", "auto")


def _local_laz(items) -> list[Path]:
    """The local LAZ files among ``items`` (files, folders, globs), none when any is a URL. COPC files are
    read by box through io.copc, never whole from decoded records."""
    local = [str(s) for s in items if not _is_url(s)]
    if not local or len(local) != len(items):
        return []
    return [t for t in find_tiles(local) if t.suffix.lower() == ".laz" and not t.name.lower().endswith(".copc.laz")]


def early_laz(items, *, first_run: bool, scheduler: str | None = None, workers: int | None = None) -> list[Path]:
    """The local LAZ files among ``items`` (files, folders, globs; URLs are left out) worth decoding before
    a batch over them starts in this process (:func:`early_job`'s rule): ``first_run`` and the scheduler
    resolves to ``sync``."""
    try:
        if not first_run or resolve_scheduler(scheduler or default_scheduler(), workers) != "sync":
            return []
        return _local_laz(items)
    except Exception:  # noqa: BLE001 - the batch reports its own errors
        return []


def early_job(config: str | Path, *, scheduler: str | None = None, workers: int | None = None,
              force: bool = False) -> tuple[str | None, list[Path]]:
    """``(the scheduler the job file runs on, its local LAZ tiles worth decoding before the job starts)``:
    the scheduler resolved as the job resolves it (None when the file cannot be read); the tiles of a run in
    this process (``sync``) or on a Dask scheduler's workers (an address), when the output folder holds no
    run report yet or ``force`` (a rerun over finished outputs reads few tiles, if any), else none: the
    job itself then reads (and reports) what it reads. The job file is read once."""
    try:
        from ..config import read_yaml

        p = Path(config)
        data = read_yaml(p)
        if not isinstance(data, dict):
            return None, []
        run = data.get("run") if isinstance(data.get("run"), dict) else {}
        want = scheduler or default_scheduler(run.get("scheduler"))
        resolved = resolve_scheduler(want, workers or run.get("workers"))
    except Exception:  # noqa: BLE001 - the job reports its own errors
        return None, []
    try:
        if not (resolved == "sync" or is_address(resolved)):  # a LocalCluster starts with the run
            return resolved, []
        base = p.resolve().parent
        out = (data.get("output") or {}).get("dir") if isinstance(data.get("output"), dict) else None
        if not force and (out is None or (base / Path(out).expanduser() / "report.json").exists()):
            return resolved, []
        spec = data.get("tiles")
        items = [spec] if isinstance(spec, str) else spec if isinstance(spec, list) else []
        if not all(isinstance(s, str) for s in items):
            return resolved, []
        return resolved, _local_laz([s if _is_url(s) else str(base / Path(s).expanduser()) for s in items])
    except Exception:  # noqa: BLE001 - the job reports its own errors
        return resolved, []
