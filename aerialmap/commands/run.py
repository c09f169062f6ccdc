"""``aerialmap run CONFIG.yaml``: the batch job over a folder of survey tiles."""

from __future__ import annotations

import contextlib
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import typer


class RichJobProgress:
    """Progress bars over the job's stages and its tiles (plain lines when not on a terminal)."""

    def __init__(self, progress, console) -> None:
        self.progress = progress
        self.console = console
        self.stage_task = progress.add_task("starting", total=None) if progress else None
        self.tile_task = None
        self.t0 = time.perf_counter()
        self.failed = 0

    def _line(self, msg: str) -> None:
        print(f"[{time.perf_counter() - self.t0:6.1f}s] {msg}", file=sys.stderr, flush=True)

    def stage(self, name: str) -> None:
        if self.progress is None:
            self._line(name)
            return
        self.progress.update(self.stage_task, description=name)

    def tiles(self, total: int) -> None:
        if self.progress is not None:
            self.tile_task = self.progress.add_task("tiles", total=total)

    def tile_done(self, record) -> None:
        if record.status in ("error", "bad"):
            self.failed += 1
        if self.progress is None:
            extra = f": {record.error}" if record.error else ""
            self._line(f"tile {record.name} {record.status}{extra}")
            return
        if record.status in ("error", "bad"):
            self.console.log(f"[red]tile {record.name} {record.status}[/red]: {record.error}")
        desc = "tiles" + (f" ([red]{self.failed} failed[/red])" if self.failed else "")
        self.progress.update(self.tile_task, advance=1, description=desc)


@contextlib.contextmanager
def job_progress(quiet: bool) -> Iterator[RichJobProgress | None]:
    from rich.console import Console
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        SpinnerColumn,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    console = Console(stderr=True)
    if quiet:
        yield None
        return
    if not console.is_terminal:
        yield RichJobProgress(None, console)
        return
    with Progress(SpinnerColumn(), TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                  TimeElapsedColumn(), TimeRemainingColumn(), console=console) as progress:
        yield RichJobProgress(progress, console)


def run(
    config: Path = typer.Argument(..., help="Job YAML (see docs/batch.md and configs/batch/example.yaml)."),
    scheduler: str = typer.Option(None, "--scheduler", help="Dask scheduler address (tcp://host:8786), "
                                                            "'local' (a Dask cluster on all cores), 'sync' "
                                                            "(this process) or 'auto' (default: sync on 2 "
                                                            "cores or fewer, else local)."),
    workers: int = typer.Option(None, "--workers", "-w", min=1, help="Local worker processes (default: all "
                                                                     "cores)."),
    force: bool = typer.Option(False, "--force", help="Recompute every tile and retrain, even if up to "
                                                      "date."),
    write_las: bool = typer.Option(None, "--write-las/--no-write-las",
                                   help="Write each tile back as LAZ with classes (default: the config's)."),
    quiet: bool = typer.Option(False, "--quiet", "-q"),
) -> None:
    """Run a batch job: train once, classify every tile with a halo, cost rasters, mosaics and routes.

    When tiles (or routes) failed, the others are finished first, then the command fails with a one-line
    error naming them (exit status 2); the run report lists every tile with its error.
    """
    from ..batch.jobfile import early_job, is_address

    target, tiles = early_job(config, scheduler=scheduler, workers=workers, force=force)
    if target is not None and is_address(target):
        # on a Dask cluster: its workers decode the tiles while the job's modules load (batch.early_dask)
        from ..batch.early_dask import ClusterEarlyReads

        reads = ClusterEarlyReads(target, tiles)
    else:
        # a run in this process: a helper decodes the first tiles while the job's modules load (io.early)
        from ..io.early import EarlyReads

        reads = EarlyReads(tiles)  # (none unless the job runs in this process)
    with reads as early:
        from ..batch.config import load_job
        from ..batch.runner import run_job

        cfg = load_job(config)
        with job_progress(quiet) as prog:
            report = run_job(cfg, scheduler=scheduler, workers=workers, force=force, write_las=write_las,
                             progress=prog, early=early)
    typer.echo(report.summary())
    for w in report.warnings:
        typer.echo(f"warning: {w}")
    for name in ("classes_mosaic", "cost_mosaic"):
        if name in report.outputs:
            typer.echo(f"wrote {report.outputs[name]}")
    for r in report.routes:
        if r.get("status") == "ok":
            typer.echo(f"route {r['name']}: {r['path']} (cost {r['cost']:.1f}, {r['length_m']:.1f} m)")
    typer.echo(f"report: {Path(cfg.output.dir) / 'report.json'}")
    report.raise_for_failures(Path(cfg.output.dir) / "report.json")


def register(app: typer.Typer) -> None:
    app.command("run")(run)
