"""CPU seconds of the ground filter, stage by stage, as ``aerialmap classify`` runs it.

Generates a synthetic survey (``aerialmap.synth.aerial``, ~18 pulses/m², terrain, buildings, trees), sorts
its points by 0.3 m cell as the pipeline does, then times ``ground_surface`` + ``height_above_ground``
(float32 heights) and their stages: CPU seconds of this process (the filter is serial; CPU time is
steadier than wall time on a shared machine), best of ``--repeat`` runs.

``--baseline DIR`` also loads ``aerialmap/features/ground.py`` and ``_ground_kernels.py`` from another
checkout (e.g. ``git worktree add /tmp/ground_base <commit>``), runs both alternately in this process,
checks that the DTM and the heights are equal bit for bit, and prints the ratios.

Usage: ``python scripts/bench_ground.py [--points 2000000] [--repeat 3] [--baseline DIR]``
"""

from __future__ import annotations

import argparse
import importlib.util
import shutil
import sys
import tempfile
import time
import types
from pathlib import Path

import numpy as np

import aerialmap.features.ground as current
from aerialmap.features.stack import FeatureConfig, cell_order, sort_points
from aerialmap.pipeline import grid_for
from aerialmap.synth.aerial import config_for_points, make_survey
from aerialmap.util import keep_freed_memory

# stage label <- functions (module attributes, or Class.method) timed under it, old and new names
STAGES = {
    "cell index": ("_flat_index",),
    "low outliers": ("_low_outliers",),
    "openings": ("_object_cells",),
    "refine passes (all)": ("_refine",),
    "  point tests + sums": ("near_surface_sums",),
    "  harmonic fills": ("fill_gaps", "_FillCache.harmonic"),
    "  thin-plate fills": ("fill_gaps_biharmonic", "_FillCache.biharmonic"),
    "    thin-plate solves": ("thin_plate_blocks",),
    "resample to 0.3 m": ("_resample_to",),
}


def load_baseline(root: str) -> types.ModuleType:
    """``ground.py`` of another checkout with its own kernels, under private names, from a temporary copy
    (numba's cache files stay out of that checkout: they would name the private module)."""
    tmp = Path(tempfile.mkdtemp(prefix="bench_ground_"))
    for f in ("ground.py", "_ground_kernels.py"):
        shutil.copy(Path(root) / "aerialmap" / "features" / f, tmp / f)
    name = "aerialmap.features._ground_kernels_baseline"
    spec = importlib.util.spec_from_file_location(name, tmp / "_ground_kernels.py")
    kernels = importlib.util.module_from_spec(spec)
    sys.modules[name] = kernels
    spec.loader.exec_module(kernels)
    mod = types.ModuleType("aerialmap.features._ground_baseline")
    mod.__package__ = "aerialmap.features"
    sys.modules[mod.__name__] = mod
    src = (tmp / "ground.py").read_text().replace("from ._ground_kernels import",
                                                  "from ._ground_kernels_baseline import")
    exec(compile(src, str(tmp / "ground.py"), "exec"), mod.__dict__)
    return mod


def instrument(mod: types.ModuleType, seconds: dict) -> None:
    """Wrap the module's stage functions so that each call adds its CPU seconds to ``seconds``."""
    for label, names in STAGES.items():
        for name in names:
            owner, _, attr = name.rpartition(".")
            holder = getattr(mod, owner, None) if owner else mod
            fn = getattr(holder, attr, None) if holder is not None else None
            if fn is None:
                continue

            def timed(*a, _fn=fn, _label=label, **k):
                t0 = time.process_time()
                try:
                    return _fn(*a, **k)
                finally:
                    seconds[_label] = seconds.get(_label, 0.0) + time.process_time() - t0

            setattr(holder, attr, timed)


def run(mod, x, y, z, grid, config, seconds: dict) -> tuple[np.ndarray, np.ndarray]:
    seconds.clear()
    t0 = time.process_time()
    dtm = mod.ground_surface(x, y, z, grid, config)
    t1 = time.process_time()
    hag = mod.height_above_ground(x, y, z, dtm, grid, dtype=np.float32)
    seconds["ground_surface"] = t1 - t0
    seconds["height_above_ground"] = time.process_time() - t1
    seconds["total"] = time.process_time() - t0
    return dtm, hag


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=2_000_000)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--baseline", help="checkout of aerialmap to compare with (same process)")
    args = ap.parse_args()
    keep_freed_memory()  # as the CLI: freed memory is reused, not faulted in again
    cloud = make_survey(config_for_points(args.points, seed=1)).cloud
    fc = FeatureConfig()
    grid = grid_for(cloud, fc.cell_size)
    part, order, start = cell_order(cloud, grid)
    sp = sort_points(part, grid, fc, ("height",), None, release=True, order=(order, start))
    x, y, z = sp.x, sp.y, sp.z
    print(f"{x.size:,} points, grid {grid.rows} x {grid.cols} cells of {grid.cell_size} m")
    mods = {"current": current}
    if args.baseline:
        mods = {"baseline": load_baseline(args.baseline), **mods}
    seconds = {tag: {} for tag in mods}
    for tag, mod in mods.items():
        instrument(mod, seconds[tag])
        mod.ground_surface(x[:20_000], y[:20_000], z[:20_000], grid, fc.ground)  # compile outside the timing
    best: dict[str, dict[str, float]] = {tag: {} for tag in mods}
    for _ in range(args.repeat):
        results = {}
        for tag, mod in mods.items():
            results[tag] = run(mod, x, y, z, grid, fc.ground, seconds[tag])
            for k, v in seconds[tag].items():
                best[tag][k] = min(best[tag].get(k, np.inf), v)
        if args.baseline:
            (d0, h0), (d1, h1) = results["baseline"], results["current"]
            if not (np.array_equal(d0, d1) and np.array_equal(h0, h1)):
                raise SystemExit("the DTM or the heights differ from the baseline")
    names = ["total", "ground_surface", *STAGES, "height_above_ground"]
    print(f"{'CPU s (best of ' + str(args.repeat) + ')':28}" + "".join(f"{t:>10}" for t in mods)
          + ("     ratio" if args.baseline else "     share"))
    for k in names:
        row = "".join(f"{best[t].get(k, 0.0):10.3f}" for t in mods)
        if args.baseline:
            b, c = best["baseline"].get(k), best["current"].get(k)
            extra = f"{b / c:9.2f}x" if b and c else ""
        else:
            extra = f"{100 * best['current'].get(k, 0.0) / best['current']['total']:9.1f}%"
        print(f"{k:28}{row} {extra}")
    if args.baseline:
        print("DTM and heights equal to the baseline bit for bit")


if __name__ == "__main__":
    main()
