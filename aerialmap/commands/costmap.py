"""``aerialmap costmap``: price a class raster for a vehicle.

A thin wrapper over :func:`aerialmap.cost.costmap_tool`.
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
                                              "band per class) for profiles with expected_cost."),
    dtm: Path | None = typer.Option(None, "--dtm", help="Ground elevation raster on the same grid, for the "
                                    "profile's max_slope_deg."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace existing outputs."),
    preview: bool = typer.Option(True, "--preview/--no-preview", help="Write <out>.png beside the GeoTIFF."),
) -> None:
    """Turn a class raster into a cost raster (float32 GeoTIFF, cost per metre) for a vehicle profile."""
    from ..cost import costmap_tool

    res = costmap_tool(classes, out, vehicle=vehicle, probabilities_tif=probabilities, dtm_tif=dtm,
                       overwrite=overwrite, preview=preview)
    msg = (f"wrote {res.cost_tif} ({res.vehicle}: {100 * res.impassable_fraction:.1f}% impassable, "
           f"{100 * res.nodata_fraction:.1f}% no data, mean cost {res.mean_cost:.1f}/m)")
    if res.preview_png is not None:
        msg += f" and {res.preview_png}"
    typer.echo(msg)


def register(app: typer.Typer) -> None:
    app.command("costmap")(costmap)
