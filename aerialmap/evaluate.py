"""Accuracy of the aerial classifier on labelled data, with a spatially blocked train/test split.

The map is cut into square blocks of ``block_m`` metres on the global lattice; whole blocks are picked for
training until they hold about ``train_fraction`` of the labelled cells; the model is trained on them and
tested on every other labelled cell. Training cells are never test cells. Blocks are drawn per class (rarest
first) until each class has about ``train_fraction`` of its own cells, then at random up to the overall
fraction, so every class present gets training cells.
"""

from __future__ import annotations

import logging
import math
import time
import warnings
from pathlib import Path

import numpy as np
from pydantic import Field

from .classify.context import train_cell_model
from .classify.metrics import metrics_dict
from .config import StrictModel
from .errors import InputError, LabelError
from .io.pointcloud import read_points
from .pipeline import PipelineConfig, Progress, features_for, require_two_classes, truth_labels
from .util import write_json_atomic

log = logging.getLogger(__name__)


class SplitConfig(StrictModel):
    train_fraction: float = Field(default=0.1, gt=0, lt=1)
    block_m: float = Field(default=5.0, gt=0)
    seed: int = 0


def block_split(labels: np.ndarray, valid: np.ndarray, cell_size: float, grid_col0: int, grid_row0: int,
                n_classes: int, split: SplitConfig) -> np.ndarray:
    """Boolean (rows, cols) mask of training cells chosen by whole blocks.

    Blocks are on the global lattice (block index = floor(cell lattice index * cell / block)), so the split
    of a survey does not depend on how it was tiled.
    """
    rows, cols = labels.shape
    cells_per_block = split.block_m / cell_size
    gr = grid_row0 - np.arange(rows)
    gc = grid_col0 + np.arange(cols)
    br = np.floor(gr / cells_per_block).astype(np.int64)
    bc = np.floor(gc / cells_per_block).astype(np.int64)
    br -= br.min()
    bc -= bc.min()
    block = br[:, None] * (bc.max() + 1) + bc[None, :]
    usable = (labels >= 0) & valid
    n_blocks = int(block.max()) + 1
    per = np.zeros((n_blocks, n_classes), dtype=np.int64)
    np.add.at(per, (block[usable], labels[usable].astype(np.int64)), 1)
    total = int(per.sum())
    if total == 0:
        raise LabelError("no labelled cells with enough data to train on; check the truth classes")
    rng = np.random.default_rng(split.seed)
    order = rng.permutation(n_blocks)
    chosen = np.zeros(n_blocks, dtype=bool)
    class_tot = per.sum(axis=0)
    target = split.train_fraction * total
    # stratified by class, rarest first: random blocks holding the class until it has about
    # ``train_fraction`` of its own cells (at least one block), so rare classes are represented too
    for k in np.argsort(class_tot):
        if class_tot[k] == 0:
            continue
        need = max(1.0, split.train_fraction * class_tot[k])
        for b in order[per[order, k] > 0]:
            have = per[chosen, k].sum()
            if have >= need or (have > 0 and per[chosen].sum() >= target):
                break
            if not chosen[b]:
                chosen[b] = True
    for b in order:
        if per[chosen].sum() >= target:
            break
        if per[b].sum() > 0:
            chosen[b] = True
    return chosen[block] & usable


def evaluate_cloud(cloud, config: PipelineConfig, split: SplitConfig, *, truth: str = "asprs", labels_path=None,
                   progress: Progress | None = None) -> tuple[dict, dict]:
    """Train on blocks of one cloud and test on the rest: ``(metrics, arrays for previews)``."""
    classes = config.class_list()
    k = len(classes.names)
    t0 = time.perf_counter()
    cube = features_for(cloud, config.features)
    labels = truth_labels(cloud, cube.grid, classes, truth=truth, labels_path=labels_path)
    t_feat = time.perf_counter() - t0
    train = block_split(labels, cube.valid, cube.grid.cell_size, cube.grid.col0, cube.grid.row0, k, split)
    present = [i for i in range(k) if ((labels == i) & cube.valid).any()]
    names_present = [classes.names[i] for i in present]
    if len(present) < 2:
        share = float(cube.valid.mean())
        if share < 0.5:
            fix = (f"only {100 * share:.0f} % of the cells have features ({_sparse(cloud, cube, config)}): try a "
                   f"larger --cell, or features.pca_radius_m in a --config file")
        else:
            fix = (f"check that the file's ASPRS codes match the class list '{classes.name}', or give labels "
                   f"with --labels")
        require_two_classes(names_present, fix)
    # train only on classes present in this file; map them back to the full list afterwards
    remap = np.full(k, -1, dtype=np.int16)
    remap[present] = np.arange(len(present))
    train_labels = np.where(train, remap[np.clip(labels, 0, k - 1)], -1).astype(np.int16)
    train_labels[labels < 0] = -1
    t1 = time.perf_counter()
    model = train_cell_model([cube], [train_labels], names_present,
                             class_colors=[classes.colors[i] for i in present], config=config.model,
                             feature_config=config.features, progress=progress)
    t_train = time.perf_counter() - t1
    t2 = time.perf_counter()
    chain = model.predict_cube(cube, all_iterations=True)
    t_cls = time.perf_counter() - t2
    test = (labels >= 0) & ~train
    truth_t = labels[test]
    back = np.array(present, dtype=np.int16)

    def to_full(c):
        return np.where(c >= 0, back[np.clip(c, 0, None)], -1)

    final = to_full(chain[-1][0])
    first = to_full(chain[0][0])
    m = metrics_dict(truth_t, final[test], classes.names)
    m["without_context"] = metrics_dict(truth_t, first[test], classes.names)
    if m["unclassified_percent"] > 25:
        warnings.warn(f"{m['unclassified_percent']:.0f} % of the test cells are unclassified: too few points per "
                      f"cell or per PCA ball ({_sparse(cloud, cube, config)}); try a larger --cell, or "
                      f"features.pca_radius_m in a --config file", stacklevel=2)
    m["train_cells"] = int(train.sum())
    m["test_cells"] = int(test.sum())
    m["points"] = len(cloud)
    m["cells"] = cube.grid.size
    m["features"] = list(model.feature_names)
    m["context_iterations"] = model.context_iterations
    m["preset"] = config.model.preset
    m["seconds"] = {"features": round(t_feat, 2), "train": round(t_train, 2), "classify": round(t_cls, 2)}
    arrays = {"pred": final, "truth": labels, "train": train, "grid": cube.grid, "names": classes.names,
              "colors": classes.colors}
    return m, arrays


def _sparse(cloud, cube, config: PipelineConfig) -> str:
    """Density, cell size and PCA radius of a file, for the advice on sparse surveys."""
    density = len(cloud) / (cube.grid.size * cube.grid.cell_size ** 2)
    return (f"{density:.1f} points/m² over the file's extent, {cube.grid.cell_size:g} m cells, "
            f"{config.features.pca_radius_m:g} m PCA radius")


def evaluate_tool(las_paths: list, out_dir, *, config: PipelineConfig | None = None, split: SplitConfig | None = None,
                  truth: str = "asprs", labels_path=None, crs=None, previews: bool = True,
                  progress: Progress | None = None) -> dict:
    """Evaluate on each file; writes ``metrics.json`` (one file) or one per file plus ``summary.json``."""
    from .io.preview import class_preview, confusion_preview

    config = config or PipelineConfig()
    split = split or SplitConfig()
    if not las_paths:
        raise InputError("no input files given")
    out = Path(out_dir)  # created with the first file's results, so a failure leaves no empty folder
    results = {}
    for path in las_paths:
        name = Path(path).stem
        if progress:
            progress(f"evaluating {Path(path).name}")
        cloud = read_points(path, crs=crs)
        m, arr = evaluate_cloud(cloud, config, split, truth=truth, labels_path=labels_path, progress=progress)
        m["file"] = str(path)
        sub = out if len(las_paths) == 1 else out / name
        sub.mkdir(parents=True, exist_ok=True)
        write_json_atomic(sub / "metrics.json", m)
        if previews:
            confusion_preview(sub / "confusion.png", np.array(m["confusion_percent"], dtype=float), m["classes"],
                              title=f"{name}: confusion (%), mean class acc {m['mean_class_accuracy']:.1f}")
            shown = np.where(arr["truth"] >= 0, arr["pred"], -1)
            class_preview(sub / "classes_vs_truth.png", shown, arr["names"], arr["colors"],
                          title="predicted (labelled cells)", truth=arr["truth"])
        results[str(path)] = m
    if len(las_paths) == 1:
        return next(iter(results.values()))
    summary = summarise(results)
    write_json_atomic(out / "summary.json", summary)
    return summary


def summarise(results: dict) -> dict:
    """Mean figures over files (classes absent from a file are averaged over the files that have them)."""
    def block(key: str | None):
        ms = [r if key is None else r[key] for r in results.values()]
        per: dict[str, list[float]] = {}
        for r in ms:
            for c, v in r["per_class_accuracy"].items():
                per.setdefault(c, []).append(v)
        mean = lambda vs: round(float(np.mean(vs)), 3) if vs else math.nan  # noqa: E731
        out = {"per_class_accuracy": {c: mean(v) for c, v in per.items()},
               "overall_accuracy": mean([r["overall_accuracy"] for r in ms]),
               "mean_class_accuracy": mean([r["mean_class_accuracy"] for r in ms]),
               "kappa": mean([r["kappa"] for r in ms])}
        for key in ("per_class_precision", "per_class_iou"):
            vals: dict[str, list[float]] = {}
            for r in ms:
                for c, v in r.get(key, {}).items():
                    vals.setdefault(c, []).append(v)
            if vals:
                out[key] = {c: mean(v) for c, v in vals.items()}
        if all("mean_iou" in r for r in ms):
            out["mean_iou"] = mean([r["mean_iou"] for r in ms])
        return out

    s = {"files": list(results), "per_file": {Path(f).stem: {"mean_class_accuracy": r["mean_class_accuracy"],
                                                             "overall_accuracy": r["overall_accuracy"],
                                                             "kappa": r["kappa"],
                                                             "per_class_accuracy": r["per_class_accuracy"],
                                                             "without_context": r["without_context"][
                                                                 "mean_class_accuracy"]}
                                              for f, r in results.items()}}
    s.update(block(None))
    s["without_context"] = block("without_context")
    s["classes"] = next(iter(results.values()))["classes"]
    return s
