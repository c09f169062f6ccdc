"""PNG previews of class maps, cost maps and paths (matplotlib, Agg backend, no display needed)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..util import atomic_path


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _hex_rgb(h: str) -> tuple[float, float, float]:
    h = h.lstrip("#")
    return tuple(int(h[i:i + 2], 16) / 255 for i in (0, 2, 4))  # type: ignore[return-value]


def class_rgb(classes: np.ndarray, colors: list[str]) -> np.ndarray:
    """RGB image (float, 0..1) of a class raster; unknown cells (<0) are white."""
    lut = np.array([_hex_rgb(c) for c in colors] + [(1.0, 1.0, 1.0)])
    idx = np.where((classes < 0) | (classes >= len(colors)), len(colors), classes)
    return lut[idx]


def save_figure(fig, path) -> Path:
    plt = _plt()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, bbox_inches="tight", format="png")
    plt.close(fig)
    return Path(path)


def class_preview(path, classes: np.ndarray, names: list[str], colors: list[str], *, title: str = "classes",
                  truth: np.ndarray | None = None, extent=None) -> Path:
    """PNG of a class map (and the truth beside it, if given) with a legend."""
    plt = _plt()
    from matplotlib.patches import Patch

    panels = [(classes, title)] + ([(truth, "truth")] if truth is not None else [])
    fig, axes = plt.subplots(1, len(panels), figsize=(6 * len(panels), 6), squeeze=False)
    for ax, (img, t) in zip(axes[0], panels):
        ax.imshow(class_rgb(img, colors), interpolation="nearest", extent=extent)
        ax.set_title(t)
        ax.set_xticks([]) if extent is None else None
        ax.set_yticks([]) if extent is None else None
    handles = [Patch(color=_hex_rgb(c), label=n) for n, c in zip(names, colors)]
    handles.append(Patch(facecolor="white", edgecolor="black", label="unknown"))
    fig.legend(handles=handles, loc="lower center", ncol=min(len(handles), 6), frameon=False)
    return save_figure(fig, path)


def cost_preview(path, cost: np.ndarray, *, title: str = "cost", paths: list[np.ndarray] | None = None,
                 waypoints: np.ndarray | None = None, extent=None) -> Path:
    """PNG of a cost map (impassable black, no data white) with optional paths as (row, col) arrays."""
    plt = _plt()
    import matplotlib.colors as mcolors

    finite = np.where(np.isfinite(cost), cost, np.nan)
    cmap = plt.get_cmap("viridis").with_extremes(bad="white")
    fig, ax = plt.subplots(figsize=(7, 6))
    vmax = np.nanmax(finite) if np.isfinite(finite).any() else 1.0
    im = ax.imshow(finite, cmap=cmap, interpolation="nearest", vmin=0, vmax=vmax)
    imp = np.isposinf(cost)
    if imp.any():
        over = np.zeros(cost.shape + (4,))
        over[imp] = (0, 0, 0, 1)
        ax.imshow(over, interpolation="nearest")
    for p in paths or []:
        p = np.asarray(p)
        if len(p):
            ax.plot(p[:, 1], p[:, 0], color="#ff2d95", lw=2)
    if waypoints is not None and len(waypoints):
        w = np.asarray(waypoints)
        ax.scatter(w[:, 1], w[:, 0], c="white", edgecolors="black", s=60, zorder=5)
    ax.set_title(title)
    ax.set_xticks([])
    ax.set_yticks([])
    fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04, label="cost per metre (black: impassable)")
    del mcolors
    return save_figure(fig, path)


def confusion_preview(path, confusion_percent: np.ndarray, names: list[str], *, title: str = "confusion (%)") -> Path:
    """PNG of a confusion matrix in percent (rows = truth)."""
    plt = _plt()
    cm = np.asarray(confusion_percent, dtype=float)
    fig, ax = plt.subplots(figsize=(1.2 * len(names) + 2.5, 1.2 * len(names) + 2))
    ax.imshow(np.nan_to_num(cm), cmap="Blues", vmin=0, vmax=100)
    for i in range(cm.shape[0]):
        for j in range(cm.shape[1]):
            v = cm[i, j]
            ax.text(j, i, "-" if np.isnan(v) else f"{v:.1f}", ha="center", va="center",
                    color="white" if (not np.isnan(v) and v > 60) else "black")
    ax.set_xticks(range(len(names)), names, rotation=30, ha="right")
    ax.set_yticks(range(len(names)), names)
    ax.set_xlabel("predicted")
    ax.set_ylabel("truth")
    ax.set_title(title)
    return save_figure(fig, path)
