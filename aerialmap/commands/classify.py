"""``aerialmap classify``: apply a trained model to tiles."""

from __future__ import annotations

from pathlib import Path

import typer

from ._common import progress_printer


def classify(
    las: list[Path] = typer.Argument(..., help="LAS/LAZ tiles to classify."),
    model: Path = typer.Option(..., "--model", "-m", help="Model file written by 'aerialmap train'."),
    out: Path = typer.Option(..., "--out", "-o", help="Output folder."),
    crs: str = typer.Option(None, "--crs", help="CRS of the tiles if their headers have none."),
    probabilities: bool = typer.Option(False, "--probabilities", help="Also write probabilities.tif (one band "
                                                                       "per class) for expected-cost maps."),
    quiet: bool = typer.Option(False, "--quiet", "-q"),
) -> None:
    """Classify tiles: OUT/classes.tif, dtm.tif, classes.png (one tile); for many tiles the same per tile
    in OUT/<tile>/ and as mosaics in OUT (with halos: no seams).
    """
    from ..pipeline import classify_tool

    with progress_printer(quiet) as show:
        if len(las) == 1:
            show(f"classifying {las[0].name}")
            r = classify_tool(las[0], model, out, crs=crs, probabilities=probabilities, progress=show)
            typer.echo(f"wrote {r['classes']}: {r['points']} points, {r['cells']} cells, "
                       f"{r['unclassified_cells']} unclassified")
            return
        from ..batch.runner import classify_tiles_tool

        r = classify_tiles_tool(list(las), model, out, crs=crs, probabilities=probabilities, progress=show)
        typer.echo(f"wrote {r['mosaic']}: {r['tiles']} tiles")
        for key in ("dtm", "probabilities", "preview"):
            if r.get(key):
                typer.echo(f"wrote {r[key]}")


def register(app: typer.Typer) -> None:
    app.command("classify")(classify)
