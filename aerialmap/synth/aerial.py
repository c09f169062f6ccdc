"""A synthetic colourised aerial lidar survey with per-point ground truth: the embedded default data.

The scene (:mod:`aerialmap.synth.scene`) holds a gently sloped, undulating terrain, a network of asphalt
roads, grass with low shrubs, broadleaf and conifer trees (some overhanging buildings), buildings with flat
or gabled roofs coloured like the roads, and patches that return no pulse (water). A jittered scan-line
pattern of ``density_per_m2`` pulses per m2 samples it; pulses through a crown give several returns (first
on the crown, intermediate ones inside it, and with some probability a last return on what lies below).

Ground truth
------------
Every point is labelled by the material its return hit: crown returns are ``tree``, the last return of a
pulse that went through a crown is the road, grass or roof below it. A 0.3 m cell's truth is the majority
class of its points, which under a crown is ``tree`` (most returns of such pulses are in the crown).
Outliers (birds, multipath) are ASPRS 7 "low point (noise)" and ``point_class == -1``. Colour comes from
a virtual orthophoto, as in real colourised surveys: every return of a pulse gets the colour of the
topmost surface at its position (ground returns under a tree are green). Intensity depends on the
material the return hit and drops for later returns of a pulse.

Size
----
The number of points is about ``POINTS_PER_PULSE * density_per_m2 * area`` (with the default scene about
1.1 points per pulse): the default 120 m x 120 m survey holds about 0.29 M points, ``size_m=(230, 230)``
about 1 M and ``size_m=(725, 725)`` about 10 M; :func:`config_for_points` picks the size for a count.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pydantic import Field, model_validator

from ..config import StrictModel
from ..errors import InputError
from ..io.pointcloud import PointCloud, normalise_crs, write_las
from . import scene as sc

log = logging.getLogger(__name__)

CLASS_NAMES = ["road", "grass", "tree", "building"]
ASPRS_CODES = np.array([11, 3, 5, 6], dtype=np.uint8)  # per class index
ASPRS_NOISE = 7
POINTS_PER_PULSE = 1.1  # measured on the default scene (see the module docstring)
_MAX_RETURNS = 5
_GRASS_GREEN = np.array([0.33, 0.47, 0.20])
_GRASS_DRY = np.array([0.52, 0.49, 0.33])
# mean intensity (fraction of 65535) of a return by class hit; roofs are deliberately close to asphalt
_INTENSITY = np.array([0.14, 0.40, 0.30, 0.15])
_WALL_INTENSITY = 0.25

Range = tuple[float, float]


class SurveyConfig(StrictModel):
    """Parameters of a synthetic survey. Object counts are per hectare so larger surveys look alike."""

    size_m: tuple[float, float] = Field((120.0, 120.0), description="width (x) and height (y) in metres")
    origin: tuple[float, float] = Field((500000.0, 4100000.0), description="lower-left corner, projected m")
    crs: str = "EPSG:32611"
    density_per_m2: float = Field(18.0, gt=0, le=500, description="pulses per m2 (about 1.6 per 0.3 m cell)")
    seed: int = 0
    base_elevation_m: float = 350.0
    slope_percent: float = Field(3.0, ge=0, le=30)
    slope_azimuth_deg: float = 35.0
    relief_m: float = Field(2.0, ge=0, le=50, description="amplitude of the undulations and bumps")
    road_spacing_m: float = Field(60.0, gt=10)
    road_width_m: Range = (4.0, 8.0)
    buildings_per_ha: float = Field(7.0, ge=0)
    building_size_m: Range = (8.0, 25.0)
    building_height_m: Range = (3.0, 12.0)
    gabled_fraction: float = Field(0.5, ge=0, le=1)
    trees_per_ha: float = Field(45.0, ge=0)
    tree_radius_m: Range = (3.0, 8.0)
    tree_height_m: Range = (5.0, 15.0)
    overhang_fraction: float = Field(0.15, ge=0, le=1, description="share of trees placed over a roof edge")
    shrubs_per_ha: float = Field(80.0, ge=0)
    nodata_patches_per_ha: float = Field(1.0, ge=0)
    nodata_radius_m: Range = (3.0, 7.0)
    dropout_fraction: float = Field(0.02, ge=0, lt=1, description="pulses lost at random")
    wall_fraction: float = Field(0.04, ge=0, le=1, description="wall points per m2 of wall, per unit density")
    z_noise_m: float = Field(0.025, ge=0)
    color_noise: float = Field(0.03, ge=0, description="per-point colour noise, fraction of full scale")
    intensity_noise: float = Field(0.15, ge=0, description="relative (log-normal) intensity noise")
    outlier_fraction: float = Field(2e-4, ge=0, le=0.1)
    train_fraction: float = Field(0.1, gt=0, le=1, description="share of the area in the training box")

    @model_validator(mode="after")
    def _check(self) -> SurveyConfig:
        if min(self.size_m) <= 0:
            raise ValueError(f"size_m must be positive, got {self.size_m}")
        for name in ("road_width_m", "building_size_m", "building_height_m", "tree_radius_m",
                     "tree_height_m", "nodata_radius_m"):
            lo, hi = getattr(self, name)
            if not 0 < lo <= hi:
                raise ValueError(f"{name} must be (low, high) with 0 < low <= high, got {(lo, hi)}")
        return self


@dataclass(eq=False)
class SyntheticSurvey:
    """A synthetic survey and its ground truth.

    Attributes
    ----------
    cloud : PointCloud
        x, y, z (float64, on the 1 mm LAS lattice), intensity, rgb (uint16, 16-bit colour), return_number,
        number_of_returns, classification (ASPRS: 11 road, 3 grass, 5 tree, 6 building, 7 noise), crs (WKT).
    point_class : ndarray of int8
        Per point, index into ``class_names``; -1 for outliers.
    class_names : list of str
        ``["road", "grass", "tree", "building"]`` (the default class list).
    train_box : tuple
        ``(xmin, ymin, xmax, ymax)`` of a labelled region with about ``train_fraction`` of the area and
        every class.
    dtm : callable
        The true terrain ``dtm(x, y) -> z``.
    bounds : tuple
        ``(xmin, ymin, xmax, ymax)`` of the survey (or tile); every point has ``xmin <= x < xmax``, same in y.
    config : SurveyConfig
        The configuration it was made from.
    """

    cloud: PointCloud
    point_class: np.ndarray
    class_names: list[str]
    train_box: tuple[float, float, float, float]
    dtm: Callable[[np.ndarray, np.ndarray], np.ndarray]
    bounds: tuple[float, float, float, float]
    config: SurveyConfig

    def __len__(self) -> int:
        return len(self.cloud)


def config_for_points(n_points: int, **overrides) -> SurveyConfig:
    """A square survey sized to hold about ``n_points`` points (other settings from ``overrides``)."""
    if n_points <= 0:
        raise InputError(f"n_points must be positive, got {n_points}")
    density = overrides.get("density_per_m2", SurveyConfig.model_fields["density_per_m2"].default)
    side = math.sqrt(n_points / (density * POINTS_PER_PULSE))
    return SurveyConfig(**{"size_m": (side, side), **overrides})


def _scan_lattice(cfg: SurveyConfig, rng: np.random.Generator) -> sc.Lattice:
    """Jittered scan lines along x: a per-line wobble in y and per-pulse jitter, one pulse per node."""
    (w, h), (ox, oy) = cfg.size_m, cfg.origin
    dy = 1.1 / math.sqrt(cfg.density_per_m2)
    dx = 1.0 / (cfg.density_per_m2 * dy)
    nx, ny = math.ceil(w / dx), math.ceil(h / dy)
    line = rng.uniform(-0.25, 0.25, (ny, 1))
    X = ox + (np.arange(nx) + 0.5 + rng.uniform(-0.45, 0.45, (ny, nx))) * dx
    Y = oy + (np.arange(ny)[:, None] + 0.5 + line + rng.uniform(-0.2, 0.2, (ny, nx))) * dy
    return sc.Lattice(ox, oy, dx, dy, X, Y)


def _colour_of_pulses(cfg, layout: sc.Layout, x, y, mat, obj, tree, canopy, rng) -> np.ndarray:
    """Orthophoto colour (0..1 rgb) at each pulse: the topmost surface's colour."""
    c = np.empty((x.shape[0], 3), dtype=np.float32)
    xr, yr = x - cfg.origin[0], y - cfg.origin[1]
    g = ~canopy & (mat == sc.GRASS)
    dry = np.clip(0.35 + 0.35 * np.sin(xr[g] / 23.0 + 1.3) * np.sin(yr[g] / 17.0 + 0.4)
                  + 0.15 * np.sin((xr[g] + yr[g]) / 7.0), 0.0, 0.8)[:, None]
    bright = 1.0 + 0.1 * np.sin(xr[g] / 3.1) * np.cos(yr[g] / 2.7)
    c[g] = ((1 - dry) * _GRASS_GREEN + dry * _GRASS_DRY) * bright[:, None]
    r = ~canopy & (mat == sc.ROAD)
    tones = np.array([rd.tone for rd in layout.roads])
    c[r] = tones[obj[r]][:, None] * np.array([1.0, 1.0, 1.03])
    b = ~canopy & (mat == sc.BUILDING)
    btones = np.array([bd.tone for bd in layout.buildings] or [0.4])
    tint = 1.0 + 0.02 * np.sin(np.arange(btones.shape[0]) * 2.3)[:, None] * np.array([1.0, 0.0, -1.0])
    c[b] = btones[obj[b]][:, None] * tint[obj[b]]
    c[canopy] = layout.trees.tone[tree[canopy]] * rng.uniform(0.7, 1.15, (int(canopy.sum()), 1))
    return c


def _returns(cfg, scene_p: dict, rng: np.random.Generator) -> dict:
    """Expand pulses into returns: pulse index, height above terrain, class hit, rank, returns per pulse."""
    hs, top, bot, mat = scene_p["hs"], scene_p["top"], scene_p["bot"], scene_p["mat"]
    n = hs.shape[0]
    top_n = top + rng.normal(0.0, 0.3, n).astype(np.float32)  # leaves make the crown surface rough
    canopy = np.isfinite(top) & (top_n > hs + 0.3)
    lo = np.where(canopy, np.maximum(np.nan_to_num(bot), hs), hs)
    first = np.where(canopy, np.maximum(top_n - rng.exponential(0.4, n), lo), hs)
    n_int = np.where(canopy, np.minimum(rng.poisson(0.25 * np.maximum(first - lo, 0.0)), 2), 0)
    pen = np.zeros(n, dtype=np.int64)
    pen[canopy] = rng.random(int(canopy.sum())) < scene_p["pen"][canopy]
    total = np.where(canopy, 1 + n_int + pen, 1).astype(np.int64)
    total = np.minimum(total, _MAX_RETURNS)
    pulse = np.repeat(np.arange(n), total)
    start = np.cumsum(total) - total
    rank = np.arange(pulse.shape[0]) - start[pulse]
    tot = total[pulse]
    is_can = canopy[pulse]
    ground_ret = ~is_can | ((pen[pulse] == 1) & (rank == tot - 1))
    inter = is_can & ~ground_ret & (rank > 0)
    h = np.where(ground_ret, hs[pulse], first[pulse]).astype(np.float64)
    k = (rank[inter] - 1 + rng.random(int(inter.sum()))) / (n_int[pulse[inter]] + 1)
    h[inter] = first[pulse[inter]] - (first[pulse[inter]] - lo[pulse[inter]]) * k
    grass_hit = ground_ret & (mat[pulse] == sc.GRASS)
    h[grass_hit] += np.abs(rng.normal(0.0, 0.03, int(grass_hit.sum())))
    cls = np.where(ground_ret, mat[pulse], sc.TREE).astype(np.int8)
    return {"pulse": pulse, "h": h, "cls": cls, "rank": rank, "total": tot, "canopy": canopy}


def _wall_points(cfg: SurveyConfig, layout: sc.Layout, rng: np.random.Generator):
    """Sparse points on building walls (x, y, z, building index)."""
    bl = layout.buildings
    if not bl or cfg.wall_fraction == 0:
        return np.zeros((0, 3)), np.zeros(0, dtype=np.int64)
    per = np.array([2 * (b.length + b.width) for b in bl])
    eave = np.array([b.eave_h for b in bl])
    counts = rng.poisson(cfg.wall_fraction * cfg.density_per_m2 * per * eave)
    idx = np.repeat(np.arange(len(bl)), counts)
    L = np.array([b.length for b in bl])[idx]
    W = np.array([b.width for b in bl])[idx]
    s = rng.random(idx.shape[0]) * 2 * (L + W)
    u = np.select([s < L, s < L + W, s < 2 * L + W], [s - L / 2, L / 2, L / 2 - (s - L - W)], -L / 2)
    v = np.select([s < L, s < L + W, s < 2 * L + W], [-W / 2, -W / 2 + (s - L), W / 2],
                  W / 2 - (s - 2 * L - W))
    ang = np.array([b.angle for b in bl])[idx]
    cx, cy = np.array([b.cx for b in bl])[idx], np.array([b.cy for b in bl])[idx]
    x = cx + u * np.cos(ang) - v * np.sin(ang)
    y = cy + u * np.sin(ang) + v * np.cos(ang)
    z = np.array([b.base_z for b in bl])[idx] + rng.random(idx.shape[0]) * eave[idx]
    return np.column_stack([x, y, z]), idx


def _train_box(cfg: SurveyConfig, x, y, cls) -> tuple[float, float, float, float]:
    """The box of ``train_fraction`` of the area whose worst-represented class is best represented."""
    (w, h), (ox, oy), step = cfg.size_m, cfg.origin, 2.0
    nbx, nby = max(1, math.ceil(w / step)), max(1, math.ceil(h / step))
    ok = cls >= 0
    bi = np.minimum(((x[ok] - ox) // step).astype(np.int64), nbx - 1)
    bj = np.minimum(((y[ok] - oy) // step).astype(np.int64), nby - 1)
    k = len(CLASS_NAMES)
    counts = np.bincount((bj * nbx + bi) * k + cls[ok], minlength=nbx * nby * k).reshape(nby, nbx, k)
    integral = np.zeros((nby + 1, nbx + 1, k))
    integral[1:, 1:] = counts.cumsum(0).cumsum(1)
    side = math.sqrt(cfg.train_fraction)
    bw, bh = max(1, min(nbx, round(side * w / step))), max(1, min(nby, round(side * h / step)))
    box = (integral[bh:, bw:] - integral[:-bh, bw:] - integral[bh:, :-bw] + integral[:-bh, :-bw])
    share = counts.sum((0, 1)) / max(counts.sum(), 1)
    frac = box / np.maximum(box.sum(-1, keepdims=True), 1)
    score = (frac / np.maximum(share, 1e-9)).min(-1)
    j, i = np.unravel_index(int(np.argmax(score)), score.shape)
    xmin, ymin = ox + i * step, oy + j * step
    return (xmin, ymin, min(xmin + bw * step, ox + w), min(ymin + bh * step, oy + h))


def make_survey(config: SurveyConfig | None = None) -> SyntheticSurvey:
    """Generate a synthetic colourised aerial lidar survey with per-point ground truth.

    Parameters
    ----------
    config : SurveyConfig, optional
        Scene and scan settings; the defaults give a 120 m x 120 m survey of about 0.29 M points.

    Returns
    -------
    SyntheticSurvey
        The point cloud, per-point classes, the training box and the true terrain. The same config always
        gives identical arrays.
    """
    cfg = config or SurveyConfig()
    layout_ss, scan_ss = np.random.SeedSequence(cfg.seed).spawn(2)
    rng = np.random.default_rng(scan_ss)
    layout = sc.make_layout(cfg, np.random.default_rng(layout_ss))
    terrain = layout.terrain
    lat = _scan_lattice(cfg, rng)
    ground = terrain(lat.X, lat.Y)
    painted = sc.paint_scene(layout, lat, ground)
    (w, h), (ox, oy) = cfg.size_m, cfg.origin
    keep = ((painted.material != sc.NODATA) & (lat.X < ox + w) & (lat.Y < oy + h)
            & (rng.random(lat.X.shape) >= cfg.dropout_fraction))
    idx = np.flatnonzero(keep)
    px, py, pt = lat.X.ravel()[idx], lat.Y.ravel()[idx], ground.ravel()[idx]
    mat, obj, tree = painted.material.ravel()[idx], painted.obj.ravel()[idx], painted.tree.ravel()[idx]
    t = layout.trees
    pen = np.where(tree >= 0, t.penetration[np.maximum(tree, 0)] if len(t) else 0.0, 0.0)
    ret = _returns(cfg, {"hs": painted.surface_h.ravel()[idx], "top": painted.canopy_top.ravel()[idx],
                         "bot": painted.canopy_bottom.ravel()[idx], "mat": mat, "pen": pen}, rng)
    pulse, cls, rank = ret["pulse"], ret["cls"], ret["rank"]
    m = pulse.shape[0]
    jit = np.where(rank > 0, 1.0, 0.0)[:, None] * rng.normal(0.0, 0.1, (m, 2))  # off-nadir spread
    x = np.clip(px[pulse] + jit[:, 0], ox, ox + w - 1e-3)
    y = np.clip(py[pulse] + jit[:, 1], oy, oy + h - 1e-3)
    z = pt[pulse] + ret["h"] + rng.normal(0.0, cfg.z_noise_m, m)
    colour = _colour_of_pulses(cfg, layout, px, py, mat, obj, tree, ret["canopy"], rng)[pulse]
    inten = _INTENSITY[cls] * np.where(ret["canopy"][pulse], 0.7 ** rank, 1.0)
    hit_obj = obj[pulse]
    for code, objs in ((sc.ROAD, layout.roads), (sc.BUILDING, layout.buildings)):
        sel = cls == code
        factor = 1.0 + 0.2 * (np.array([o.tone for o in objs] or [0.4]) - 0.4) / 0.07
        inten[sel] *= factor[hit_obj[sel]]
    rn, nr = rank + 1, ret["total"]
    # walls, then outliers
    wall_xyz, wall_b = _wall_points(cfg, layout, rng)
    inside = ((wall_xyz[:, 0] >= ox) & (wall_xyz[:, 0] < ox + w) & (wall_xyz[:, 1] >= oy)
              & (wall_xyz[:, 1] < oy + h))
    wall_xyz, wall_b = wall_xyz[inside], wall_b[inside]
    nw = wall_b.shape[0]
    btones = np.array([b.tone for b in layout.buildings] or [0.4])
    x, y, z = (np.concatenate([x, wall_xyz[:, 0]]), np.concatenate([y, wall_xyz[:, 1]]),
               np.concatenate([z, wall_xyz[:, 2] + rng.normal(0.0, cfg.z_noise_m, nw)]))
    colour = np.concatenate([colour, np.repeat(btones[wall_b][:, None], 3, axis=1) * 1.1])
    inten = np.concatenate([inten, np.full(nw, _WALL_INTENSITY)])
    cls = np.concatenate([cls, np.full(nw, sc.BUILDING, dtype=np.int8)])
    rn = np.concatenate([rn, np.ones(nw, dtype=np.int64)])
    nr = np.concatenate([nr, np.ones(nw, dtype=np.int64)])
    n_out = round(cfg.outlier_fraction * x.shape[0])
    src = rng.choice(x.shape[0], n_out, replace=False) if n_out else np.zeros(0, dtype=np.int64)
    up = rng.random(n_out) < 0.7
    dz = np.where(up, rng.uniform(8.0, 40.0, n_out), -rng.uniform(2.0, 10.0, n_out))
    x, y, z = np.concatenate([x, x[src]]), np.concatenate([y, y[src]]), np.concatenate([z, z[src] + dz])
    colour = np.concatenate([colour, colour[src]])
    inten = np.concatenate([inten, inten[src]])
    cls = np.concatenate([cls, np.full(n_out, -1, dtype=np.int8)])
    rn = np.concatenate([rn, np.ones(n_out, dtype=np.int64)])
    nr = np.concatenate([nr, np.ones(n_out, dtype=np.int64)])
    n = x.shape[0]
    colour = colour + rng.normal(0.0, cfg.color_noise, (n, 3))
    rgb = np.round(np.clip(colour, 0.0, 1.0) * 65535).astype(np.uint16)
    inten = inten * np.exp(rng.normal(0.0, cfg.intensity_noise, n))
    intensity = np.round(np.clip(inten, 0.0, 1.0) * 65535).astype(np.uint16)
    classification = np.where(cls >= 0, ASPRS_CODES[np.maximum(cls, 0)], ASPRS_NOISE).astype(np.uint8)
    cloud = PointCloud(x=np.round(x, 3), y=np.round(y, 3), z=np.round(z, 3), intensity=intensity, rgb=rgb,
                       return_number=rn.astype(np.uint8), number_of_returns=nr.astype(np.uint8),
                       classification=classification, crs=normalise_crs(cfg.crs))
    box = _train_box(cfg, cloud.x, cloud.y, cls)
    log.info("synthetic survey: %d points (%d pulses, %d roads, %d buildings, %d trees)", n, idx.shape[0],
             len(layout.roads), len(layout.buildings), len(t))
    return SyntheticSurvey(cloud=cloud, point_class=cls, class_names=list(CLASS_NAMES), train_box=box,
                           dtm=terrain, bounds=(ox, oy, ox + w, oy + h), config=cfg)


def write_survey(survey: SyntheticSurvey, path, *, point_format: int = 7) -> Path:
    """Write a survey's points as LAS or LAZ (by suffix), atomically; ASPRS classes in ``classification``."""
    p = Path(path)
    if p.suffix.lower() not in (".las", ".laz"):
        raise InputError(f"cannot write {p}: the name must end in .las or .laz")
    return write_las(p, survey.cloud, point_format=point_format)


def split_survey(survey: SyntheticSurvey, n_x: int, n_y: int) -> list[SyntheticSurvey]:
    """Split a survey into ``n_x`` x ``n_y`` adjacent tiles by x/y bounds.

    Tiles are ordered row by row from the south-west; each keeps the survey's ``train_box`` and ``dtm`` and
    has its own ``bounds``. Every point lands in exactly one tile.
    """
    if n_x < 1 or n_y < 1:
        raise InputError(f"need at least one tile along x and y, got {n_x} x {n_y}")
    x0, y0, x1, y1 = survey.bounds
    xe, ye = np.linspace(x0, x1, n_x + 1), np.linspace(y0, y1, n_y + 1)
    ix = np.clip(np.searchsorted(xe, survey.cloud.x, side="right") - 1, 0, n_x - 1)
    iy = np.clip(np.searchsorted(ye, survey.cloud.y, side="right") - 1, 0, n_y - 1)
    tiles = []
    for j in range(n_y):
        for i in range(n_x):
            sel = np.flatnonzero((ix == i) & (iy == j))
            tiles.append(SyntheticSurvey(
                cloud=survey.cloud.subset(sel), point_class=survey.point_class[sel],
                class_names=list(survey.class_names), train_box=survey.train_box, dtm=survey.dtm,
                bounds=(float(xe[i]), float(ye[j]), float(xe[i + 1]), float(ye[j + 1])),
                config=survey.config))
    return tiles


def make_tiles(config: SurveyConfig | None, n_x: int, n_y: int) -> list[SyntheticSurvey]:
    """Generate one survey and split it into ``n_x`` x ``n_y`` adjacent tiles (see :func:`split_survey`)."""
    return split_survey(make_survey(config), n_x, n_y)
