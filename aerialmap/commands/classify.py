"""``aerialmap classify``: apply a trained model to tiles, or take the classes the files already hold."""

from __future__ import annotations

from pathlib import Path

import typer

from ._common import check_input_file, check_output_dir, progress_printer

#: what ``classify`` writes in OUT for one tile, and the mosaics (plus OUT/<tile>/) for many (geometry.tif:
#: an older version's mosaic, which a run removes)
ONE_TILE_OUTPUTS = ("classes.tif", "dtm.tif", "geometry.tif", "probabilities.tif", "classes.png")
MOSAIC_OUTPUTS = ("classes.tif", "classes.vrt", "dtm.tif", "dtm.vrt", "geometry.tif", "geometry.vrt",
                  "probabilities.tif", "probabilities.vrt", "classes.png", "report.json")


def classify(
    las: list[str] = typer.Argument(..., help="LAS/LAZ tiles to classify (paths or http(s):// URLs)."),
    model: str | None = typer.Option(None, "--model", "-m", help="Model file written by 'aerialmap train', or a "
                                     "built-in model's name ('aerialmap models' lists them: lidarhd)."),
    out: Path = typer.Option(..., "--out", "-o", help="Output folder."),
    classes_from_file: bool = typer.Option(False, "--classes-from-file", help="No model: the class raster from "
                                           "the points' own ASPRS classes (LiDAR HD, 3DEP, AHN ...) mapped "
                                           "through --classes."),
    classes: str = typer.Option("asprs", "--classes", help="Class list mapping ASPRS codes to classes, with "
                                "--classes-from-file: a shipped name (asprs, default) or a YAML file."),
    crs: str = typer.Option(None, "--crs", help="CRS of the tiles if their headers have none."),
    probabilities: bool = typer.Option(True, "--probabilities/--no-probabilities", help="Write "
                                       "probabilities.tif (one band per class), for expected-cost maps."),
    geometry: bool = typer.Option(True, "--geometry/--no-geometry", help="Write geometry.tif (obstacles, "
                                  "steps, slope, roofs) for the cost maps."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace the outputs of an earlier run in OUT "
                                   "(without it an existing output is an error; with many tiles, completed "
                                   "unchanged tiles are kept)."),
    quiet: bool = typer.Option(False, "--quiet", "-q"),
) -> None:
    """Classify tiles: OUT/classes.tif, dtm.tif, geometry.tif, probabilities.tif, classes.png (one tile); for
    many tiles the same per tile in OUT/<tile>/ and as mosaics in OUT (with halos: no seams).
    """
    from ..errors import ConfigError

    if any(s[:8].lower().startswith(("http://", "https://")) for s in las):  # io.remote (ssl...) only then
        from ..io.remote import as_source

        las = [as_source(s) for s in las]
    else:
        las = [Path(s) for s in las]

    if model is not None and classes_from_file:
        raise ConfigError("give either --model or --classes-from-file, not both")
    if model is None and not classes_from_file:
        raise ConfigError("give --model FILE (from aerialmap train), or --classes-from-file to use the points' "
                          "own ASPRS classes")
    if model is not None:
        check_input_file(model, "model", "--model")
    early = None
    if len(las) > 1 and all(isinstance(p, Path) for p in las):
        from ..batch.jobfile import early_laz
        from ..io.early import EarlyReads

        # many local tiles in this process: a helper decodes the first ones while the batch's modules load
        early = EarlyReads(early_laz(las, first_run=not (out / "report.json").exists()))
    try:
        _classify(las, model, out, classes_from_file, classes, crs, probabilities, geometry, overwrite, quiet,
                  early)
    finally:
        if early is not None:
            early.close()


def _classify(las, model, out, classes_from_file, classes, crs, probabilities, geometry, overwrite, quiet,
              early) -> None:
    if len(las) == 1:
        names = ONE_TILE_OUTPUTS
    else:
        from ..batch.tiles import unique_names

        names = MOSAIC_OUTPUTS + tuple(unique_names(las))
    check_output_dir(out, names, overwrite)
    reading = None
    if len(las) == 1 and isinstance(las[0], Path):
        # one local file: a helper process decodes it while the classification's modules load
        from ..io.pointcloud import start_read

        reading = start_read(las[0], crs=crs, classification=classes_from_file)
    from ..jobs.classify import classify_tool

    with progress_printer(quiet) as show:
        if len(las) == 1:
            show(f"classifying {las[0].name}")
            r = classify_tool(las[0], model, out, crs=crs, probabilities=probabilities, geometry=geometry,
                              classes_from_file=classes_from_file, class_list=classes, progress=show,
                              reading=reading)
            typer.echo(f"wrote {r['classes']}: {r['points']} points, {r['cells']} cells, "
                       f"{r['unclassified_cells']} unclassified")
            for key in ("geometry", "probabilities"):
                if r.get(key):
                    typer.echo(f"wrote {r[key]}")
            return
        from ..batch.runner import classify_tiles_tool

        r = classify_tiles_tool(list(las), model, out, crs=crs, probabilities=probabilities, geometry=geometry,
                                classes_from_file=classes_from_file, class_list=classes, progress=show,
                                early=early)
        typer.echo(f"wrote {r['mosaic']}: {r['tiles']} tiles")
        for key in ("dtm", "geometry", "probabilities", "preview"):
            if r.get(key):
                typer.echo(f"wrote {r[key]}")


def register(app: typer.Typer) -> None:
    app.command("classify")(classify)
