"""Colour and reflectance features per point: HSV with hue as (sin, cos), and intensity."""

from __future__ import annotations

import numpy as np

from ..errors import InputError


def rgb_scale(rgb: np.ndarray) -> float:
    """Full-scale value of a colour array: 255 for 8-bit colour, 65535 for 16-bit (LAS stores either)."""
    if rgb.size == 0:
        return 255.0
    return 65535.0 if int(rgb.max()) > 255 else 255.0


def has_colour(rgb: np.ndarray | None) -> bool:
    """True when colour is present and not all zero (many files carry empty colour channels)."""
    return rgb is not None and rgb.size > 0 and bool(rgb.any())


def rgb_to_hsv_features(rgb: np.ndarray, *, scale: float | None = None) -> np.ndarray:
    """HSV features of colours: columns ``hue_sin, hue_cos, saturation, value``, float32.

    Parameters
    ----------
    rgb : (n, 3) array
        Colours, 8-bit (0-255) or 16-bit (0-65535).
    scale : float, optional
        Full-scale value; detected with :func:`rgb_scale` when omitted.

    Notes
    -----
    Hue is an angle, so it is given as ``(sin, cos)``: red at 0 and 360 degrees are the same colour. Grey
    pixels (zero saturation) have undefined hue; both components are then 0.
    """
    rgb = np.asarray(rgb)
    if rgb.ndim != 2 or rgb.shape[1] != 3:
        raise InputError(f"colour must be an (n, 3) array, got shape {rgb.shape}")
    s = float(scale) if scale else rgb_scale(rgb)
    c = rgb.astype(np.float32) / np.float32(s)
    r, g, b = c[:, 0], c[:, 1], c[:, 2]
    mx = c.max(axis=1)
    mn = c.min(axis=1)
    delta = mx - mn
    with np.errstate(invalid="ignore", divide="ignore"):
        safe = np.where(delta > 0, delta, 1.0)
        h = np.where(mx == r, ((g - b) / safe) % 6.0,
                     np.where(mx == g, (b - r) / safe + 2.0, (r - g) / safe + 4.0))
        sat = np.where(mx > 0, delta / np.where(mx > 0, mx, 1.0), 0.0)
    angle = h * (np.pi / 3.0)
    chroma = delta > 0
    out = np.empty((rgb.shape[0], 4), dtype=np.float32)
    out[:, 0] = np.where(chroma, np.sin(angle), 0.0)
    out[:, 1] = np.where(chroma, np.cos(angle), 0.0)
    out[:, 2] = sat
    out[:, 3] = mx
    return out


def intensity_feature(intensity: np.ndarray) -> np.ndarray:
    """Reflectance per point as float32 (log-compressed: lidar intensity is heavy-tailed).

    The robust normalisation (percentiles fitted on the training cells) happens at feature scaling, so
    tiles are scaled with the training survey's statistics, not their own.
    """
    return np.log1p(np.asarray(intensity, dtype=np.float32))
