"""Small shared helpers: atomic writes, logging and progress."""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` only if the block succeeds.

    Nothing half-written is ever left under the final name; on error the temporary file is removed.
    """
    final = Path(path)
    final.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{final.name}.", suffix=".part" + final.suffix, dir=final.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        yield tmp
        # mkstemp creates 0600 files; give the result the usual permissions of a new file
        os.chmod(tmp, 0o644)
        os.replace(tmp, final)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise


def write_text_atomic(path: str | Path, text: str) -> Path:
    with atomic_path(path) as tmp:
        tmp.write_text(text)
    return Path(path)


def write_json_atomic(path: str | Path, obj) -> Path:
    import json

    return write_text_atomic(path, json.dumps(obj, indent=2, default=_json_default) + "\n")


def _json_default(o):
    import numpy as np

    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def keep_freed_memory() -> bool:
    """Let this process reuse the memory it frees instead of returning it to the system (glibc only).

    Large arrays are otherwise mapped fresh and unmapped on release, so every big temporary pays its page
    faults again; on virtual machines whose host backs guest memory lazily a fault can cost more than the
    arithmetic on the page (measured: 5-10 ms per MB). For batch work (the CLI) the process keeps the
    memory until it exits; the peak does not grow. All threads share one malloc arena, so what one thread
    frees (the classification's arrays) is reused by another (a raster writer's staging buffers): with an
    arena per thread that memory sat unused while the writer took fresh pages (35-50 MB at the 10 M point
    peak). Returns whether the setting took.
    """
    import ctypes
    import ctypes.util
    import sys

    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        m_trim_threshold, m_mmap_max, m_arena_max = -1, -4, -8
        ok = libc.mallopt(m_mmap_max, 0) == 1
        ok = ok and libc.mallopt(m_arena_max, 1) == 1
        return bool(ok and libc.mallopt(m_trim_threshold, 1 << 30) == 1)
    except (OSError, AttributeError):
        return False


def available_memory() -> int:
    """Bytes this process may still allocate: the least of the system's available memory (MemAvailable),
    the cgroup's limit minus its usage (containers) and the address-space limit (``ulimit -v``).

    ``AERIALMAP_MEMORY`` (bytes, or with a K/M/G/T/P suffix) replaces the figure, e.g. to test the checks or
    to leave room for other work. Unknown parts are ignored; with none known the answer is 2**62.
    """
    import resource

    env = os.environ.get("AERIALMAP_MEMORY", "").strip().upper()
    if env:
        mult = {"K": 2**10, "M": 2**20, "G": 2**30, "T": 2**40, "P": 2**50}.get(env[-1:], 1)
        try:
            return int(float(env.rstrip("KMGTP")) * mult)
        except ValueError:
            pass
    figures = []
    with contextlib.suppress(OSError, ValueError, IndexError):
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                figures.append(int(line.split()[1]) * 1024)
    with contextlib.suppress(OSError, ValueError):
        limit = Path("/sys/fs/cgroup/memory.max").read_text().strip()
        if limit != "max":
            used = int(Path("/sys/fs/cgroup/memory.current").read_text().strip())
            figures.append(max(int(limit) - used, 0))
    with contextlib.suppress(OSError, ValueError):
        soft, _ = resource.getrlimit(resource.RLIMIT_AS)
        if soft != resource.RLIM_INFINITY:
            figures.append(soft)
    return min(figures) if figures else 2**62
