"""Cutting rover camera images into square windows, and the window grid they form.

A rover image of ``H x W`` pixels cut into ``w x w`` windows gives a ``(H // w, W // w)`` grid; pixels past
the last full window are dropped. The grid has no CRS: its cell size is the window size in pixels, or in
metres
when a ground sampling distance (metres per pixel) is given.
"""

from __future__ import annotations

import numpy as np

from ..errors import InputError
from ..grid import Grid


def check_window(window: int) -> int:
    """Validate a window size (pixels), returning it as an int."""
    if isinstance(window, bool) or not isinstance(window, (int, np.integer)) or int(window) < 4:
        raise InputError(f"window size must be an integer of at least 4 pixels, got {window!r}")
    return int(window)


def to_gray(image: np.ndarray) -> np.ndarray:
    """Grey-level image as float64 in [0, 1] (luma of RGB; 16-bit and float inputs are scaled).

    Parameters
    ----------
    image : (H, W) or (H, W, 3|4) array
        uint8, uint16 or float image.
    """
    img = np.asarray(image)
    if img.ndim == 3 and img.shape[2] in (3, 4):
        img = img[..., :3].astype(np.float64) @ np.array([0.299, 0.587, 0.114])
        scale = 255.0 if np.asarray(image).dtype == np.uint8 else _scale(np.asarray(image))
    elif img.ndim == 2:
        scale = _scale(img)
        img = img.astype(np.float64)
    else:
        raise InputError(f"image must be greyscale (H, W) or colour (H, W, 3), got shape {img.shape}")
    return np.clip(img / scale, 0.0, 1.0)


def _scale(img: np.ndarray) -> float:
    if img.dtype == np.uint8:
        return 255.0
    if img.dtype == np.uint16:
        return 65535.0
    m = float(np.nanmax(img)) if img.size else 1.0
    return 1.0 if m <= 1.0 else m


def to_rgb(image: np.ndarray) -> np.ndarray:
    """Colour image as float64 (H, W, 3) in [0, 1]; a greyscale image is repeated in the three channels."""
    img = np.asarray(image)
    if img.ndim == 2:
        g = to_gray(img)
        return np.repeat(g[..., None], 3, axis=2)
    if img.ndim == 3 and img.shape[2] in (3, 4):
        return np.clip(img[..., :3].astype(np.float64) / _scale(img), 0.0, 1.0)
    raise InputError(f"image must be greyscale (H, W) or colour (H, W, 3), got shape {img.shape}")


def window_shape(shape: tuple[int, ...], window: int) -> tuple[int, int]:
    """Rows and columns of full windows in an image of ``shape``."""
    w = check_window(window)
    rows, cols = int(shape[0]) // w, int(shape[1]) // w
    if rows == 0 or cols == 0:
        raise InputError(
            f"image of {shape[0]}x{shape[1]} pixels is smaller than one {w}x{w} window; "
            f"use a smaller --window"
        )
    return rows, cols


def window_grid(shape: tuple[int, ...], *, window: int = 32, gsd: float | None = None) -> Grid:
    """The grid of windows of an image (no CRS; row 0 is the top of the image).

    Parameters
    ----------
    shape : tuple
        Image shape ``(H, W[, C])``.
    window : int
        Window edge in pixels.
    gsd : float, optional
        Ground sampling distance in metres per pixel; the cell size is then ``window * gsd`` metres,
        otherwise ``window`` (pixels).
    """
    rows, cols = window_shape(shape, window)
    cell = float(window) * (float(gsd) if gsd is not None else 1.0)
    return Grid(col0=0, row0=rows - 1, rows=rows, cols=cols, cell_size=cell, crs=None)


def extract_windows(image: np.ndarray, window: int = 32) -> np.ndarray:
    """Non-overlapping windows of an image.

    Parameters
    ----------
    image : (H, W) or (H, W, C) array
    window : int
        Window edge in pixels.

    Returns
    -------
    (rows * cols, window, window[, C]) array
        Windows in row-major order of the window grid.
    """
    img = np.asarray(image)
    rows, cols = window_shape(img.shape, window)
    w = int(window)
    crop = img[: rows * w, : cols * w]
    if img.ndim == 2:
        out = crop.reshape(rows, w, cols, w).transpose(0, 2, 1, 3)
        return out.reshape(rows * cols, w, w)
    c = img.shape[2]
    out = crop.reshape(rows, w, cols, w, c).transpose(0, 2, 1, 3, 4)
    return out.reshape(rows * cols, w, w, c)


def pixels_to_windows(values: np.ndarray, window: int = 32) -> np.ndarray:
    """Average a per-pixel array over each window ("pixel-to-patch averaging").

    Parameters
    ----------
    values : (H, W) or (H, W, K) array
    window : int

    Returns
    -------
    (rows * cols, K) array (K = 1 for a 2-D input)
    """
    v = np.asarray(values, dtype=np.float64)
    if v.ndim == 2:
        v = v[..., None]
    wins = extract_windows(v, window)
    return wins.mean(axis=(1, 2))


def window_labels(
    mask: np.ndarray, *, window: int = 32, n_classes: int, ignore: int = 255, min_labelled: float = 0.5
) -> np.ndarray:
    """Truth of each window: the majority label of its labelled pixels.

    Parameters
    ----------
    mask : (H, W) int array
        Class index per pixel, ``ignore`` for unlabelled pixels.
    window : int
        Window edge in pixels.
    n_classes : int
        Labels ``0 .. n_classes - 1`` are classes; any other value than ``ignore`` is an error.
    ignore : int
        Value of unlabelled pixels.
    min_labelled : float
        Windows with a smaller fraction of labelled pixels get ``-1`` (no truth).

    Returns
    -------
    (rows * cols,) int64 array
        Class index per window (row-major), ``-1`` where there is no truth. Ties go to the lower index.
    """
    m = np.asarray(mask)
    if m.ndim != 2:
        raise InputError(f"label mask must be a 2-D array of class values, got shape {m.shape}")
    bad = (m != ignore) & ((m < 0) | (m >= n_classes))
    if bad.any():
        vals = sorted({int(v) for v in np.unique(m[bad])})[:5]
        raise InputError(
            f"label mask holds unknown label values {vals}; valid values are 0..{n_classes - 1} "
            f"and {ignore} (unlabelled)"
        )
    wins = extract_windows(m, window).reshape(-1, int(window) * int(window))
    labelled = wins != ignore
    frac = labelled.mean(axis=1)
    counts = np.zeros((wins.shape[0], n_classes), dtype=np.int64)
    for k in range(n_classes):
        counts[:, k] = (wins == k).sum(axis=1)
    out = np.argmax(counts, axis=1).astype(np.int64)
    out[(frac < min_labelled) | (counts.sum(axis=1) == 0)] = -1
    return out
