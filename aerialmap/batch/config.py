"""The validated configuration of a batch job (``aerialmap run CONFIG.yaml``).

A job names its tiles (a folder, a glob or a list of files), how the model is obtained (trained once from
ASPRS classes, polygons or a label raster, or an existing model file), the vehicle profile, the outputs and
optional routes. Relative paths in a YAML file are relative to the file's folder. The YAML form and the
Python form give the same :class:`JobConfig` (tested); see ``docs/batch.md`` for every key.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field, field_validator, model_validator

from ..config import StrictModel, load_yaml, read_yaml, validate
from ..errors import ConfigError
from ..io import remote
from ..pipeline import PipelineConfig
from .jobfile import LAS_SUFFIXES, find_tiles  # noqa: F401 - names of this module


class TrainSpec(StrictModel):
    """Where the model comes from.

    Attributes
    ----------
    model : path, optional
        An existing model file (``aerialmap train``) or the name of a built-in model (``lidarhd``;
        ``aerialmap models`` lists them); nothing is trained.
    tiles : list of str, optional
        Tiles to train on: file names, stems or globs matched against the job's tiles (default: all).
    truth : {"asprs"}, optional
        Train on the tiles' own ASPRS classes.
    labels : path, optional
        Polygons (.geojson, ``class`` property) or a label raster (.tif) of class indices.
    classes_from_file : bool
        No model: every tile's class raster comes from its points' own ASPRS classes mapped through the
        pipeline's class list (an already-classified survey: LiDAR HD, 3DEP, AHN).
    """

    model: Path | None = None
    tiles: list[str] | None = None
    truth: Literal["asprs"] | None = None
    labels: Path | None = None
    classes_from_file: bool = False

    @model_validator(mode="after")
    def _one_source(self) -> TrainSpec:
        if self.classes_from_file:
            if self.model is not None or self.truth is not None or self.labels is not None or self.tiles:
                raise ValueError("'classes_from_file: true' takes the tiles' own classes: give no 'model', "
                                 "'truth', 'labels' or 'tiles' with it")
            return self
        if self.model is None and self.truth is None and self.labels is None:
            raise ValueError("give 'model' (a trained model file), 'truth: asprs', 'labels' (a label file) or "
                             "'classes_from_file: true'")
        if self.model is not None and (self.truth is not None or self.labels is not None):
            raise ValueError("give either 'model' or training labels ('truth'/'labels'), not both")
        if self.truth is not None and self.labels is not None:
            raise ValueError("give either 'truth: asprs' or 'labels', not both")
        return self


class RouteSpec(StrictModel):
    """A route planned over the cost mosaic through ordered waypoints (map CRS)."""

    name: str = Field(pattern=r"^[A-Za-z0-9_\-]+$")
    waypoints: list[tuple[float, float]] = Field(min_length=2)
    planner: str = "dstar"
    margin_m: float = Field(default=100.0, ge=0, description="cost map read around the waypoints' bbox")


class OutputSpec(StrictModel):
    """What the job writes (under ``dir``).

    Attributes
    ----------
    dir : path
        Output folder: ``tiles/<tile>/`` per tile, mosaics, ``model.pt``, ``routes/``, ``report.json``.
    probabilities : bool
        Also write per-tile class probability rasters.
    dtm : bool
        Also write per-tile ground elevation rasters (and their mosaic).
    geometry : bool
        Also write per-tile geometry rasters (``geometry.tif``: obstacles, steps, slope, roofs) and their
        mosaic (``geometry.vrt``); the cost rasters use the geometry layer either way.
    write_las : bool
        Write every tile back as LAZ (``las/<tile>.laz``) with classification from its cell's class.
    las_keep_codes : list of int
        ASPRS codes left as they are by ``write_las`` (noise: 7 low, 18 high).
    unknown_code : int
        ASPRS code written for points in unclassified cells (1 = unclassified).
    """

    dir: Path
    probabilities: bool = False
    dtm: bool = False
    geometry: bool = True
    write_las: bool = False
    las_keep_codes: tuple[int, ...] = (7, 18)
    unknown_code: int = Field(default=1, ge=0, le=255)

    @field_validator("las_keep_codes")
    @classmethod
    def _codes(cls, v: tuple[int, ...]) -> tuple[int, ...]:
        if any(not 0 <= c <= 255 for c in v):
            raise ValueError("ASPRS codes must be 0..255")
        return v


class TilingSpec(StrictModel):
    """How tile footprints (the cells each tile owns in the mosaic) are found from the headers.

    Attributes
    ----------
    footprint : {"auto", "header", "lattice"}
        ``header``: the points' bounds in each header. ``lattice``: the cell of a regular tile lattice of
        ``tile_size_m`` holding the tile (origin ``tile_origin``). ``auto``: the lattice when the headers fit
        one (every tile inside one lattice cell, no two in the same), else the header bounds. Footprints
        matter where a tile's points stop short of its edge (water, a strip not flown).
    tile_size_m : float, optional
        Edge of the lattice (``lattice``; ``auto`` infers it when absent).
    tile_origin : (x, y), optional
        A lattice corner (default: 0, 0 then the south-west tile's corner).
    fingerprint : {"stat", "content"}
        How an input file is recognised when resuming: size and modification time, or a SHA-256 of the
        content (slower, survives copies).
    """

    footprint: Literal["auto", "header", "lattice"] = "auto"
    tile_size_m: float | None = Field(default=None, gt=0)
    tile_origin: tuple[float, float] | None = None
    fingerprint: Literal["stat", "content"] = "stat"

    @model_validator(mode="after")
    def _lattice_size(self) -> TilingSpec:
        if self.footprint == "lattice" and self.tile_size_m is None:
            raise ValueError("footprint 'lattice' needs 'tile_size_m'")
        return self


class RunSpec(StrictModel):
    """Where tiles are processed: ``auto`` (default: ``sync`` on a machine of 2 cores or fewer, else
    ``local``), ``local`` (a Dask LocalCluster on this machine), ``sync`` (in this process, its kernels on
    every core) or the address of a Dask scheduler (``tcp://host:8786``)."""

    scheduler: str = "auto"
    workers: int | None = Field(default=None, ge=1, description="local workers (default: all cores)")
    memory_limit: str | None = Field(default=None, description="per local worker, e.g. '4GB' (default auto)")
    unit_points: int = Field(default=1_000_000, ge=0,
                             description="small neighbouring tiles are computed together in units of up to "
                                         "this many points (0: every tile alone)")


class JobConfig(StrictModel):
    """A batch job over survey tiles.

    Attributes
    ----------
    tiles : str or list of str
        A folder (its ``*.las`` / ``*.laz``), a glob, or a list of files and globs.
    crs : str, optional
        CRS of every tile (overrides the headers), e.g. ``EPSG:2154``.
    pipeline : PipelineConfig or path
        Classes, features and model settings (inline, or a YAML file) used when training.
    train : TrainSpec
        The model source.
    vehicle : str or None
        Vehicle profile name (``configs/vehicles``) or YAML file for the cost rasters; ``null``: no cost
        rasters (the products of ``aerialmap classify`` only; a job with routes needs a vehicle).
    output : OutputSpec
        Output folder and options.
    routes : list of RouteSpec
        Routes planned over the cost mosaic.
    tiling : TilingSpec
        Tile footprints and resume fingerprints.
    run : RunSpec
        Scheduler and workers (the command line overrides them).
    """

    tiles: str | list[str]
    crs: str | None = None
    pipeline: PipelineConfig | Path = Field(default_factory=PipelineConfig)
    train: TrainSpec
    vehicle: str | None = "ugv"
    output: OutputSpec
    routes: list[RouteSpec] = Field(default_factory=list)
    tiling: TilingSpec = Field(default_factory=TilingSpec)
    run: RunSpec = Field(default_factory=RunSpec)

    @field_validator("routes")
    @classmethod
    def _unique_routes(cls, v: list[RouteSpec]) -> list[RouteSpec]:
        names = [r.name for r in v]
        if len(set(names)) != len(names):
            raise ValueError(f"route names must be unique, got {names}")
        return v

    @model_validator(mode="after")
    def _routes_need_cost(self) -> JobConfig:
        if self.routes and self.vehicle is None:
            raise ValueError("routes are planned over the cost mosaic: give a vehicle (e.g. 'vehicle: ugv') "
                             "or remove the routes")
        return self

    def pipeline_config(self) -> PipelineConfig:
        """The pipeline settings (read from their file when ``pipeline`` is a path)."""
        if isinstance(self.pipeline, PipelineConfig):
            return self.pipeline
        return load_yaml(self.pipeline, PipelineConfig)

    def tile_paths(self) -> list[Path]:
        """The tile files, sorted and unique; raises :class:`ConfigError` when none is found."""
        return find_tiles(self.tiles)


def _resolve(base: Path, value):
    if value is None:
        return None
    if remote.is_url(value):
        return value
    p = Path(value).expanduser()
    return str(p if p.is_absolute() else base / p)


def _builtin_model(base: Path, value) -> bool:
    """``model: lidarhd`` names a built-in model when no file of that name lies beside the job file."""
    from ..models import builtin_names

    return isinstance(value, str) and value in builtin_names() and not (base / value).exists()


def resolve_paths(data: dict, base: Path) -> dict:
    """Make the relative paths of a raw job mapping relative to ``base`` (the YAML file's folder)."""
    d = dict(data)
    if isinstance(d.get("tiles"), str):
        d["tiles"] = _resolve(base, d["tiles"])
    elif isinstance(d.get("tiles"), list):
        d["tiles"] = [_resolve(base, t) for t in d["tiles"]]
    if isinstance(d.get("pipeline"), str):
        d["pipeline"] = _resolve(base, d["pipeline"])
    if isinstance(d.get("train"), dict):
        t = dict(d["train"])
        for k in ("model", "labels"):
            if t.get(k) is not None and not (k == "model" and _builtin_model(base, t[k])):
                t[k] = _resolve(base, t[k])
        d["train"] = t
    if isinstance(d.get("output"), dict) and d["output"].get("dir") is not None:
        d["output"] = {**d["output"], "dir": _resolve(base, d["output"]["dir"])}
    veh = d.get("vehicle")
    if isinstance(veh, str) and veh.endswith((".yaml", ".yml")):
        d["vehicle"] = _resolve(base, veh)
    return d


def load_job(path: str | Path) -> JobConfig:
    """Read and validate a job YAML file; relative paths are taken relative to its folder."""
    p = Path(path)
    data = read_yaml(p)
    if not isinstance(data, dict):
        raise ConfigError(f"{p}: expected a mapping of keys to values (see docs/batch.md)")
    return validate(JobConfig, resolve_paths(data, p.resolve().parent), source=str(p))
