"""Leave-one-site-out figures of the ground filter (issue 17): tuning never sees the site it is scored on.

The filter's defaults were picked on the seven ISPRS samples, so scoring them on those samples is an
**in-sample** figure. This script repeats that tuning with one site left out, for every site:

1. every candidate configuration (the centre and a one-at-a-time step of each tuned parameter up and
   down, :data:`STEPS`; the way the defaults were chosen, docs/ground.md) is run on every file, and each
   file scored as ``aerialmap evaluate-ground`` does (class 2 versus every other class: type I, type II,
   total error, Cohen's kappa; :func:`aerialmap.features.ground.filter_scores`);
2. the *tuning sites* are the seven ISPRS samples (one site each) and the six adjacent LiDAR HD tiles
   (one site: they are one survey). For each tuning site left out, the candidate with the lowest mean
   total error over the other tuning sites (each site weighing the same; a site's figure is the mean of
   its files) is chosen and scored on the left-out site;
3. the other labelled files (corse, the lidR, myria3d and PDAL samples) are never tuned on: they are
   scored with the candidate chosen on all the tuning sites.

The headline is the mean over the ISPRS sites of the left-out scores, and the mean of the LiDAR HD tiles'
left-out scores; the in-sample figures (the defaults on all sites) stand beside them. Caveat: the grid is
centred on defaults that were themselves chosen on all seven samples, so even the left-out figure has
seen the left-out sample once, through the grid's centre; the fully out-of-sample figure is the one on
the eight ISPRS samples not shared here (issue 17: 4.34 %, kappa 0.848 with the defaults before it).

``corse`` is also scored with its water (class 9, 15 % of its points, a level surface at the foot of the
slope) left out of the scoring, beside the plain class 2 versus the rest.

Usage: ``python scripts/loso_ground.py [--data ../shared/data/lidar] [--grid full|defaults]
[--out out/loso_ground.json] [--cache out/loso_cache.json] [--set key=value ...]`` (``--set`` changes
the centre of the grid, e.g. to try new defaults under the same protocol; ``--grid defaults`` scores the
centre alone, no tuning).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from aerialmap.features.ground import GroundConfig, filter_scores, ground_model
from aerialmap.io.pointcloud import read_points

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data" / "lidar"
ISPRS = [f"samp{s}1" for s in range(1, 8)]
# the tuned parameters and the steps tried around the centre of the grid, down and up (docs/ground.md's
# sensitivity list; around the defaults: slope 0.13 / 0.17, threshold 0.27 / 0.33 m, ...). The steps are
# offsets from the centre, so a grid re-centred with --set keeps the same steps around its new centre.
STEPS = {
    "slope": (-0.02, 0.02),
    "elevation_threshold_m": (-0.03, 0.03),
    "elevation_scaler": (-0.1, 0.1),
    "opening_offset_m": (-0.02, 0.05),
    "cell_size_m": (-0.1, 0.1),
    "max_window_m": (-2.0, 2.0),
    "refine_passes": (-2, 2),
    "below_factor": (-0.5, 1.0),
    "noise_band_k": (-0.5, 0.5),
    "noise_band_min_m": (-0.03, 0.02),
    "noise_window_m": (-8.0, 12.0),
    "final_passes": (-1, 1),
}
KEYS = ("type1_percent", "type2_percent", "total_error_percent", "kappa")


def datasets(root: Path) -> list[tuple[str, str, Path]]:
    """``(site, file name, path)`` of every labelled file present under ``root``."""
    out = [(s, s, root / "isprs" / f"{s}.las") for s in ISPRS]
    out += [("lidarhd", p.name.split("_LA93")[0].replace("test_data_", "ign_"), p)
            for p in sorted((root / "ign_tiles").glob("*.laz"))]
    out += [("corse", "corse", root / "ign_water" / "corse.laz")]
    out += [(p.stem.split(".")[0], p.stem.split(".")[0], p) for p in sorted((root / "other").glob("*.la[sz]"))]
    return [(s, n, p) for s, n, p in out if p.is_file()]


def candidates(centre: dict, mode: str) -> list[dict]:
    """The centre configuration and one-at-a-time steps of each parameter of :data:`STEPS` around it."""
    out = [dict(centre)]
    if mode == "defaults":
        return out
    default = GroundConfig().model_dump()
    for key, steps in STEPS.items():
        c = centre.get(key, default[key])
        for d in steps:
            v = c + d if isinstance(c, int) else round(c + d, 6)
            if v == c:
                continue
            try:  # a step outside a parameter's range (e.g. 0 final passes) is no candidate
                GroundConfig(**{**centre, key: v})
            except ValueError:
                continue
            out.append({**centre, key: v})
    return out


def score_all(files, configs, log=print, cache: Path | None = None) -> list[dict[str, dict]]:
    """Per candidate: file name -> scores (and ``corse_no_water`` for corse). With ``cache`` (a JSON file),
    candidates already scored there on the same files are not run again (the cache names the code's
    commit: clear it when the filter changes)."""
    clouds = {}
    for _, name, path in files:
        c = read_points(path, warn_missing_crs=False)
        clouds[name] = (c.x, c.y, c.z, c.classification)
    stored = json.loads(cache.read_text()) if cache is not None and cache.is_file() else {}
    table = []
    for i, cfg in enumerate(configs):
        key = json.dumps(GroundConfig(**cfg).model_dump(), sort_keys=True)
        if key in stored and all(n in stored[key] for _, n, _ in files):
            table.append(stored[key])
            log(f"candidate {i + 1}/{len(configs)} {_diff(cfg)}: from the cache")
            continue
        t0 = time.process_time()
        config = GroundConfig(**cfg)
        row = {}
        for _, name, _ in files:
            x, y, z, cls = clouds[name]
            ground = ground_model(x, y, z, config).ground
            row[name] = filter_scores(cls == 2, ground)
            if name == "corse":
                dry = cls != 9
                row["corse_no_water"] = filter_scores(cls[dry] == 2, ground[dry])
        table.append(row)
        log(f"candidate {i + 1}/{len(configs)} {_diff(cfg)}: {time.process_time() - t0:.1f} CPU s")
        if cache is not None:
            stored[key] = row
            cache.parent.mkdir(parents=True, exist_ok=True)
            cache.write_text(json.dumps(stored))
    return table


def _diff(cfg: dict) -> str:
    d = GroundConfig().model_dump()
    changed = {k: v for k, v in cfg.items() if d.get(k) != v}
    return json.dumps(changed) if changed else "defaults"


def site_figure(row: dict, files, site: str) -> float:
    return float(np.mean([row[n]["total_error_percent"] for s, n, _ in files if s == site]))


def mean_scores(rows: list[dict]) -> dict:
    out = {}
    for k in KEYS:
        vals = [r[k] for r in rows if r.get(k) is not None]
        out[k] = round(float(np.mean(vals)), 4 if k == "kappa" else 3) if vals else None
    return out


def leave_one_site_out(files, configs, table) -> dict:
    tuning = ISPRS + ["lidarhd"]
    tuning = [s for s in tuning if any(s == f[0] for f in files)]
    per_site = {}
    for held in tuning:
        train = [s for s in tuning if s != held]
        objective = [np.mean([site_figure(row, files, s) for s in train]) for row in table]
        best = int(np.argmin(objective))
        per_site[held] = {"chosen": _diff(configs[best]), "files": {
            n: table[best][n] for s, n, _ in files if s == held}}
    objective = [np.mean([site_figure(row, files, s) for s in tuning]) for row in table]
    best_all = int(np.argmin(objective))
    untuned = {}
    for s, n, _ in files:
        if s not in tuning:
            untuned[n] = table[best_all][n]
            if n == "corse":
                untuned["corse_no_water"] = table[best_all]["corse_no_water"]
    isprs_rows = [r for s in ISPRS if s in per_site for r in per_site[s]["files"].values()]
    hd_rows = list(per_site.get("lidarhd", {}).get("files", {}).values())
    in_sample = table[0]
    return {
        "protocol": "leave one site out: candidate chosen on the mean total error of the other tuning sites "
                    "(7 ISPRS samples + the LiDAR HD tiles as one site), scored on the left-out site; other "
                    "files scored with the candidate chosen on all tuning sites",
        "candidates": [_diff(c) for c in configs],
        "chosen_on_all": _diff(configs[best_all]),
        "sites": per_site,
        "untuned": untuned,
        "isprs_mean": mean_scores(isprs_rows),
        "lidarhd_mean": mean_scores(hd_rows),
        "in_sample": {"config": _diff(configs[0]), "files": in_sample,
                      "isprs_mean": mean_scores([in_sample[s] for s in ISPRS if s in in_sample]),
                      "lidarhd_mean": mean_scores([in_sample[n] for s, n, _ in files if s == "lidarhd"])},
    }


def _fmt(v, k):
    if v is None:
        return "–"
    return f"{v:.3f}" if k == "kappa" else f"{v:.2f}"


def report_table(result: dict) -> str:
    lines = ["| site / file | chosen (left out) | type I % | type II % | total % | kappa | in sample total % |"
             " in sample kappa |", "|---|---|---:|---:|---:|---:|---:|---:|"]
    ins = result["in_sample"]["files"]
    for entry in result["sites"].values():
        for name, s in entry["files"].items():
            lines.append(f"| {name} | {entry['chosen']} | " + " | ".join(_fmt(s[k], k) for k in KEYS)
                         + f" | {_fmt(ins[name]['total_error_percent'], 't')} | {_fmt(ins[name]['kappa'], 'kappa')} |")
    for title, key in (("**ISPRS mean (7 sites)**", "isprs_mean"), ("**LiDAR HD mean (6 tiles)**", "lidarhd_mean")):
        m, mi = result[key], result["in_sample"][key]
        lines.append(f"| {title} | | " + " | ".join(f"**{_fmt(m[k], k)}**" for k in KEYS)
                     + f" | {_fmt(mi['total_error_percent'], 't')} | {_fmt(mi['kappa'], 'kappa')} |")
    for name, s in result["untuned"].items():
        lines.append(f"| {name} (never tuned on) | {result['chosen_on_all']} | "
                     + " | ".join(_fmt(s[k], k) for k in KEYS)
                     + f" | {_fmt(ins[name]['total_error_percent'], 't')} | {_fmt(ins[name]['kappa'], 'kappa')} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", type=Path, default=DATA, help="folder with isprs/, ign_tiles/, ign_water/, other/")
    ap.add_argument("--grid", choices=("full", "defaults"), default="full")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="change the centre of the grid (GroundConfig keys)")
    ap.add_argument("--out", type=Path, help="write the result as JSON here")
    ap.add_argument("--cache", type=Path, help="JSON file of candidate scores kept between runs (clear it "
                    "when the filter's code changes)")
    args = ap.parse_args(argv)
    files = datasets(args.data)
    if not any(s in ISPRS for s, _, _ in files):
        print(f"error: no ISPRS samples under {args.data}/isprs; give --data", file=sys.stderr)
        return 2
    centre = {}
    for kv in args.set:
        key, _, value = kv.partition("=")
        default = GroundConfig().model_dump()
        if key not in default:
            print(f"error: unknown ground option {key!r}", file=sys.stderr)
            return 2
        centre[key] = type(default[key])(value) if not isinstance(default[key], bool) else value == "true"
    configs = candidates(centre, args.grid)
    table = score_all(files, configs, log=lambda m: print(m, file=sys.stderr, flush=True), cache=args.cache)
    result = leave_one_site_out(files, configs, table)
    print(report_table(result))
    m, mi = result["isprs_mean"], result["in_sample"]["isprs_mean"]
    print(f"\nISPRS leave-one-site-out: total error {m['total_error_percent']:.3f} %, kappa {m['kappa']:.4f} "
          f"(in sample {mi['total_error_percent']:.3f} %, {mi['kappa']:.4f}); LiDAR HD left out: "
          f"{result['lidarhd_mean']['total_error_percent']:.3f} %")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
