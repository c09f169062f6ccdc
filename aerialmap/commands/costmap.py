"""``aerialmap costmap``: price a class raster for a vehicle.

A thin wrapper over :func:`aerialmap.jobs.costmap.costmap_tool`.
"""

from __future__ import annotations

from pathlib import Path

import typer


def costmap(
    classes: Path = typer.Argument(..., help="Class raster (GeoTIFF written by 'aerialmap classify')."),
    out: Path = typer.Option(..., "--out", "-o", help="Cost GeoTIFF to write; a PNG preview goes beside it."),
    vehicle: str = typer.Option("ugv", "--vehicle", help="Vehicle profile: a name in configs/vehicles "
                                "(ugv, small_robot, tracked) or a YAML file."),
    probabilities: Path | None = typer.Option(None, "--probabilities", help="Class probability raster (one "
                                              "band per class) for expected cost (default: probabilities.tif "
                                              "beside the class raster, when there is one)."),
    dtm: Path | None = typer.Option(None, "--dtm", help="Ground elevation raster on the same grid, for the "
                                    "profile's max_slope_deg when no geometry layer is used (default: dtm.tif "
                                    "beside the class raster)."),
    geometry: Path | None = typer.Option(None, "--geometry", help="Geometry raster (obstacles, steps, slope) "
                                         "on the same grid (default: geometry.tif, or a batch's geometry.vrt, "
                                         "beside the class raster)."),
    no_geometry: bool = typer.Option(False, "--no-geometry", help="Price the classes without the geometry "
                                     "layer (walls, steps and roofs then block only where classified so)."),
    no_probabilities: bool = typer.Option(False, "--no-probabilities", help="Price the most probable class "
                                          "even where class probabilities exist."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace existing outputs."),
    preview: bool = typer.Option(True, "--preview/--no-preview", help="Write <out>.png beside the GeoTIFF."),
) -> None:
    """Turn a class raster into a cost raster (float32 GeoTIFF, cost per metre) for a vehicle profile.

    The geometry, probability and ground rasters 'aerialmap classify' writes beside the class raster are
    used when found (the output line names them).
    """
    from ..jobs.costmap import costmap_tool, preview_path
    from ._common import check_input_file, check_output

    check_input_file(classes, "class raster", "CLASSES")
    # a folder or an unwritable place here; an existing output is refused by the tool, after the vehicle
    check_output(out, True)
    if preview:
        check_output(preview_path(out), True, what="preview")
    res = costmap_tool(classes, out, vehicle=vehicle, probabilities_tif=probabilities, dtm_tif=dtm,
                       geometry_tif=geometry, use_geometry=not no_geometry,
                       use_probabilities=not no_probabilities, overwrite=overwrite, preview=preview)
    msg = (f"wrote {res.cost_tif} ({res.vehicle}: {100 * res.impassable_fraction:.1f}% impassable, "
           f"{100 * res.nodata_fraction:.1f}% no data, mean cost {res.mean_cost:.1f}/m"
           + (f"; shares of the {res.stored_cells:,} stored cells, priced in {res.windows} windows)"
              if res.windows else ")"))
    if res.preview_png is not None:
        msg += f" and {res.preview_png}"
    typer.echo(msg)
    used = []
    if "geometry" in res.inputs:
        used.append(f"geometry {res.inputs['geometry'].name} ({100 * res.geometry_fraction:.1f}% of cells "
                    f"blocked by it before inflation)")
    if "probabilities" in res.inputs:
        used.append(f"probabilities {res.inputs['probabilities'].name} (expected cost)")
    if "dtm" in res.inputs:
        used.append(f"DTM {res.inputs['dtm'].name} (slope)")
    typer.echo("used " + "; ".join(used) if used else "used the classes only (no geometry, probabilities or "
               "DTM)")


def register(app: typer.Typer) -> None:
    app.command("costmap")(costmap)
