"""``aerialmap demo``: the whole job on the embedded synthetic survey."""

from __future__ import annotations

from pathlib import Path

import typer

from ._common import progress_printer


def demo(
    out: Path = typer.Option(Path("out/demo"), "--out", "-o", help="Output folder."),
    seed: int = typer.Option(0, "--seed", help="Seed of the synthetic survey."),
    size: float = typer.Option(120.0, "--size", help="Edge of the square survey in metres."),
    vehicle: str = typer.Option("ugv", "--vehicle", help="Vehicle profile for the cost map."),
    planner: str = typer.Option("dstar", "--planner", help="Planner: dstar, wavefront or ompl."),
    quiet: bool = typer.Option(False, "--quiet", "-q"),
) -> None:
    """Synthetic survey -> classes.tif, cost.tif, path.geojson, metrics.json and PNG previews in OUT."""
    from ..demo import demo_tool

    with progress_printer(quiet) as show:
        m = demo_tool(out, seed=seed, size_m=size, vehicle=vehicle, planner=planner, progress=show)
    pcs = ", ".join(f"{k} {v:.1f}" for k, v in m["per_class_accuracy"].items())
    typer.echo(f"per-class accuracy: {pcs} (mean {m['mean_class_accuracy']:.1f} %, without context "
               f"{m['without_context']['mean_class_accuracy']:.1f} %)")
    typer.echo(f"route: {m['route']['length_m']:.1f} m, cost {m['route']['cost']:.0f}; outputs in {out}")


def register(app: typer.Typer) -> None:
    app.command("demo")(demo)
