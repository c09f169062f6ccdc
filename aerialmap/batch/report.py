"""The run report of a batch job: per tile its points, time, status and error, plus a summary.

Written as ``report.json`` in the output folder (atomically) at the end of every run, including runs where
tiles failed. Statuses: ``ok`` (computed now), ``skipped`` (outputs already there for the same inputs and
settings), ``error`` (the tile failed; ``error`` says why), ``bad`` (left out at indexing: unreadable, empty,
other CRS).
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Literal

from ..errors import AerialmapError
from ..util import write_json_atomic

Status = Literal["ok", "skipped", "error", "bad"]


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
        """One line: tile counts, points, time, throughput."""
        c = self.counts()
        pts = self.points_processed()
        rate = pts / self.seconds if self.seconds > 0 else 0.0
        text = (f"{len(self.tiles)} tiles: {c['ok']} done, {c['skipped']} skipped, {c['error']} failed, "
                f"{c['bad']} bad; {pts} points in {self.seconds:.1f} s ({rate:,.0f} points/s)")
        if self.failed:
            names = ", ".join(t.name for t in self.failed[:5])
            more = f" and {len(self.failed) - 5} more" if len(self.failed) > 5 else ""
            text += f"; failed: {names}{more}"
        return text

    def to_dict(self) -> dict:
        return {
            "summary": self.summary(), "counts": self.counts(), "ok": self.ok,
            "points_processed": self.points_processed(), "seconds": round(self.seconds, 3),
            "scheduler": self.scheduler, "workers": self.workers, "started": self.started,
            "stages": {k: round(v, 3) for k, v in self.stages.items()},
            "outputs": self.outputs, "routes": self.routes, "errors": self.errors,
            "tiles": [t.to_dict() for t in self.tiles],
        }

    def write(self, path: str | Path) -> Path:
        return write_json_atomic(path, self.to_dict())

    def raise_for_failures(self, report_path: str | Path) -> None:
        """Raise :class:`BatchError` naming the failed tiles (and job errors) if there are any."""
        if self.ok:
            return
        parts = []
        if self.failed:
            first = self.failed[0]
            parts.append(f"{len(self.failed)} of {len(self.tiles)} tiles failed (first: {first.name}: "
                         f"{(first.error or '').splitlines()[0][:160]})")
        if self.errors:
            parts.append("; ".join(self.errors[:2]))
        raise BatchError(f"{'; '.join(parts)}; see {report_path}, fix or remove those tiles and run again "
                         f"(finished tiles are kept)")
