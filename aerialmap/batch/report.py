"""The run report of a batch job: per tile its points, time, status and error, plus a summary.

Written as ``report.json`` in the output folder (atomically) at the end of every run, including runs where
tiles failed. Statuses: ``ok`` (computed now), ``skipped`` (outputs already there for the same inputs and
settings), ``error`` (the tile failed; ``error`` says why), ``bad`` (left out at indexing: unreadable, empty,
other CRS).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Literal, Protocol

from ..errors import AerialmapError
from ..util import write_json_atomic

Status = Literal["ok", "skipped", "error", "bad"]


def peak_rss() -> int:
    """This process's peak resident memory in bytes (``VmHWM``; 0 where /proc is absent)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 0


class BatchError(AerialmapError, RuntimeError):
    """Some tiles of a batch failed (the message names them and the run report)."""


@dataclass
class TileRecord:
    """What happened to one tile."""

    name: str
    path: str
    status: Status
    points: int = 0
    halo_points: int = 0
    seconds: float = 0.0
    error: str | None = None
    warnings: list[str] = field(default_factory=list)
    stages: dict[str, float] = field(default_factory=dict)
    outputs: dict[str, str] = field(default_factory=dict)
    cells: int = 0
    unclassified_cells: int = 0
    attempts: int = 1
    peak_rss: int = 0  # bytes: the worker process's peak resident memory when the tile was done
    unit: str = ""  # the unit of work that computed the tile with its neighbours (small tiles), if any
    started: float = 0.0  # epoch seconds: when its unit started and ended (a run's timeline, with the blocks')
    ended: float = 0.0

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> TileRecord:
        known = {f for f in cls.__dataclass_fields__}
        return cls(**{k: v for k, v in d.items() if k in known})


@dataclass
class RunReport:
    """All tile records of a run, the job-level outputs and timings."""

    tiles: list[TileRecord] = field(default_factory=list)
    outputs: dict[str, str] = field(default_factory=dict)
    stages: dict[str, float] = field(default_factory=dict)
    routes: list[dict] = field(default_factory=list)
    scheduler: str = "local"
    workers: int = 0
    started: float = field(default_factory=time.time)
    seconds: float = 0.0
    errors: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)  # e.g. a mosaic kept because a tile failed
    blocks: list[dict] = field(default_factory=list)  # the ground pass: per block its points, seconds, memory

    @property
    def failed(self) -> list[TileRecord]:
        return [t for t in self.tiles if t.status in ("error", "bad")]

    @property
    def ok(self) -> bool:
        return not self.failed and not self.errors

    def counts(self) -> dict[str, int]:
        out = {"ok": 0, "skipped": 0, "error": 0, "bad": 0}
        for t in self.tiles:
            out[t.status] += 1
        return out

    def points_processed(self) -> int:
        return sum(t.points for t in self.tiles if t.status == "ok")

    def summary(self) -> str:
        """One line: tile counts, points, time, throughput, and the tiles that failed or were bad."""
        c = self.counts()
        pts = self.points_processed()
        rate = pts / self.seconds if self.seconds > 0 else 0.0
        text = (f"{len(self.tiles)} tiles: {c['ok']} done, {c['skipped']} skipped, {c['error']} failed, "
                f"{c['bad']} bad; {pts} points in {self.seconds:.1f} s ({rate:,.0f} points/s)")
        for status, label in (("error", "failed"), ("bad", "bad")):
            tiles = [t for t in self.tiles if t.status == status]
            if tiles:
                names = ", ".join(t.name for t in tiles[:5])
                more = f" and {len(tiles) - 5} more" if len(tiles) > 5 else ""
                text += f"; {label}: {names}{more}"
        return text

    def failure_counts(self) -> str:
        """The failures in the words of :meth:`summary`: ``2 of 7 tiles failed and 1 bad``, ``1 of 7 tiles bad``."""
        c = self.counts()
        words = [f"{c[s]} {label}" for s, label in (("error", "failed"), ("bad", "bad")) if c[s]]
        if not words:
            return f"0 of {len(self.tiles)} tiles failed"
        first, *rest = words
        n, label = first.split(" ", 1)
        return f"{n} of {len(self.tiles)} tiles {label}" + "".join(f" and {w}" for w in rest)

    def to_dict(self) -> dict:
        return {
            "summary": self.summary(), "counts": self.counts(), "ok": self.ok,
            "points_processed": self.points_processed(), "seconds": round(self.seconds, 3),
            "scheduler": self.scheduler, "workers": self.workers, "started": self.started,
            "stages": {k: round(v, 3) for k, v in self.stages.items()},
            "outputs": self.outputs, "routes": self.routes, "errors": self.errors,
            "warnings": self.warnings, "blocks": self.blocks,
            "tiles": [t.to_dict() for t in self.tiles],
        }

    def write(self, path: str | Path) -> Path:
        return write_json_atomic(path, self.to_dict())

    def raise_for_failures(self, report_path: str | Path) -> None:
        """Raise :class:`BatchError` naming the failed tiles, routes and job errors, if there are any.

        One line: what failed (the first tile's error in full when it fits, see :func:`shorten`), the
        report, and what to do next, which depends on what failed (tiles, routes or both).
        """
        if self.ok:
            return
        parts = []
        if self.failed:
            first = self.failed[0]
            parts.append(f"{self.failure_counts()} (first: {first.name}: {shorten(first.error or '')})")
        if self.errors:
            parts.append("; ".join(shorten(e) for e in self.errors[:2]))
        fixes = []
        if self.failed:
            fixes.append("fix or remove those tiles")
        if any(r.get("status") == "error" for r in self.routes):
            fixes.append("fix those routes in the job config")
        todo = "".join(f", {f}" for f in fixes)
        raise BatchError(f"{'; '.join(parts)}; see {report_path}{todo} and run again (finished tiles are kept)")


def shorten(message: str, limit: int = 240) -> str:
    """The first line of an error message in at most ``limit`` characters, cut only between words.

    Messages say what went wrong, then (after the last ``"; "``) what to do. A line too long loses a piece
    of its middle, marked ``...`` (usually of a long path), at spaces or slashes; the fix is kept whole
    unless it alone takes more than half the limit.
    """
    lines = message.strip().splitlines()
    line = lines[0] if lines else ""
    if len(line) <= limit:
        return line
    head, sep, fix = line.rpartition("; ")
    if sep and len(fix) <= limit // 2:
        return f"{_elide(head, limit - len(sep) - len(fix))}{sep}{fix}"
    return _elide(line, limit)


def _elide(text: str, limit: int) -> str:
    """``text`` without a piece of its first half, replaced by ``...``, so it fits ``limit``; cut at spaces
    or slashes when there is one in reach (else inside a word, still marked by ``...``)."""
    if len(text) <= limit:
        return text
    keep = max(2, limit - 3)
    a = keep // 3  # the end (a path's file name, what is wrong with it) matters more than the start
    start, end = text[:a], text[len(text) - (keep - a):]
    i = max(start.rfind(" "), start.rfind("/"))
    if i >= a // 2:
        start = start[:i + 1]
    j = min((k for k in (end.find(" "), end.find("/")) if k >= 0), default=-1)
    if 0 <= j < len(end) // 2:
        end = end[j:]
    return f"{start}...{end}"


# ---------------------------------------------------------------------------------------------- progress
class JobProgress(Protocol):
    """What the runner reports while it works (the CLI draws rich progress bars from it)."""

    def stage(self, name: str) -> None: ...

    def tiles(self, total: int) -> None: ...

    def tile_done(self, record: TileRecord) -> None: ...


class _MessageProgress:
    """Adapts a ``callable(str)`` (the CLI's stage printer) to :class:`JobProgress`."""

    def __init__(self, show: Callable[[str], None] | None) -> None:
        self.show = show or (lambda msg: None)
        self.total = 0
        self.done = 0

    def stage(self, name: str) -> None:
        self.show(name)

    def tiles(self, total: int) -> None:
        self.total, self.done = total, 0

    def tile_done(self, record: TileRecord) -> None:
        self.done += 1
        extra = f": {record.error}" if record.error else ""
        self.show(f"tile {self.done}/{self.total} {record.name} {record.status}{extra}")


def as_progress(progress) -> JobProgress:
    if progress is not None and hasattr(progress, "tile_done"):
        return progress
    return _MessageProgress(progress)
