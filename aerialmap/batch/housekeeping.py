"""Housekeeping of a batch run's output folder: the run lock, the checks before any work, temporary files
and work folders left by a killed run.

Every output is written under a temporary name and renamed; a rerun removes the temporary files a killed
run left (:func:`remove_partial_files`) and the work folders it was removing (:func:`remove_later`).
"""

from __future__ import annotations

import contextlib
import logging
import os
import re
import shutil
import uuid
from collections.abc import Iterator
from pathlib import Path

from ..errors import ConfigError, ModelError
from .config import JobConfig
from .tiles import TileIndex

log = logging.getLogger(__name__)

# temporary names of aerialmap.util.atomic_path: ".<name>.<8 random chars>.part<suffix>"
_PARTIAL = re.compile(r"\..+\.[A-Za-z0-9_]{8}\.part(\.[A-Za-z0-9]+)?")


def remove_partial_files(root: Path) -> int:
    """Delete temporary files (``.<name>.<random>.part<suffix>``) left under ``root`` by a killed run."""
    n = 0
    if not root.is_dir():
        return 0
    for p in root.glob(f"*{_TRASH}*"):  # work folders a killed run was removing
        if p.is_dir():
            shutil.rmtree(p, ignore_errors=True)
    for p in root.rglob(".*.part*"):
        if p.is_file() and _PARTIAL.fullmatch(p.name):
            with contextlib.suppress(FileNotFoundError):
                p.unlink()
                n += 1
    if n:
        log.info("removed %d partial file(s) left by an interrupted run under %s", n, root)
    return n


_TRASH = ".trash-"


_removals: list = []


def remove_later(folder: Path) -> None:
    """Remove a work folder in a background thread: renamed first (at once, so a rerun never sees half of
    it), deleted while the run goes on (:func:`wait_removals` waits for it; a killed run leaves the renamed
    folder, which :func:`remove_partial_files` deletes)."""
    import threading

    folder = Path(folder)
    if not folder.exists():
        return
    trash = folder.with_name(f"{folder.name}{_TRASH}{uuid.uuid4().hex[:8]}")
    try:
        folder.rename(trash)
    except OSError:
        shutil.rmtree(folder, ignore_errors=True)
        return
    th = threading.Thread(target=shutil.rmtree, args=(trash,), kwargs={"ignore_errors": True}, daemon=True)
    th.start()
    _removals.append(th)


def wait_removals() -> None:
    """Wait for the folders :func:`remove_later` is deleting."""
    while _removals:
        _removals.pop().join()


@contextlib.contextmanager
def run_lock(out_dir: Path) -> Iterator[None]:
    """Refuse to start when another live run writes to the same folder (a stale lock is taken over).

    Also the one-line error of an output folder that cannot be one (an existing file, or not creatable),
    before any work. A folder made here is removed again when the run fails before writing any file in it
    (no tile found, no scheduler reached): a refused run leaves nothing behind."""
    made = not out_dir.exists()
    check_output_dir(out_dir)  # (makes the folder)
    lock = out_dir / ".aerialmap-run.lock"
    if lock.exists():
        try:
            pid = int(lock.read_text().split()[0])
        except (OSError, ValueError, IndexError):
            pid = None
        if pid and pid != os.getpid() and _alive(pid):
            raise ConfigError(f"another aerialmap run (pid {pid}) is writing to {out_dir}; wait for it or "
                              f"remove {lock} if it is gone")
    lock.write_text(f"{os.getpid()}\n")
    done = False
    try:
        yield
        done = True
    finally:
        with contextlib.suppress(FileNotFoundError):
            lock.unlink()
        if made and not done:
            _remove_if_empty(out_dir)


def _remove_if_empty(folder: Path) -> None:
    """Remove ``folder`` when it holds no file (empty folders in it are removed too)."""
    if not folder.is_dir() or any(p.is_file() or p.is_symlink() for p in folder.rglob("*")):
        return
    for d in sorted((p for p in folder.rglob("*") if p.is_dir()), key=lambda p: -len(p.parts)):
        d.rmdir()
    folder.rmdir()


def check_output_dir(out_dir: Path, what: str = "output.dir") -> None:
    """:class:`ConfigError` in one line when ``out_dir`` is an existing file, lies under one, or cannot be
    created or written."""
    out_dir = Path(out_dir)
    for p in (out_dir, *out_dir.parents):
        if p.exists() and not p.is_dir():
            where = "is" if p == out_dir else f"lies under {p}, which is"
            raise ConfigError(f"{what} {out_dir} {where} an existing file, not a folder; choose another "
                              f"folder (or remove the file)")
        if p.exists():
            break
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ConfigError(f"{what} {out_dir} cannot be created ({err.strerror or err}); choose a folder you "
                          f"can write to") from None
    if not os.access(out_dir, os.W_OK | os.X_OK):
        raise ConfigError(f"{what} {out_dir} is not writable; choose a folder you can write to")


def check_crs(index: TileIndex, fix: str) -> None:
    """:class:`~aerialmap.errors.CRSError` in one line when the survey has no CRS (no header gives one and
    none was set): its rasters would not be georeferenced (``aerialmap classify`` refuses such a file)."""
    from ..errors import CRSError

    if index.tiles and index.crs is None:
        raise CRSError(f"the tiles have no CRS in their headers ({index.tiles[0].path}, ...); {fix} (the CRS "
                       f"the survey was delivered in) so that the rasters are georeferenced")


def check_model_classes(model_path: Path, cfg: JobConfig) -> None:
    """:class:`~aerialmap.errors.ModelError` in one line when a given model's classes are not those of
    ``pipeline.classes``: the LAZ write-back and the reports map classes through that list."""
    from ..pipeline import load_model

    names = load_model(model_path).class_names
    cl = cfg.pipeline_config().class_list()
    other = [n for n in names if n not in cl.names]
    if other:
        raise ModelError(f"train.model {model_path} classifies into {', '.join(names)}, but pipeline.classes "
                         f"'{cfg.pipeline.classes}' has no class {', '.join(other)}; set pipeline.classes to "
                         f"the model's class list, or use a model trained with '{cfg.pipeline.classes}'")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True

