"""The work of a batch run: one task per tile (grids, halos, neighbours, resume key), the point stores and
ground blocks of the survey's ground pass, and the units of neighbouring small tiles computed together.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from ..grid import Grid
from .tiles import TileIndex, footprint_grid, store_key, store_status, work_grid
from .tilework import GroundTask, LasSpec, StoreTask, TileTask, UnitTask, ground_cells, sha256_file, task_key

# units of tiles: neighbouring small tiles computed together, up to this many points (their own), as long as
# the survey keeps at least MIN_UNITS units (so that every worker stays busy). The partition depends on the
# tiles only (not on the scheduler nor on which tiles a rerun has to redo): a tile is always computed in the
# same unit, so its outputs are the same whatever was done before.
UNIT_POINTS = 1_000_000
MIN_UNITS = 8


def unit_groups(tasks: list[TileTask], *, unit_points: int = UNIT_POINTS) -> list[list[TileTask]]:
    """Every tile of the survey grouped into units of ``k`` x ``k`` neighbouring tiles of the tile lattice
    (tiles by the centre of their footprint): the largest ``k`` whose units hold at most ``unit_points``
    points and that leaves at least :data:`MIN_UNITS` units (one tile per unit when ``unit_points`` is 0
    or the tiles are large). A small tile is then computed with its neighbours: one halo and one
    classification for the unit, not one per tile."""
    if not tasks:
        return []
    want = min(len(tasks), MIN_UNITS)
    side = float(np.median([max(t.tile.footprint[2] - t.tile.footprint[0],
                                t.tile.footprint[3] - t.tile.footprint[1]) for t in tasks]))
    x0 = min(t.tile.footprint[0] for t in tasks)
    y0 = min(t.tile.footprint[1] for t in tasks)

    def groups(k: int) -> list[list[TileTask]]:
        out: dict[tuple, list[TileTask]] = {}
        for t in tasks:
            cx = (t.tile.footprint[0] + t.tile.footprint[2]) / 2
            cy = (t.tile.footprint[1] + t.tile.footprint[3]) / 2
            out.setdefault((int((cx - x0) // (k * side)), int((cy - y0) // (k * side))), []).append(t)
        return [out[key] for key in sorted(out)]

    best = [[t] for t in tasks]
    span = max(max(t.tile.footprint[2] for t in tasks) - x0, max(t.tile.footprint[3] for t in tasks) - y0)
    k = 2
    while unit_points > 0 and side > 0 and (k - 1) * side < span:
        g = groups(k)
        if len(g) < want or max(sum(t.tile.count for t in m) for m in g) > unit_points:
            break
        best, k = g, k + 1
    return best


def make_units(groups: list[list[TileTask]], pending: set[str]) -> list[UnitTask]:
    """The units to run: every group (:func:`unit_groups`, its tasks planned by :func:`plan_ground_pass`)
    holding a pending tile, computed whole; its complete tiles are not written again (``skip``)."""
    units = []
    for i, members in enumerate(groups):
        if not any(t.tile.name in pending for t in members):
            continue
        if len(members) == 1:
            units.append(UnitTask.of(members[0]))
            continue
        work = Grid.from_dict(members[0].work_grid)
        for t in members[1:]:
            work = work.union(Grid.from_dict(t.work_grid))
        ground = None
        if members[0].ground is not None:
            g0 = members[0].ground
            ground = {**g0, "grid": ground_cells(work, Grid.from_dict(g0["grid"]).cell_size,
                                                 members[0].crs).to_dict()}
        units.append(UnitTask(name=f"unit{i:04d}", tasks=tuple(members), work_grid=work.to_dict(), ground=ground,
                              skip=tuple(t.tile.name for t in members if t.tile.name not in pending)))
    return units


def cost_pad_cells(vehicle, cell_size: float) -> int:
    """Cells around a tile the cost stage reads: the inflation radius plus the widest window of the
    geometry policy (the roof window, the 3 x 3 obstacle window, the slope gradient) and the square of the
    unknown-area opening (twice its side: erosion then dilation)."""
    if vehicle is None:
        return 0
    reach = max(1, vehicle.roof_window // 2)
    if vehicle.unknown_max_gap_m is not None:
        reach += 2 * (int(math.floor(vehicle.unknown_max_gap_m / cell_size + 1e-9)) + 1)
    return int(math.ceil(vehicle.radius_m / cell_size)) + reach + 1


def from_file_spec(pipeline) -> dict:
    """The ``classes_from_file`` settings of tile tasks from a :class:`~aerialmap.pipeline.PipelineConfig`."""
    return {"classes": pipeline.classes, "cell_size": pipeline.features.cell_size,
            "ground": pipeline.features.ground.model_dump(mode="json")}


# points of one ground block with its halo at most (about 60 bytes per point in the ground filter)
GROUND_BLOCK_POINTS = 16_000_000
WORK_DIR = ".work"  # point stores and ground blocks of a run, under the output folder; removed at its end


def ground_pass_for(ground) -> bool:
    """Whether tiles take their DTM from a ground pass over the survey (``smrf``: its halo is ~10 times
    the features'); the ``lowest`` ground reaches 11 m and is computed on each tile with its halo."""
    return ground.method == "smrf"


def make_tasks(index: TileIndex, model_path: Path | None, out_root: Path, *, tile_dir: Callable[[str], Path],
               vehicle=None, probabilities: bool = False, dtm: bool = False, geometry: bool = False,
               las: Callable[[str], LasSpec] | None = None, classes_from_file: dict | None = None,
               work_dir: Path | None = None) -> list[TileTask]:
    """One task per usable tile of the index, with its grids, neighbours and resume key.

    With the ``smrf`` ground the tile's work grid holds only the features' halo (a few metres) and its DTM
    comes from the survey's ground pass (:func:`plan_ground_pass`); ``neighbours`` is still every tile
    within the whole halo (ground included), whose points the tile's outputs depend on. Points are read
    from the tiles' point stores under ``work_dir`` (default ``out_root/.work``).
    With ``classes_from_file`` (:func:`from_file_spec`) and no model, tiles take their points' own classes;
    the halo then covers the ground model and the 5 x 5 label window."""
    from ..features.ground_config import GroundConfig, required_halo_m
    from ..pipeline import load_model, model_halo_m

    if classes_from_file is not None:
        cell = float(classes_from_file["cell_size"])
        ground = GroundConfig.model_validate(classes_from_file["ground"])
        halo = float(required_halo_m(ground)) + 3 * cell
        small = 5 * cell  # the label window and the bilinear heights
        digest, model_path = "", ""
    else:
        model = load_model(model_path)
        digest = sha256_file(model_path)
        cell = model.feature_config.cell_size
        ground = model.feature_config.ground
        halo = model_halo_m(model)
        small = model_halo_m(model, include_ground=False)
    two_pass = ground_pass_for(ground)
    survey = index.survey_grid(cell)
    cpad = cost_pad_cells(vehicle, cell)
    pad = int(math.ceil(halo / cell - 1e-9)) + cpad
    small_pad = int(math.ceil(small / cell - 1e-9)) + cpad
    work_root = Path(work_dir) if work_dir is not None else Path(out_root) / WORK_DIR
    stores = {t.name: (str(work_root / "points" / t.name), store_key(t, index.crs, cell)) for t in index.tiles}
    tasks = []
    for t in index.tiles:
        tg = footprint_grid(t, survey)
        full = work_grid(tg, survey, pad)
        wg = work_grid(tg, survey, small_pad) if two_pass else full
        neigh = tuple(index.touching(full.bounds))
        task = TileTask(tile=t, neighbours=neigh, crs=index.crs, tile_grid=tg.to_dict(),
                        work_grid=wg.to_dict(), survey_grid=survey.to_dict(), cost_pad=cpad,
                        model_path=str(model_path), model_hash=digest, out_dir=str(tile_dir(t.name)),
                        vehicle=vehicle, probabilities=probabilities, dtm=dtm, geometry=geometry,
                        las=las(t.name) if las else None, classes_from_file=classes_from_file,
                        stores={n.name: stores[n.name] for n in neigh},
                        ground={"grid": ground_cells(wg, ground.cell_size_m, index.crs).to_dict(),
                                "config": ground.model_dump(mode="json")} if two_pass else None)
        tasks.append(replace(task, key=task_key(task)))
    return tasks


def plan_ground_pass(todo: list[TileTask], index: TileIndex, work_root: Path, *, parallel: int = 1,
                     block_points: int = GROUND_BLOCK_POINTS, groups: list[list[TileTask]] | None = None,
                     max_halo_share: float | None = None
                     ) -> tuple[list[TileTask], list[StoreTask], list[GroundTask], dict[str, str]]:
    """The point stores and ground blocks the pending tiles need.

    The pending tiles are grouped in blocks of whole tiles (as few as possible, but at least ``parallel``
    when there are that many tiles, each within ``block_points`` points with its halo); each block runs
    the ground filter once on its tiles padded by the ground halo and keeps the ground cells its tiles
    take. Returns ``(tasks with their block's file, store tasks, ground tasks, tile name -> block name)``;
    stores already complete are not redone. ``groups``: the units of tiles (:func:`unit_groups`) that
    ``todo`` is made of; a block then holds whole units (a unit takes its DTM from one block).
    ``max_halo_share``: when the ``parallel`` blocks would filter more than this times the points of one
    block over all (their halos overlapping on a compact survey), one block is taken instead (it must fit
    ``block_points``).
    """
    from ..features.ground_config import GroundConfig, required_halo_m

    cell = Grid.from_dict(todo[0].survey_grid).cell_size if todo else 0.3
    # every tile's store, also those no pending tile reads but a ground block's halo reaches (a rerun)
    all_stores = {t.name: (str(work_root / "points" / t.name), store_key(t, index.crs, cell)) for t in index.tiles}
    need_stores = {n for t in todo for n in (t.stores or {})}

    def store_tasks() -> list[StoreTask]:
        return [StoreTask(tile=t, folder=all_stores[t.name][0], key=all_stores[t.name][1], crs=index.crs,
                          cell_size=cell)
                for t in index.tiles if t.name in need_stores and store_status(Path(all_stores[t.name][0]),
                                                                                 all_stores[t.name][1]) is None]

    two = [t for t in todo if t.ground is not None]
    if not two:
        return todo, store_tasks(), [], {}
    survey = Grid.from_dict(two[0].survey_grid)
    config = GroundConfig.model_validate(two[0].ground["config"])
    gpad = int(math.ceil((required_halo_m(config) + 2 * config.cell_size_m + 1.0) / cell - 1e-9))
    if groups is None:
        items = two
    else:  # whole units: each seen by _ground_blocks as one tile over the union of its footprints
        items = [_Unit(_Box((min(t.tile.footprint[0] for t in g), min(t.tile.footprint[1] for t in g),
                             max(t.tile.footprint[2] for t in g), max(t.tile.footprint[3] for t in g))), tuple(g))
                 for g in groups if g[0].ground is not None]
    split = _ground_blocks(items, index, survey, gpad, parallel, block_points)
    if max_halo_share is not None and len(split) > 1:
        halo_m = gpad * survey.cell_size
        one = _ground_blocks(items, index, survey, gpad, 1, block_points)
        many, whole = _block_points(split, index, halo_m), _block_points(one, index, halo_m)
        if len(one) == 1 and sum(many) > max_halo_share * sum(whole):
            split = one
    blocks = split if groups is None else [[t for u in b for t in u.members] for b in split]
    grounds, block_of, out = [], {}, []
    for b, members in enumerate(blocks):
        union = keep = None
        for t in members:
            wg = Grid.from_dict(t.work_grid)
            kg = Grid.from_dict(t.ground["grid"])
            union = wg if union is None else union.union(wg)
            keep = kg if keep is None else keep.union(kg)
        extent = union.pad(gpad).clip(survey)
        touching = tuple(index.touching(extent.bounds))
        name = f"block{b:04d}"
        g = GroundTask(name=name, tiles=touching, crs=index.crs, extent=extent.to_dict(), keep=keep.to_dict(),
                       config=config.model_dump(mode="json"), stores={n.name: all_stores[n.name] for n in touching},
                       out=str(work_root / "ground" / f"{name}.npy"),
                       points=_points_in(extent.bounds, touching))
        grounds.append(g)
        need_stores.update(n.name for n in touching)
        for t in members:
            block_of[t.tile.name] = name
    for t in todo:
        if t.ground is not None:
            t = replace(t, ground={**t.ground, "file": next(g.out for g in grounds
                                                             if g.name == block_of[t.tile.name])})
        out.append(t)
    return out, store_tasks(), grounds, block_of


@dataclass(frozen=True)
class _Box:
    footprint: tuple[float, float, float, float]


@dataclass(frozen=True)
class _Unit:
    """A unit of tiles as :func:`_ground_blocks` sees a tile (its ``tile.footprint``)."""

    tile: _Box
    members: tuple


def _points_in(bbox, tiles) -> int:
    """Points of ``tiles`` estimated inside ``bbox`` (each tile's count by the overlap of its bounds)."""
    n = 0.0
    for t in tiles:
        x0, y0, x1, y1 = t.bounds
        w, h = max(x1 - x0, 1e-9), max(y1 - y0, 1e-9)
        ox = max(0.0, min(x1, bbox[2]) - max(x0, bbox[0]))
        oy = max(0.0, min(y1, bbox[3]) - max(y0, bbox[1]))
        n += t.count * min(1.0, ox / w) * min(1.0, oy / h)
    return int(n)


def _block_points(blocks: list[list], index: TileIndex, halo_m: float) -> list[int]:
    """Points of each block of tiles (or units) with the ground halo, estimated from the tiles' counts."""
    sizes = []
    for members in blocks:
        fx0 = min(t.tile.footprint[0] for t in members) - halo_m
        fy0 = min(t.tile.footprint[1] for t in members) - halo_m
        fx1 = max(t.tile.footprint[2] for t in members) + halo_m
        fy1 = max(t.tile.footprint[3] for t in members) + halo_m
        sizes.append(_points_in((fx0, fy0, fx1, fy1), index.tiles))
    return sizes


def _ground_blocks(tasks: list[TileTask], index: TileIndex, survey: Grid, gpad: int, parallel: int,
                   block_points: int) -> list[list[TileTask]]:
    """Pending tiles grouped into blocks of ``mx`` x ``my`` cells over the survey (tiles by the centre of
    their footprint): the fewest blocks, at least ``parallel`` (or one per tile), each within
    ``block_points`` points with the ground halo; one tile per block at worst."""
    xs = [(t.tile.footprint[0] + t.tile.footprint[2]) / 2 for t in tasks]
    ys = [(t.tile.footprint[1] + t.tile.footprint[3]) / 2 for t in tasks]
    side = float(np.median([max(t.tile.footprint[2] - t.tile.footprint[0],
                                t.tile.footprint[3] - t.tile.footprint[1]) for t in tasks]))
    x0, y0, x1, y1 = survey.bounds
    nx, ny = max(1, math.ceil((x1 - x0) / side - 1e-9)), max(1, math.ceil((y1 - y0) / side - 1e-9))
    want = min(max(1, parallel), len(tasks))
    halo_m = gpad * survey.cell_size
    by_count: dict[int, list[tuple[int, int]]] = {}
    for mx in range(1, nx + 1):
        for my in range(1, ny + 1):
            by_count.setdefault(mx * my, []).append((mx, my))
    for count in sorted(by_count):
        best = None  # of this many blocks: the split reading the fewest points (cut along the long side)
        for mx, my in by_count[count]:
            bx, by = math.ceil(nx / mx) * side, math.ceil(ny / my) * side
            groups: dict[tuple[int, int], list[TileTask]] = {}
            for t, cx, cy in zip(tasks, xs, ys, strict=True):
                groups.setdefault((int((cx - x0) // bx), int((cy - y0) // by)), []).append(t)
            if len(groups) < want and (mx, my) != (nx, ny):
                continue
            sizes = _block_points(list(groups.values()), index, halo_m)
            if max(sizes) <= block_points or (mx, my) == (nx, ny):
                if best is None or sum(sizes) < best[0]:
                    best = (sum(sizes), [groups[k] for k in sorted(groups)])
        if best is not None:
            return best[1]
    return [[t] for t in tasks]

