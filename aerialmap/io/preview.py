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


PREVIEW_PIXELS = 1600  # longest side of the image handed to matplotlib (the figure shows ~660 pixels)


def class_rgb(classes: np.ndarray, colors: list[str]) -> np.ndarray:
    """RGB image (float, 0..1) of a class raster; unknown cells (<0) are white."""
    lut = np.array([_hex_rgb(c) for c in colors] + [(1.0, 1.0, 1.0)])
    idx = np.where((classes < 0) | (classes >= len(colors)), len(colors), classes)
    return lut[idx]


def thinned(img: np.ndarray, pixels: int = PREVIEW_PIXELS) -> np.ndarray:
    """Every k-th row and column of a raster, k the smallest step that brings its longest side to at most
    ``pixels``: a preview figure shows far fewer pixels than a survey tile has cells, and matplotlib's
    nearest-neighbour resampling of the whole raster costs seconds."""
    step = max(1, -(-max(img.shape[:2]) // pixels))
    return img[::step, ::step] if step > 1 else img


def save_figure(fig, path) -> Path:
    plt = _plt()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, bbox_inches="tight", format="png")
    plt.close(fig)
    return Path(path)


def _font(size: int):
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)  # Pillow >= 10.1: a scalable font
    except TypeError:
        return ImageFont.load_default()


def class_preview(path, classes: np.ndarray, names: list[str], colors: list[str], *, title: str = "classes",
                  truth: np.ndarray | None = None, side: int = 640) -> Path:
    """PNG of a class map (and the truth beside it, if given) with a title and a legend.

    Drawn with Pillow, not matplotlib: a survey tile's raster is thinned to the panel's pixels and the
    whole picture costs a few tens of milliseconds (matplotlib spent seconds, most of it importing and
    resampling). Panels keep the raster's aspect ratio within ``side`` x ``side`` pixels; unknown cells
    are white.
    """
    from PIL import Image, ImageDraw

    panels = [(classes, title)] + ([(truth, "truth")] if truth is not None else [])
    pad, title_h, swatch = 16, 30, 14
    font, small = _font(16), _font(14)
    tiles = []
    for img, label in panels:
        img = np.asarray(img)
        rgb = np.ascontiguousarray((class_rgb(thinned(img, side), colors) * 255).round().astype(np.uint8))
        rows, cols = img.shape[:2]
        scale = side / max(rows, cols, 1)
        size = (max(1, round(cols * scale)), max(1, round(rows * scale)))
        tiles.append((Image.fromarray(rgb, "RGB").resize(size, Image.Resampling.NEAREST), label))
    entries = list(zip(names, colors)) + [("unknown", None)]
    width = pad + sum(t.width + pad for t, _ in tiles)
    probe = ImageDraw.Draw(Image.new("RGB", (1, 1)))
    widths = [swatch + 6 + probe.textlength(n, font=small) + 18 for n, _ in entries]
    lines, line, used = [], [], 0.0
    for e, w in zip(entries, widths):
        if line and used + w > width - 2 * pad:
            lines.append(line)
            line, used = [], 0.0
        line.append((e, w))
        used += w
    lines.append(line)
    body = max(t.height for t, _ in tiles)
    legend_h = 24 * len(lines) + pad
    canvas = Image.new("RGB", (width, title_h + body + legend_h + pad), "white")
    draw = ImageDraw.Draw(canvas)
    x = pad
    for tile, label in tiles:
        canvas.paste(tile, (x, title_h))
        draw.rectangle([x - 1, title_h - 1, x + tile.width, title_h + tile.height], outline="black")
        tw = draw.textlength(label, font=font)
        draw.text((x + (tile.width - tw) / 2, 6), label, fill="black", font=font)
        x += tile.width + pad
    y = title_h + body + pad
    for line in lines:
        x = (width - sum(w for _, w in line)) / 2
        for (name, color), w in line:
            box = [x, y + 2, x + swatch, y + 2 + swatch]
            draw.rectangle(box, fill=color or "white", outline="black" if color is None else color)
            draw.text((x + swatch + 6, y), name, fill="black", font=small)
            x += w
        y += 24
    with atomic_path(path) as tmp:
        canvas.save(tmp, format="PNG", optimize=False)
    return Path(path)


COLORBAR_INCHES = 0.18  # thickness of a preview's colour bar
WIDE_MAP = 1.6  # maps at least this many times wider than tall get their colour bar below, not beside


def cost_figure(cost: np.ndarray, *, title: str = "cost", paths: list[np.ndarray] | None = None,
                waypoints: np.ndarray | None = None):
    """Matplotlib figure of a cost map: ``(fig, map_axes, colorbar)``; see :func:`cost_preview`.

    The colour bar is attached to the map axes (``make_axes_locatable``), so it spans exactly the map's
    height (beside it) or, for a map at least ``WIDE_MAP`` times wider than tall, the map's width (below
    it), whatever the aspect ratio; a fixed fraction of the figure would tower over a wide map.
    """
    plt = _plt()
    from mpl_toolkits.axes_grid1 import make_axes_locatable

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
    rows, cols = np.shape(cost)[:2]
    below = cols >= WIDE_MAP * max(rows, 1)
    cax = make_axes_locatable(ax).append_axes("bottom" if below else "right", size=COLORBAR_INCHES,
                                              pad=0.12 if below else 0.1)
    cbar = fig.colorbar(im, cax=cax, orientation="horizontal" if below else "vertical",
                        label="cost per metre (black: impassable)")
    return fig, ax, cbar


def cost_preview(path, cost: np.ndarray, *, title: str = "cost", paths: list[np.ndarray] | None = None,
                 waypoints: np.ndarray | None = None, extent=None) -> Path:
    """PNG of a cost map (impassable black, no data white) with optional paths as (row, col) arrays.

    The colour bar spans the map's height (or its width, below a wide map). ``extent`` is accepted for
    compatibility and unused.
    """
    fig, _, _ = cost_figure(cost, title=title, paths=paths, waypoints=waypoints)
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


def routes_preview(path, pred_cost: np.ndarray, true_cost: np.ndarray, paths: list, *,
                   best_paths: list | None = None, intrusions: list | None = None, title: str = "routes") -> Path:
    """PNG of routes over the predicted cost (left) and the true cost (right), side by side.

    Parameters
    ----------
    pred_cost, true_cost : (rows, cols) arrays
        Cost per metre (impassable black, no data white), drawn on one colour scale.
    paths : list of (K, 2) int arrays or None
        Routes planned on the predicted map, as (row, col) cells (None: the predicted map could not connect
        the pair; only its best route is drawn). Drawn on both panels: magenta, red where the route is an
        intrusion into truly impassable cells (``intrusions``).
    best_paths : list of (K, 2) int arrays, optional
        The best routes on the true map (cyan, dashed, right panel).
    intrusions : list of bool, optional
        Which routes are intrusions.
    """
    plt = _plt()
    from mpl_toolkits.axes_grid1 import make_axes_locatable

    step = max(1, -(-max(np.shape(true_cost)) // PREVIEW_PIXELS))
    maps = [thinned(np.asarray(pred_cost, dtype=np.float64)), thinned(np.asarray(true_cost, dtype=np.float64))]
    finite = [np.where(np.isfinite(m), m, np.nan) for m in maps]
    vals = np.concatenate([f[np.isfinite(f)] for f in finite]) if any(np.isfinite(f).any() for f in finite) \
        else np.array([1.0])
    cmap = plt.get_cmap("viridis").with_extremes(bad="white")
    rows, cols = maps[1].shape
    fig, axes = plt.subplots(1, 2, figsize=(12, 5.2 * rows / max(cols, 1) + 0.9), layout="constrained")
    intrusions = intrusions or [False] * len(paths)
    best_paths = best_paths or []
    im = None
    for ax, m, f, label in zip(axes, maps, finite, ("predicted cost: routes planned on it",
                                                     "true cost: the same routes, best (dashed)")):
        im = ax.imshow(f, cmap=cmap, interpolation="nearest", vmin=0, vmax=float(np.max(vals)))
        imp = np.isposinf(m)
        if imp.any():
            over = np.zeros(m.shape + (4,))
            over[imp] = (0, 0, 0, 1)
            ax.imshow(over, interpolation="nearest")
        for p, bad in zip(paths, intrusions):
            if p is not None and len(p):
                q = np.asarray(p) / step
                ax.plot(q[:, 1], q[:, 0], color="#ff2020" if bad else "#ff2d95", lw=2)
        ends = [np.asarray(b)[[0, -1]] / step for b in best_paths if b is not None and len(b)]
        if label.startswith("true"):
            for b in best_paths:
                if b is not None and len(b):
                    q = np.asarray(b) / step
                    ax.plot(q[:, 1], q[:, 0], color="#20e0ff", lw=1.5, ls="--")
        for e in ends:
            ax.scatter(e[:, 1], e[:, 0], c="white", edgecolors="black", s=30, zorder=5)
        ax.set_title(label, fontsize=10)
        ax.set_xticks([])
        ax.set_yticks([])
    cax = make_axes_locatable(axes[1]).append_axes("right", size=COLORBAR_INCHES, pad=0.1)
    fig.colorbar(im, cax=cax, label="cost per metre (black: impassable)")
    fig.suptitle(title + " (red: route through truly impassable cells)", fontsize=11)
    return save_figure(fig, path)
