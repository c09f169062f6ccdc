"""Tool functions of the rover image path: evaluate a feature set and classifier on labelled images, and
classify new images into class and cost grids (with a planned route over the window grid).

These are the jobs behind ``aerialmap rover evaluate`` and ``aerialmap rover classify``; the CLI only parses
arguments. Window truth is the majority label of a window's labelled pixels when at least half of its pixels
are labelled (:func:`aerialmap.rover.windows.window_labels`).
"""

from __future__ import annotations

import logging
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..classify.metrics import metrics_dict
from ..errors import ConfigError, InputError, LabelError, NoPathFound, OutputExistsError
from ..io.preview import confusion_preview, cost_preview
from .features import FeatureConfig, window_features
from .labels import LabelSet, check_image, load_label_set, pair_images_masks, read_image, read_mask
from .model import RoverModel, load_model, make_classifier, save_model, write_json_finite
from .plots import overlay_preview, roc_curves, roc_preview
from .windows import window_grid, window_labels, window_shape

log = logging.getLogger(__name__)

EXCLUDED = -2  # windows of classes left out of an evaluation (never used, not even as unlabelled rows)
# the rover profile, also known by name (``--vehicle rover``)
DEFAULT_VEHICLE = Path(__file__).resolve().parents[1] / "configs" / "vehicles" / "rover.yaml"


@dataclass
class WindowData:
    """Window features and truth of a set of labelled images."""

    X: np.ndarray  # (n, d)
    y: np.ndarray  # (n,) class index of the label set, -1 without truth
    image: np.ndarray  # (n,) index of the image each window comes from
    names: list[str]  # image file names


@dataclass(frozen=True)
class Target:
    """The classes an evaluation predicts and how label-set classes map onto them."""

    names: list[str]
    colors: list[str]
    navigable: list[bool]
    lut: np.ndarray  # label-set class index -> target index, EXCLUDED for left-out classes
    kind: str


def make_target(labels: LabelSet, *, target: str = "classes", classes: list[str] | None = None) -> Target:
    """Target classes: the label set's classes (optionally a subset) or ``navigable`` / ``not_navigable``."""
    k = len(labels.classes)
    keep = list(range(k)) if not classes else [labels.index(c) for c in classes]
    if target == "navigable":
        lut = np.full(k, EXCLUDED, dtype=np.int64)
        for i in keep:
            lut[i] = 0 if labels.classes[i].navigable else 1
        return Target(["navigable", "not_navigable"], ["#7fbf5f", "#b0302a"], [True, False], lut, target)
    if target != "classes":
        raise ConfigError(f"unknown target '{target}'; use 'classes' or 'navigable'")
    lut = np.full(k, EXCLUDED, dtype=np.int64)
    lut[keep] = np.arange(len(keep))
    return Target(
        [labels.classes[i].name for i in keep],
        [labels.classes[i].color for i in keep],
        [labels.classes[i].navigable for i in keep],
        lut,
        target,
    )


def map_truth(y: np.ndarray, target: Target) -> np.ndarray:
    """Label-set window truth -> target indices (``-1`` stays unlabelled, left-out classes become
    ``EXCLUDED``)."""
    y = np.asarray(y, dtype=np.int64)
    return np.where(y >= 0, target.lut[np.clip(y, 0, None)], y)


def load_windows(pairs: list[tuple[Path, Path]], labels: LabelSet, features: FeatureConfig) -> WindowData:
    """Read image/mask pairs and compute every window's features and truth.

    Raises
    ------
    InputError
        An image cannot be read, a mask does not match its image's size or holds an unknown label.
    """
    Xs, ys, ids, names = [], [], [], []
    ignore = 255 if labels.ignore is None else labels.ignore
    for i, (im_path, mask_path) in enumerate(pairs):
        img = read_image(im_path)
        mask = read_mask(mask_path, labels, shape=img.shape)
        Xs.append(_features_of(img, features, im_path))
        ys.append(window_labels(mask, window=features.window, n_classes=len(labels.classes), ignore=ignore))
        ids.append(np.full(len(ys[-1]), i, dtype=np.int64))
        names.append(Path(im_path).name)
    if not Xs:
        raise LabelError("no labelled images given; give folders of images and masks of the same names")
    return WindowData(np.concatenate(Xs), np.concatenate(ys), np.concatenate(ids), names)


def _features_of(img: np.ndarray, features: FeatureConfig, path) -> np.ndarray:
    try:
        return window_features(img, features)
    except InputError as err:  # e.g. an image smaller than one window: name the image
        raise InputError(f"{Path(path).name}: {err}") from None


def fit_classifier(
    X: np.ndarray,
    y: np.ndarray,
    *,
    classifier: str,
    classes: list[str],
    seed: int = 0,
    groups: np.ndarray | None = None,
):
    """Fit a classifier on target-index labels (``-1`` rows are unlabelled: only k-means uses them).

    ``groups`` (the image of each window) makes the SVM's cross-validation folds image-wise.
    """
    keep = y != EXCLUDED
    if groups is not None:
        groups = np.asarray(groups)[keep]
    Xf, yf = X[keep], y[keep]
    if classifier != "kmeans":
        lab = yf >= 0
        Xf, yf = Xf[lab], yf[lab]
        groups = None if groups is None else groups[lab]
    present = np.unique(yf[yf >= 0])
    if present.size < 2:
        raise LabelError(
            f"training windows hold {present.size} class(es); need labelled windows of at least two "
            f"classes (check the masks, --classes and --window)"
        )
    model = make_classifier(classifier, classes, seed=seed)
    if classifier == "svm" and groups is not None:
        return model.fit(Xf, yf, groups=groups)
    return model.fit(Xf, yf)


def evaluate_windows(model, X: np.ndarray, y: np.ndarray, target: Target) -> tuple[dict, np.ndarray]:
    """Metrics (keys of ``metrics.json``) of a fitted classifier on the windows with truth, and the
    posteriors of those windows."""
    keep = y >= 0
    proba = model.predict_proba(X[keep])
    pred = np.argmax(proba, axis=1)
    m = metrics_dict(y[keep], pred, target.names)
    curves = roc_curves(proba, y[keep], target.names)
    m["roc_auc"] = {k: round(float(v[2]), 4) for k, v in curves.items()}
    return m, proba


def _check_out(out: Path, overwrite: bool, names: list[str]) -> None:
    if out.exists() and not out.is_dir():
        raise OutputExistsError(f"--out {out} is a file, not a folder; give an output folder")
    existing = [n for n in names if (out / n).exists()]
    if existing and not overwrite:
        raise OutputExistsError(f"{out / existing[0]} exists; pass --overwrite or choose another --out")


def evaluate_pairs(
    train_pairs: list[tuple[Path, Path]],
    test_pairs: list[tuple[Path, Path]],
    *,
    labels: str | LabelSet = "ai4mars",
    features: FeatureConfig | None = None,
    classifier: str = "svm",
    target: str = "classes",
    classes: list[str] | None = None,
    seed: int = 0,
    out: str | Path | None = None,
    overwrite: bool = False,
) -> dict:
    """Train on the windows of ``train_pairs``, test on those of ``test_pairs``.

    Parameters
    ----------
    train_pairs, test_pairs : list of (image path, mask path)
    labels : str or LabelSet
        Label set name (``ai4mars``, ``marsdata``) or object.
    features : FeatureConfig
        Window size, feature sets and context (default: all sets, 32-pixel windows).
    classifier : {"kmeans", "mog", "svm", "mlp"}
    target : {"classes", "navigable"}
    classes : list of str, optional
        Evaluate only these classes of the label set (windows of the others are left out of training and
        test).
    out : path, optional
        Folder for ``metrics.json``, ``roc.png``, ``confusion.png`` and ``model.joblib`` (+ ``model.json``).

    Returns
    -------
    dict
        The metrics (also written to ``out/metrics.json``).
    """
    from .model import CLASSIFIERS

    if classifier not in CLASSIFIERS:
        raise ConfigError(f"unknown classifier '{classifier}'; use one of {', '.join(CLASSIFIERS)}")
    ls = load_label_set(labels) if isinstance(labels, str) else labels
    fc = features or FeatureConfig()
    tgt = make_target(ls, target=target, classes=classes)
    outp = Path(out) if out is not None else None
    if outp is not None:
        _check_out(outp, overwrite, ["metrics.json", "model.joblib"])
    train = load_windows(train_pairs, ls, fc)
    test = load_windows(test_pairs, ls, fc)
    ytr, yte = map_truth(train.y, tgt), map_truth(test.y, tgt)
    log.info(
        "rover evaluate: %d training windows (%d labelled), %d test windows with truth",
        len(ytr),
        int((ytr >= 0).sum()),
        int((yte >= 0).sum()),
    )
    if not (yte >= 0).any():
        raise LabelError(
            f"test masks hold no labelled window ({len(yte)} windows, none with at least half of its pixels "
            f"labelled{' in the chosen --classes' if classes else ''}); give test masks with labels (not all "
            f"{ls.ignore if ls.ignore is not None else 255}), or check --classes and --window"
        )
    model = fit_classifier(train.X, ytr, classifier=classifier, classes=tgt.names, seed=seed, groups=train.image)
    metrics, proba = evaluate_windows(model, test.X, yte, tgt)
    metrics.update(
        {
            "classifier": classifier,
            "features": fc.features,
            "window": fc.window,
            "context": fc.context,
            "label_set": ls.name,
            "target": tgt.kind,
            "train_images": len(train.names),
            "test_images": len(test.names),
            "train_windows": int((ytr >= 0).sum()),
            "unlabelled_train_windows": int((ytr == -1).sum()),
            "train_counts": {n: int((ytr == i).sum()) for i, n in enumerate(tgt.names)},
            "test_counts": {n: int((yte == i).sum()) for i, n in enumerate(tgt.names)},
        }
    )
    if outp is not None:
        outp.mkdir(parents=True, exist_ok=True)
        rm = RoverModel(
            classifier=model,
            classifier_name=classifier,
            class_names=tgt.names,
            colors=tgt.colors,
            navigable=tgt.navigable,
            features=fc,
            label_set=ls.name,
            target=tgt.kind,
            extra={"train": {"images": train.names, "windows": metrics["train_windows"]}},
        )
        save_model(outp / "model.joblib", rm)
        keep = yte >= 0
        title = f"{classifier} on {fc.features}{' + context' if fc.context else ''}"
        roc_preview(
            outp / "roc.png",
            roc_curves(proba, yte[keep], tgt.names),
            colors=tgt.colors,
            title=f"ROC, {title}",
        )
        confusion_preview(
            outp / "confusion.png",
            np.array(metrics["confusion_percent"], dtype=float),
            tgt.names,
            title=f"confusion (%), {title}",
        )
        write_json_finite(outp / "metrics.json", metrics)
    return metrics


def evaluate_tool(
    train_images: str | Path,
    train_masks: str | Path,
    test_images: str | Path,
    test_masks: str | Path,
    **options,
) -> dict:
    """:func:`evaluate_pairs` on folders of images and masks matched by file stem."""
    return evaluate_pairs(
        pair_images_masks(train_images, train_masks), pair_images_masks(test_images, test_masks), **options
    )


# ---------------------------------------------------------------------------------------------- classify
def classify_image(model: RoverModel, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Class grid ``(rows, cols)`` and posteriors ``(rows, cols, k)`` of an image's windows."""
    rows, cols = window_shape(np.shape(image), model.features.window)
    X = window_features(image, model.features)
    proba = model.classifier.predict_proba(X)
    return np.argmax(proba, axis=1).reshape(rows, cols), proba.reshape(rows, cols, -1)


def _nearest(ok: np.ndarray, row: int, col: int) -> tuple[int, int] | None:
    if not ok.any():
        return None
    rr, cc = np.nonzero(ok)
    d = (rr - row) ** 2 * 4 + (cc - col) ** 2  # prefer staying in the same row
    i = int(np.argmin(d))
    return int(rr[i]), int(cc[i])


def plan_on_grid(
    cost: np.ndarray,
    *,
    cell_size: float,
    planner: str = "wavefront",
    start: tuple[int, int] | None = None,
    goal: tuple[int, int] | None = None,
) -> dict:
    """Plan over a window cost grid with a planner of :mod:`aerialmap.plan`.

    The default start is the bottom-centre window (the rover), the default goal the top-centre window (ahead).
    The start moves to the nearest passable window; the goal moves to the nearest window reachable from the
    start (4-connected passable windows), so a goal walled off by obstacles gives the closest reachable route.

    Returns
    -------
    dict
        ``path`` (list of [row, col]), ``cost``, ``start``, ``goal``, ``requested_goal``, ``planner``; or
        ``error`` with the reason.
    """
    from scipy.ndimage import label

    try:
        from ..plan.registry import get_planner
    except ImportError:  # the planning package is optional for classification
        return {"planner": planner, "error": "aerialmap.plan is not installed; no route planned"}

    rows, cols = cost.shape
    s0 = start if start is not None else (rows - 1, cols // 2)
    g0 = goal if goal is not None else (0, cols // 2)
    passable = np.isfinite(cost)
    s = _nearest(passable, *s0)
    if s is None:
        return {"planner": planner, "error": "every window is impassable"}
    comp, _ = label(passable)  # 4-connected: reachable by every planner, also the 4-connected wavefront
    g = _nearest(comp == comp[s], *g0)
    route = {"planner": planner, "start": list(s), "goal": list(g), "requested_goal": [int(v) for v in g0]}
    try:
        path, total = get_planner(planner)(cost, s, g, cell_size=cell_size)
    except NoPathFound as err:
        return {**route, "error": str(err)}
    return {**route, "cost": float(total), "path": np.asarray(path).tolist()}


def has_colour(image: np.ndarray) -> bool:
    """Whether an image has colour: three (or four) channels that are not equal everywhere."""
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] < 3:
        return False
    return not (np.array_equal(img[..., 0], img[..., 1]) and np.array_equal(img[..., 0], img[..., 2]))


def _check_inputs(images: list, stems: list[str], window: int) -> None:
    """Refuse, before any output is written, duplicate file stems (their outputs would overwrite each other)
    and images that are missing, unreadable (header check) or smaller than one window."""
    first: dict[str, Path] = {}
    for p, stem in zip(images, stems, strict=True):
        if stem in first:
            raise InputError(
                f"{first[stem]} and {p} have the same file stem '{stem}', so their outputs would overwrite "
                f"each other; rename one, or classify them into different --out folders"
            )
        first[stem] = Path(p)
    for p in images:
        shape = check_image(p)
        if shape[0] < window or shape[1] < window:
            raise InputError(
                f"image {p} of {shape[0]}x{shape[1]} pixels is smaller than the model's {window}x{window} "
                f"window; give a larger image or a model trained with a smaller --window"
            )


def classify_tool(
    images: list[str | Path],
    *,
    model: str | Path,
    out: str | Path,
    vehicle: str | Path | None = None,
    gsd: float | None = None,
    planner: str | None = "wavefront",
    overwrite: bool = False,
) -> list[dict]:
    """Classify rover images window by window; write class and cost grids, previews and a summary.

    For each image ``<stem>``: ``<stem>_classes.tif`` (uint8 class grid, no CRS; cell = one window),
    ``<stem>_cost.tif`` (cost per metre from the vehicle profile), ``<stem>_preview.png`` (image with
    classes and the planned path) and ``<stem>_cost.png``. ``summary.json`` lists class fractions and routes.

    Parameters
    ----------
    images : list of paths
    model : path
        ``model.joblib`` written by :func:`evaluate_pairs`.
    out : path
        Output folder.
    vehicle : str or path, optional
        Vehicle profile name or YAML (default: ``rover``, ``configs/vehicles/rover.yaml``).
    gsd : float, optional
        Ground sampling distance (m / pixel); cell sizes are then in metres.
    planner : str or None
        Planner of :mod:`aerialmap.plan.registry` used from the bottom-centre to the top-centre window;
        None skips planning.
    """
    from ..cost import cost_from_classes, load_vehicle
    from ..io.raster import write_class_raster, write_cost_map

    if gsd is not None and not (np.isfinite(gsd) and gsd > 0):
        raise ConfigError(f"--gsd must be a positive number of metres per pixel, got {gsd:g}")
    rm = load_model(model)
    profile = load_vehicle(str(vehicle) if vehicle is not None else str(DEFAULT_VEHICLE))
    outp = Path(out)
    stems = [Path(p).stem for p in images]
    _check_inputs(images, stems, rm.features.window)
    _check_out(
        outp,
        overwrite,
        [f"{s}_{kind}" for s in stems for kind in ("classes.tif", "cost.tif", "preview.png", "cost.png")]
        + ["summary.json"],
    )
    outp.mkdir(parents=True, exist_ok=True)
    uses_color = "color" in rm.features.sets()
    results = []
    for p, stem in zip(images, stems, strict=True):
        img = read_image(p)
        if uses_color and not has_colour(img):
            warnings.warn(
                f"{Path(p).name} has no colour (R = G = B everywhere) but the model uses colour features; its "
                f"classes are unreliable (give the colour image, or a model trained without 'color' features)",
                stacklevel=2,
            )
        cls, proba = classify_image(rm, img)
        grid = window_grid(img.shape, window=rm.features.window, gsd=gsd)
        cost = cost_from_classes(cls, rm.class_names, profile, cell_size=grid.cell_size, probabilities=proba)
        write_class_raster(
            outp / f"{stem}_classes.tif",
            cls,
            grid,
            rm.class_names,
            rm.colors,
            tags={"source_image": Path(p).name, "window": rm.features.window},
        )
        write_cost_map(outp / f"{stem}_cost.tif", cost, grid, vehicle=profile, class_names=rm.class_names,
                       classes_file=f"{stem}_classes.tif")
        route = plan_on_grid(cost, cell_size=grid.cell_size, planner=planner) if planner else {}
        path_rc = np.asarray(route["path"]) if route.get("path") else None
        overlay_preview(
            outp / f"{stem}_preview.png",
            img,
            cls,
            window=rm.features.window,
            names=rm.class_names,
            colors=rm.colors,
            title=f"{rm.classifier_name} classes",
            path_rc=path_rc,
        )
        cost_preview(
            outp / f"{stem}_cost.png",
            cost,
            title=f"cost ({profile.name})",
            paths=[path_rc] if path_rc is not None else None,
        )
        frac = {n: round(float(np.mean(cls == i)), 4) for i, n in enumerate(rm.class_names)}
        results.append({"image": str(p), "grid": grid.to_dict(), "class_fractions": frac, "route": route})
    write_json_finite(outp / "summary.json", {"model": str(model), "vehicle": profile.name, "images": results})
    return results
