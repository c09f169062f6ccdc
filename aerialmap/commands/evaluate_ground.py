"""``aerialmap evaluate-ground``: the ISPRS filter test of a ground model on files with ground truth.

A thin wrapper over :func:`aerialmap.jobs.evaluate_ground.evaluate_ground_tool`.
"""

from __future__ import annotations

from pathlib import Path

import typer

from ..config import load_yaml
from ..errors import InputError
from ..features.ground_config import GroundConfig
from ._common import progress_printer


def evaluate_ground(
    las: list[Path] = typer.Argument(..., help="LAS/LAZ files whose class 2 is the reference ground."),
    out: Path = typer.Option(..., "--out", "-o", help="Output folder for metrics.json and PNGs."),
    method: str = typer.Option(None, "--method", help="Ground method: 'smrf' (default) or 'lowest'."),
    config: Path = typer.Option(None, "--config", help="YAML of ground options (keys of GroundConfig)."),
    crs: str = typer.Option(None, "--crs", help="CRS of the files if their headers have none."),
    no_png: bool = typer.Option(False, "--no-png", help="Skip the PNG per file."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing metrics.json."),
    quiet: bool = typer.Option(False, "--quiet", "-q"),
) -> None:
    """ISPRS filter test: type I / type II / total error and kappa of the ground model against class 2."""
    from ..jobs.evaluate_ground import evaluate_ground_tool

    cfg = load_yaml(config, GroundConfig) if config is not None else GroundConfig()
    if method is not None:
        if method not in ("smrf", "lowest"):
            raise InputError(f"unknown ground method '{method}'; choose 'smrf' or 'lowest'")
        cfg = cfg.model_copy(update={"method": method})
    with progress_printer(quiet) as show:
        r = evaluate_ground_tool(list(las), out, config=cfg, crs=crs, overwrite=overwrite,
                                 previews=not no_png, progress=show)
    t2 = r["type2_percent"] or 0.0
    typer.echo(f"{cfg.method}: mean type I {r['type1_percent']:.2f} %, type II {t2:.2f} %,"
               f" total error {r['total_error_percent']:.2f} %, kappa {r['kappa']:.3f} over "
               f"{len(r['files'])} file(s); wrote {out / 'metrics.json'}")


def register(app: typer.Typer) -> None:
    app.command("evaluate-ground")(evaluate_ground)
