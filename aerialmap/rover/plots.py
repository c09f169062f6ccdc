"""Rover-specific PNG figures: per-class ROC curves and an image with its classified windows."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..classify.metrics import roc_curve
from ..io.preview import _hex_rgb, _plt, save_figure

Curve = tuple[np.ndarray, np.ndarray, float]


def roc_curves(proba: np.ndarray, truth: np.ndarray, names: list[str]) -> dict[str, Curve]:
    """One-vs-rest ROC ``(fpr, tpr, auc)`` of every class present in ``truth`` (rows with truth < 0 are
    skipped)."""
    truth = np.asarray(truth)
    keep = truth >= 0
    out = {}
    for k, name in enumerate(names):
        pos = truth[keep] == k
        if pos.any() and (~pos).any():
            out[name] = roc_curve(proba[keep, k], pos)
    return out


def roc_preview(
    path, curves: dict[str, Curve], *, colors: list[str] | None = None, title: str = "ROC (one class vs rest)"
) -> Path:
    """PNG of ROC curves, one per class, with the area under each in the legend."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.5, 5))
    for i, (name, (fpr, tpr, auc)) in enumerate(curves.items()):
        kw = {"color": _hex_rgb(colors[i])} if colors and i < len(colors) else {}
        ax.plot(fpr, tpr, lw=2, label=f"{name} (AUC {auc:.3f})", **kw)
    ax.plot([0, 1], [0, 1], color="0.6", lw=1, ls="--")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1.01)
    ax.set_xlabel("false positive rate")
    ax.set_ylabel("true positive rate")
    ax.set_title(title)
    ax.legend(loc="lower right", fontsize=8)
    return save_figure(fig, path)


def overlay_preview(
    path,
    image: np.ndarray,
    classes: np.ndarray,
    *,
    window: int,
    names: list[str],
    colors: list[str],
    title: str = "classified windows",
    path_rc: np.ndarray | None = None,
) -> Path:
    """PNG of a rover image with its window classes drawn over it (and a planned path through windows)."""
    plt = _plt()
    from matplotlib.patches import Patch

    from ..io.preview import class_rgb
    from .windows import to_rgb

    rgb = to_rgb(image)
    rows, cols = classes.shape
    over = np.kron(class_rgb(classes, colors), np.ones((window, window, 1)))
    base = rgb[: rows * window, : cols * window]
    unknown = np.kron((classes < 0).astype(float), np.ones((window, window)))[..., None]
    blend = np.where(unknown > 0, base, 0.55 * base + 0.45 * over)
    fig, axes = plt.subplots(1, 2, figsize=(11, 5.5))
    axes[0].imshow(base)
    axes[0].set_title("image")
    axes[1].imshow(blend)
    axes[1].set_title(title)
    if path_rc is not None and len(path_rc):
        p = (np.asarray(path_rc, dtype=float) + 0.5) * window
        axes[1].plot(p[:, 1], p[:, 0], color="#ff2d95", lw=2.5)
    for ax in axes:
        ax.set_xticks([])
        ax.set_yticks([])
    handles = [Patch(color=_hex_rgb(c), label=n) for n, c in zip(names, colors, strict=False)]
    fig.legend(handles=handles, loc="lower center", ncol=min(len(handles), 6), frameon=False)
    return save_figure(fig, path)
