"""How much of each true class the geometry layer alone blocks for a vehicle, on real classified tiles.

Usage: python scripts/measure_geometry_safety.py [--tiles DIR] [--vehicle ugv]

Every tile is read alone; its class raster comes from the points' own ASPRS classes
(:func:`aerialmap.pipeline.classes_from_file_grid`, as ``aerialmap classify --classes-from-file``) and is
the truth; the geometry layer is computed from the same points and DTM, and
:func:`aerialmap.cost.geometry_impassable` says which cells the vehicle cannot enter, before and after the
inflation by its radius. No model is involved, so no train/test split. The figures of docs/safety.md.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
TILES = ROOT.parent / "shared" / "data" / "lidar" / "ign_tiles"


def main() -> None:
    from aerialmap.classes import load_class_list
    from aerialmap.cost import geometry_impassable, inflate_impassable, load_vehicle
    from aerialmap.io.pointcloud import read_points
    from aerialmap.pipeline import classes_from_file_grid

    ap = argparse.ArgumentParser()
    ap.add_argument("--tiles", default=str(TILES))
    ap.add_argument("--vehicle", default="ugv")
    a = ap.parse_args()
    cl = load_class_list("asprs")
    veh = load_vehicle(a.vehicle)
    paths = sorted(Path(a.tiles).glob("*.la[sz]"))
    if not paths:
        raise SystemExit(f"no LAS/LAZ tile in {a.tiles}")
    reasons = ("obstacle", "roof", "step", "slope")
    tot = {n: np.zeros(3 + len(reasons)) for n in cl.names}
    for p in paths:
        res = classes_from_file_grid(read_points(p), cl, 0.3, geometry=True)
        why = geometry_impassable(res.geometry, veh, reasons=True)
        blocked = np.logical_or.reduce([why[r] for r in reasons])
        inflated = np.isinf(inflate_impassable(np.where(blocked, np.inf, 1.0),
                                               radius_cells=veh.radius_m / res.grid.cell_size))
        from scipy import ndimage

        building = res.classes == cl.names.index("building")
        # building cells more than 1 m inside the building: where a route would have driven 1 m into it
        interior = ndimage.distance_transform_edt(building) * res.grid.cell_size > 1.0
        # ... of which a vehicle can reach from the open ground (8-connected passable cells of the geometry-only
        # map, after inflation, joined to cells that are not building)
        comp, _n = ndimage.label(~inflated, structure=np.ones((3, 3), dtype=bool))
        open_labels = np.unique(comp[(~building) & (comp > 0)])
        reachable = np.isin(comp, open_labels) & (comp > 0)
        masks = [(n, res.classes == i) for i, n in enumerate(cl.names)] + [
            ("building >1 m in", interior), ("  reachable", interior & reachable)]
        for n, s in masks:
            v = tot.setdefault(n, np.zeros(3 + len(reasons)))
            v += [s.sum(), (blocked & s).sum(), (inflated & s).sum(), *((why[r] & s).sum() for r in reasons)]
        print(f"{p.name}: {res.grid.size} cells")
    print(f"{'true class':15s} {'cells':>8s} {'blocked %':>10s} {'inflated %':>11s} "
          + " ".join(f"{r + ' %':>10s}" for r in reasons))
    out = {}
    for n, v in tot.items():
        if v[0] == 0 or n == "  reachable":
            continue
        pct = 100 * v[1:] / v[0]
        out[n] = {"cells": int(v[0]), "blocked_percent": round(pct[0], 2), "inflated_percent": round(pct[1], 2),
                  **{f"{r}_percent": round(x, 2) for r, x in zip(reasons, pct[2:])}}
        print(f"{n:15s} {int(v[0]):8d} {pct[0]:10.1f} {pct[1]:11.1f} " + " ".join(f"{x:10.2f}" for x in pct[2:]))
    reach = tot["  reachable"][0] / tot["building >1 m in"][0]
    print(f"building cells more than 1 m inside a building that a vehicle reaches from open ground through cells "
          f"the geometry leaves passable (after inflation): {100 * reach:.1f} %")
    print(json.dumps({"vehicle": veh.name, "tiles": len(paths), "classes": out,
                      "interior_reachable_percent": round(100 * reach, 2)}))


if __name__ == "__main__":
    main()
