"""``aerialmap models``: the built-in models, their classes and their out-of-sample figures."""

from __future__ import annotations

import json

import typer


def models(
    as_json: bool = typer.Option(False, "--json", help="Print the cards as JSON."),
) -> None:
    """List the built-in models (use one with 'aerialmap classify TILE --model NAME')."""
    from ..models import list_models

    cards = list_models()
    if as_json:
        typer.echo(json.dumps([{"name": c.name, "path": str(c.path), "description": c.description,
                                "classes": c.classes, "trained_on": c.trained_on, "cells": c.cells,
                                "protocol": c.protocol, "figures": c.figures, "trained_with": c.trained_with,
                                "size_bytes": c.size_bytes} for c in cards], indent=2))
        return
    if not cards:
        typer.echo("no built-in models in this installation")
        return
    for c in cards:
        f = c.figures
        typer.echo(f"{c.name}: {c.description}")
        typer.echo(f"  classes: {', '.join(c.classes)}")
        typer.echo(f"  trained on {len(c.trained_on)} files, {c.cells:,} labelled cells; "
                   f"{c.size_bytes / 1024:.0f} KiB")
        if f:
            typer.echo(f"  {c.protocol or 'figures'}:")
            head = [f"{label} {f[k]:.1f} %" for k, label in (("mean_iou", "mean IoU"),
                                                              ("mean_class_accuracy", "mean class accuracy"))
                    if isinstance(f.get(k), (int, float))]
            if head:
                typer.echo(f"    {', '.join(head)}")
            for suffix, label in (("iou", "IoU"), ("recall", "recall"), ("precision", "precision")):
                vals = [f"{n} {f[f'{n}_{suffix}']:.1f}" for n in c.classes
                        if isinstance(f.get(f"{n}_{suffix}"), (int, float))]
                if vals:
                    typer.echo(f"    {label} (%): {', '.join(vals)}")
            routes = [f"{label} {f[k]:.1f} %" for k, label in (("routes_obstacle_intrusion", "obstacle intrusions"),
                                                               ("routes_median_regret", "median regret"))
                      if isinstance(f.get(k), (int, float))]
            if routes:
                typer.echo(f"    routes: {', '.join(routes)}")
        typer.echo(f"  use: aerialmap classify TILE.laz --model {c.name} --out DIR")


def register(app: typer.Typer) -> None:
    app.command("models")(models)
