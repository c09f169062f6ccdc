"""Embedded rover scenes with ground truth, built from real photographs that ship with scikit-image.

* :func:`texture_scene` -- a mosaic of texture photographs (``skimage.data`` moon, gravel, brick, grass) cut
  into random Voronoi regions, with its per-pixel class mask (label set ``texture_scene``).
* :func:`multisensor_scene` -- rock / sand / mixed terrain seen by four sensors: colour (tinted texture
  photographs under uneven light), texture (fractal signature of the same image), range (a height field whose
  relief comes from the real ``skimage.data.stereo_motorcycle`` disparity, through
  :mod:`aerialmap.rover.stereo`) and vibration (:func:`aerialmap.rover.vibration.synthetic_vibration`).

Training and test scenes never share pixels of a photograph: ``part="train"`` crops the left half of each
photo
and ``part="test"`` the right half. Everything is seeded.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache

import numpy as np
from scipy.ndimage import gaussian_filter, zoom

from ..errors import InputError
from .stereo import MOTORCYCLE, points_from_disparity, points_from_height, range_features
from .texture import fractal_signature
from .vibration import log_psd, synthetic_vibration
from .windows import extract_windows, window_labels

TEXTURE_SOURCES = {"regolith": "moon", "gravel": "gravel", "brick": "brick", "grass": "grass"}
MULTISENSOR_CLASSES = ("rock", "sand", "mixed")
_TINTS = {"rock": (0.62, 0.52, 0.45), "sand": (0.74, 0.60, 0.45), "mixed": (0.68, 0.56, 0.45)}


@cache
def _photo(name: str) -> np.ndarray:
    import skimage.data

    img = getattr(skimage.data, name)()
    g = img.astype(np.float64) / 255.0
    return g if g.ndim == 2 else g.mean(axis=2)


def _crop(name: str, size: int, part: str, rng: np.random.Generator) -> np.ndarray:
    g = _photo(name)
    h, w = g.shape
    half = w // 2
    if size > min(h, half):
        raise InputError(f"scene size {size} exceeds half the width of the {name} photograph ({half})")
    c0 = 0 if part == "train" else half
    r = int(rng.integers(0, h - size + 1))
    c = c0 + int(rng.integers(0, half - size + 1))
    return g[r : r + size, c : c + size]


def voronoi_layout(
    size: int,
    n_classes: int,
    *,
    regions: int,
    rng: np.random.Generator,
    block: int = 1,
    weights: tuple[float, ...] | None = None,
) -> np.ndarray:
    """Class index per pixel of a random Voronoi partition; every class owns at least one region.

    With ``block > 1`` the layout is made at ``size // block`` and enlarged, so region edges follow a
    ``block``-pixel lattice (whole windows of one class). ``weights`` (one per class) sets how often a class
    is drawn for the regions beyond the first ``n_classes`` (default: equally often).
    """
    if regions < n_classes:
        raise InputError(f"need at least {n_classes} regions for {n_classes} classes, got {regions}")
    n = size // block
    pts = rng.random((regions, 2)) * n
    if weights is None:
        extra = rng.integers(0, n_classes, regions - n_classes)
    else:
        w = np.asarray(weights, dtype=np.float64)
        if w.shape != (n_classes,) or (w < 0).any() or w.sum() <= 0:
            raise InputError(f"weights must be {n_classes} non-negative numbers, got {weights}")
        extra = rng.choice(n_classes, size=regions - n_classes, p=w / w.sum())
    labels = np.concatenate([np.arange(n_classes), extra])
    rng.shuffle(labels)
    rr, cc = np.mgrid[0:n, 0:n] + 0.5
    d = (rr[..., None] - pts[:, 0]) ** 2 + (cc[..., None] - pts[:, 1]) ** 2
    small = labels[np.argmin(d, axis=2)]
    return np.kron(small, np.ones((block, block), dtype=np.int64)) if block > 1 else small


@dataclass
class TextureScene:
    image: np.ndarray  # (H, W) uint8
    mask: np.ndarray  # (H, W) class index per pixel
    classes: list[str]


def texture_scene(
    *,
    size: int = 256,
    window: int = 32,
    regions: int = 10,
    part: str = "train",
    seed: int = 0,
    block: int | None = None,
    weights: tuple[float, ...] | None = None,
) -> TextureScene:
    """A mosaic of the four texture photographs with its class mask (classes: regolith, gravel, brick, grass).

    Parameters
    ----------
    size : int
        Scene edge in pixels.
    window : int
        Region edges follow this lattice unless ``block`` is given (1 = free-form regions).
    part : {"train", "test"}
        Which half of every photograph the textures come from.
    weights : tuple of 4 floats, optional
        Relative frequency of the classes among the regions (see :func:`voronoi_layout`).
    """
    if part not in ("train", "test"):
        raise InputError(f"part must be 'train' or 'test', got {part!r}")
    rng = np.random.default_rng(seed)
    classes = list(TEXTURE_SOURCES)
    mask = voronoi_layout(size, len(classes), regions=regions, rng=rng, block=block or window, weights=weights)
    img = np.zeros((size, size))
    for k, name in enumerate(classes):
        tex = _crop(TEXTURE_SOURCES[name], size, part, rng)
        img[mask == k] = tex[mask == k]
    return TextureScene((np.clip(img, 0, 1) * 255).astype(np.uint8), mask, classes)


@cache
def _relief() -> np.ndarray:
    """Relief from the real motorcycle stereo pair: depth minus its large-scale trend, locally normalised."""
    import skimage.data

    _, _, disp = skimage.data.stereo_motorcycle()
    z = points_from_disparity(disp, MOTORCYCLE)[..., 2]
    z = np.where(np.isfinite(z), z, np.nanmedian(z))
    z = np.clip(z, *np.percentile(z, [2, 98]))
    detail = z - gaussian_filter(z, 8)
    local = np.sqrt(gaussian_filter(detail**2, 16)) + 1e-6
    rel = np.clip(detail / local, -3.0, 3.0)  # locally unit variance: the same roughness everywhere
    return (rel - rel.mean()) / rel.std()


def _relief_crop(size: int, part: str, rng: np.random.Generator) -> np.ndarray:
    rel = _relief()
    h, w = rel.shape
    half = w // 2
    s = min(size, h, half)
    c0 = 0 if part == "train" else half
    r = int(rng.integers(0, h - s + 1))
    c = c0 + int(rng.integers(0, half - s + 1))
    crop = rel[r : r + s, c : c + s]
    return zoom(crop, size / s, order=1)[:size, :size] if s != size else crop


@dataclass
class MultiSensorScene:
    """Patches of a multi-sensor scene: per-patch truth and the data of every sensor.

    ``sensors`` maps a name to ``(n_patches, d)`` (patch sensors: range, vibration) or ``(n_patches, P, d)``
    (pixel sensors: colour, texture; ``P`` pixels sampled per patch) arrays.
    """

    y: np.ndarray
    sensors: dict[str, np.ndarray]
    classes: list[str]
    image: np.ndarray  # (H, W, 3) float colour image
    height: np.ndarray  # (H, W) metres
    mask: np.ndarray  # (H, W) class per pixel
    patch: int


def multisensor_scene(
    *,
    size: int = 192,
    patch: int = 16,
    regions: int = 12,
    part: str = "train",
    seed: int = 0,
    pixels_per_patch: int = 32,
    pixel_size: float = 0.0125,
) -> MultiSensorScene:
    """Rock / sand / mixed terrain observed by colour, texture, range and vibration sensors.

    Parameters
    ----------
    size : int
        Scene edge in pixels.
    patch : int
        Patch edge (pixels); with the default ``pixel_size`` of 1.25 cm a 16-pixel patch is 20 cm, the paper's
        range patch.
    part : {"train", "test"}
        Photograph and relief halves used (train and test never share source pixels).
    pixels_per_patch : int
        Pixels sampled (seeded) per patch for the pixel sensors.
    """
    if part not in ("train", "test"):
        raise InputError(f"part must be 'train' or 'test', got {part!r}")
    rng = np.random.default_rng(seed)
    classes = list(MULTISENSOR_CLASSES)
    mask = voronoi_layout(size, 3, regions=regions, rng=rng, block=patch)
    gravel, moon = _crop("gravel", size, part, rng), _crop("moon", size, part, rng)
    gray = np.where(mask == 0, gravel, np.where(mask == 1, moon, 0.5 * gravel + 0.5 * moon))
    light = 0.75 + 0.25 * gaussian_filter(rng.normal(size=(size, size)), size / 6) * (size / 6)
    light = np.clip(light, 0.5, 1.1)
    tint = np.array([_TINTS[c] for c in classes])[mask]
    rgb = np.clip(gray[..., None] * 1.6 * tint * light[..., None] + rng.normal(0, 0.05, (size, size, 3)), 0, 1)
    # range: relief amplitude by terrain (m), smoothed for sand; sensor noise 5 mm
    rel = _relief_crop(size, part, rng)
    smooth = gaussian_filter(rel, 4)
    height = np.where(mask == 0, 0.03 * rel, np.where(mask == 1, 0.02 * smooth, 0.012 * rel + 0.01 * smooth))
    height = height + 0.005 * rng.normal(size=height.shape)
    # per-patch truth and sensor data
    y = window_labels(mask, window=patch, n_classes=3, ignore=255)
    n = y.size
    sig = fractal_signature(gray)
    pick = rng.integers(0, patch * patch, (n, pixels_per_patch))
    col = extract_windows(rgb, patch).reshape(n, patch * patch, 3)
    tex = extract_windows(sig, patch).reshape(n, patch * patch, 3)
    rows = np.arange(n)[:, None]
    rngf = range_features(points_from_height(height, pixel_size=pixel_size), patch=patch)
    vib = np.zeros((n, 0))
    chunks = []
    for k, c in enumerate(classes):
        sel = np.nonzero(y == k)[0]
        if sel.size:
            w = synthetic_vibration(c, n_windows=sel.size, rng=rng)
            chunks.append((sel, log_psd(w, rate=400.0)[1]))
    if chunks:
        vib = np.zeros((n, chunks[0][1].shape[1]))
        for sel, f in chunks:
            vib[sel] = f
    sensors = {
        "color": col[rows, pick],
        "texture": tex[rows, pick],
        "range": rngf[:, [3, 4]],
        "vibration": vib,
    }
    return MultiSensorScene(y=y, sensors=sensors, classes=classes, image=rgb, height=height, mask=mask, patch=patch)


def merge_scenes(scenes: list[MultiSensorScene]) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Concatenate the patches of several scenes: ``(y, sensors)``."""
    y = np.concatenate([s.y for s in scenes])
    sensors = {k: np.concatenate([s.sensors[k] for s in scenes]) for k in scenes[0].sensors}
    return y, sensors
