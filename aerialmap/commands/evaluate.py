"""``aerialmap evaluate``: accuracy with a spatially blocked train/test split of labelled files."""

from __future__ import annotations

from pathlib import Path

import typer

from ._common import progress_printer
from .train import build_config


def evaluate(
    las: list[Path] = typer.Argument(..., help="LAS/LAZ files with truth classes."),
    out: Path = typer.Option(..., "--out", "-o", help="Output folder for metrics.json and PNGs."),
    truth: str = typer.Option("asprs", "--truth", help="Truth: 'asprs' (the files' classes)."),
    labels: Path = typer.Option(None, "--labels", help="Truth from polygons (.geojson) or a label raster (.tif)."),
    train_fraction: float = typer.Option(0.1, "--train-fraction", help="Fraction of labelled cells to train on."),
    block: float = typer.Option(5.0, "--block", help="Edge of the square training/test blocks in metres."),
    cell: float = typer.Option(None, "--cell", help="Cell size in metres (default 0.3)."),
    seed: int = typer.Option(0, "--seed", help="Seed of the block choice and the training."),
    classes: str = typer.Option(None, "--classes", help="Class list: 'asprs' (default), 'default' or YAML."),
    config: Path = typer.Option(None, "--config", help="Pipeline YAML (classes, features, model)."),
    features: str = typer.Option(None, "--features", help="Feature groups, e.g. 'height,pca' (ablations)."),
    preset: str = typer.Option(None, "--preset", help="Network preset: 'default' or 'paper'."),
    context: int = typer.Option(None, "--context", help="Context retraining iterations (default 2)."),
    crs: str = typer.Option(None, "--crs", help="CRS of the files if their headers have none."),
    quiet: bool = typer.Option(False, "--quiet", "-q"),
) -> None:
    """Train on blocks holding --train-fraction of the labelled cells, test on all the others."""
    from ..evaluate import SplitConfig, evaluate_tool

    cfg = build_config(config, classes=classes or "asprs", cell=cell, features=features, preset=preset,
                       context=context)
    if cfg.model.mlp is not None or seed:
        mlp = cfg.model.mlp_config().model_copy(update={"seed": seed})
        cfg = cfg.model_copy(update={"model": cfg.model.model_copy(update={"mlp": mlp})})
    split = SplitConfig(train_fraction=train_fraction, block_m=block, seed=seed)
    with progress_printer(quiet) as show:
        r = evaluate_tool(list(las), out, config=cfg, split=split, truth=truth, labels_path=labels, crs=crs,
                          progress=show)
    pcs = ", ".join(f"{k} {v:.1f}" for k, v in r["per_class_accuracy"].items())
    iou = f", mean IoU {r['mean_iou']:.1f} %" if "mean_iou" in r else ""
    typer.echo(f"mean class accuracy {r['mean_class_accuracy']:.1f} % (without context "
               f"{r['without_context']['mean_class_accuracy']:.1f} %){iou}; per class: {pcs}; wrote {out}")


def register(app: typer.Typer) -> None:
    app.command("evaluate")(evaluate)
