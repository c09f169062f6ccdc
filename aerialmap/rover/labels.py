"""Rover image label sets and the readers of rover images and label masks.

Two label sets are known:

* ``ai4mars`` -- AI4Mars (MSL NavCam) masks: one grey value per pixel, 0 soil, 1 bedrock, 2 sand, 3 big rock,
  255 unlabelled;
* ``marsdata`` -- CVIR-Lab MarsData Mastcam rock masks: an RGB mask, yellow (255, 255, 0) = rock, black = not
  rock (``ground``); every pixel is labelled.

Class names, colours, navigability and the mask encoding come from ``aerialmap/configs/rover/<name>.yaml``; a
path to such a YAML file can be given instead of a name.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
from pydantic import Field

from ..classes import NamedClasses
from ..config import PACKAGE_CONFIGS, StrictModel, load_yaml
from ..errors import ConfigError, InputError, LabelError, MissingPathError

ROVER_CONFIGS = PACKAGE_CONFIGS / "rover"
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp")


class RoverClass(StrictModel):
    """One class of a rover label set.

    Attributes
    ----------
    name : str
        Class name.
    color : str
        Colour in previews (``#rrggbb``).
    navigable : bool
        Whether the rover can drive on it (the navigable / not navigable split).
    """

    name: str = Field(pattern=r"^[A-Za-z_][A-Za-z0-9_\-]*$")
    color: str = Field(default="#808080", pattern=r"^#[0-9a-fA-F]{6}$")
    navigable: bool = True
    value: int | None = Field(default=None, ge=0, le=254, description="grey value in a grey mask")
    rgb: tuple[int, int, int] | None = Field(default=None, description="colour in an RGB mask")


class LabelSet(NamedClasses, StrictModel):
    """Class list of a rover data set and how its masks encode the classes.

    Attributes
    ----------
    name : str
        Name of the label set.
    encoding : {"grey", "rgb"}
        How label masks store a pixel's class: a grey value (``value``) or a colour (``rgb``) per class.
    classes : list of RoverClass
        The classes, at least two.
    """

    name: str
    encoding: str = Field(pattern=r"^(grey|rgb)$")
    ignore: int | None = Field(default=255, description="grey value of unlabelled pixels (grey masks)")
    classes: list[RoverClass] = Field(min_length=2)

    @property
    def navigable(self) -> np.ndarray:
        """Boolean per class: can the rover drive on it."""
        return np.array([c.navigable for c in self.classes], dtype=bool)

    def _where(self) -> str:
        return f" in label set '{self.name}'"


def load_label_set(name_or_path: str = "ai4mars") -> LabelSet:
    """A label set shipped in ``configs/rover`` (``ai4mars``, ``marsdata``) or read from a YAML file."""
    p = Path(name_or_path)
    if p.suffix in (".yaml", ".yml"):
        path = p
    else:
        path = ROVER_CONFIGS / f"labels_{name_or_path}.yaml"
        if not path.is_file():
            known = sorted(q.stem.removeprefix("labels_") for q in ROVER_CONFIGS.glob("labels_*.yaml"))
            raise ConfigError(
                f"unknown label set '{name_or_path}'; known: {', '.join(known)} "
                f"(or give a path to a .yaml file)"
            )
    return load_yaml(path, LabelSet)


def read_image(path: str | Path) -> np.ndarray:
    """Read a rover camera image (PNG, JPEG, TIFF) as an array, with a one-line error if it cannot be read."""
    import imageio.v3 as iio

    p = _require_image_file(path)
    try:
        with warnings.catch_warnings(record=True) as caught:  # plugins tried on a corrupt file warn
            warnings.simplefilter("always")
            img = np.asarray(iio.imread(p))
    except Exception as err:  # imageio raises many types for corrupt or unknown files
        raise _unreadable(p, err) from None
    for w in caught:  # a readable image: its warnings are worth showing
        warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[..., 0]
    if img.ndim not in (2, 3) or (img.ndim == 3 and img.shape[2] not in (3, 4)) or img.size == 0:
        raise InputError(f"image {p} has shape {img.shape}; expected a greyscale or RGB image")
    return img


def _require_image_file(path: str | Path) -> Path:
    p = Path(path)
    if not p.exists():
        raise MissingPathError(f"image not found: {p} (check the path)")
    if not p.is_file():
        raise MissingPathError(f"image {p} is a folder, not an image file (give the image files in it)")
    if p.stat().st_size == 0:  # checked here: imageio would try (and warn about) every plugin first
        raise InputError(f"cannot read image {p}: it is an empty file (0 bytes); re-export or re-copy it")
    return p


def _unreadable(p: Path, err: Exception) -> InputError:
    return InputError(
        f"cannot read image {p}: it is not a readable image ({type(err).__name__}; truncated or corrupt?); "
        f"re-export or re-copy it as a PNG, JPEG or TIFF image"
    )


def check_image(path: str | Path) -> tuple[int, ...]:
    """Shape of an image from its header (cheap: no full decode), with the one-line errors of
    :func:`read_image` for a missing, unreadable or unusable file."""
    import imageio.v3 as iio

    p = _require_image_file(path)
    try:
        with warnings.catch_warnings():  # a failed probe of a corrupt file warns from imageio's plugins
            warnings.simplefilter("ignore")
            shape = tuple(int(v) for v in iio.improps(p).shape)
    except Exception as err:  # imageio raises many types for corrupt or unknown files
        raise _unreadable(p, err) from None
    if len(shape) == 3 and shape[2] == 1:
        shape = shape[:2]
    if len(shape) not in (2, 3) or (len(shape) == 3 and shape[2] not in (3, 4)) or 0 in shape:
        raise InputError(f"image {p} has shape {shape}; expected a greyscale or RGB image")
    return shape


def decode_mask(raw: np.ndarray, labels: LabelSet, *, source: str = "mask") -> np.ndarray:
    """Class index per pixel (``labels.ignore`` or 255 for unlabelled) from a raw mask array.

    Raises
    ------
    InputError
        If the mask holds a value (grey) or colour (RGB) that is not in the label set.
    """
    raw = np.asarray(raw)
    ignore = 255 if labels.ignore is None else labels.ignore
    if labels.encoding == "grey":
        if raw.ndim == 3:
            if not (np.all(raw[..., 0] == raw[..., 1]) and np.all(raw[..., 0] == raw[..., 2])):
                raise InputError(
                    f"{source}: expected a grey-value mask for label set '{labels.name}', got colour"
                )
            raw = raw[..., 0]
        lut = np.full(256, -1, dtype=np.int16)
        for i, c in enumerate(labels.classes):
            lut[c.value if c.value is not None else i] = i
        if labels.ignore is not None:
            lut[labels.ignore] = ignore
        if raw.dtype != np.uint8:
            if raw.size and (raw.min() < 0 or raw.max() > 255):
                raise InputError(f"{source}: mask values outside 0..255; give an 8-bit label mask")
            raw = raw.astype(np.uint8)
        out = lut[raw]
        if (out < 0).any():
            vals = sorted(int(v) for v in np.unique(raw[out < 0]))[:5]
            raise InputError(
                f"{source}: unknown label values {vals} for label set '{labels.name}' (valid: "
                f"{sorted(int(v) for v in np.nonzero(lut >= 0)[0])})"
            )
        return out.astype(np.int64)
    if raw.ndim != 3 or raw.shape[2] < 3:
        raise InputError(f"{source}: label set '{labels.name}' needs an RGB mask, got shape {raw.shape}")
    rgb = raw[..., :3].astype(np.int64)
    out = np.full(rgb.shape[:2], -1, dtype=np.int64)
    for i, c in enumerate(labels.classes):
        if c.rgb is None:
            raise ConfigError(f"class '{c.name}' of label set '{labels.name}' has no rgb colour")
        out[np.all(rgb == np.array(c.rgb), axis=2)] = i
    if (out < 0).any():
        bad = np.unique(rgb[out < 0].reshape(-1, 3), axis=0)[:3].tolist()
        raise InputError(f"{source}: unknown label colours {bad} for label set '{labels.name}'")
    return out


def read_mask(path: str | Path, labels: LabelSet, *, shape: tuple[int, ...] | None = None) -> np.ndarray:
    """Read and decode a label mask; ``shape`` (the image's) is checked when given."""
    import imageio.v3 as iio

    p = Path(path)
    if not p.is_file():
        raise MissingPathError(f"label mask not found: {p} (check the path)")
    try:
        raw = np.asarray(iio.imread(p))
    except Exception as err:
        raise InputError(f"cannot read label mask {p}: {type(err).__name__} (give a PNG mask)") from None
    if shape is not None and tuple(raw.shape[:2]) != tuple(shape[:2]):
        raise InputError(
            f"label mask {p.name} is {raw.shape[0]}x{raw.shape[1]} but its image is "
            f"{shape[0]}x{shape[1]}; give the mask made for this image"
        )
    return decode_mask(raw, labels, source=str(p))


def _stem_key(path: Path) -> str:
    s = path.stem
    for prefix in ("img_", "image_", "mask_"):
        if s.startswith(prefix):
            return s[len(prefix) :]
    return s


def list_images(folder: str | Path) -> list[Path]:
    """Image files of a folder, sorted by name."""
    d = Path(folder)
    if d.is_file():
        raise MissingPathError(f"{d} is a file, not a folder; give the folder that holds the images")
    if not d.is_dir():
        raise MissingPathError(f"image folder not found: {d} (check the path)")
    return sorted(p for p in d.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and not p.name.startswith("."))


def pair_images_masks(images: str | Path, masks: str | Path) -> list[tuple[Path, Path]]:
    """Pairs ``(image, mask)`` matched by file stem (``img_12.png`` matches ``mask_12.png``).

    ``images`` and ``masks`` may be the same folder (MarsData keeps both side by side).
    """
    ims = list_images(images)
    mks = list_images(masks)
    same = Path(images).resolve() == Path(masks).resolve()
    if same:
        mks = [p for p in ims if p.stem.startswith("mask_")]
        ims = [p for p in ims if not p.stem.startswith("mask_")]
    by_key = {_stem_key(m): m for m in mks}
    pairs = [(im, by_key[_stem_key(im)]) for im in ims if _stem_key(im) in by_key]
    if not pairs:
        raise LabelError(
            f"no image in {images} has a mask of the same name in {masks}; masks must share the "
            f"image's file stem (e.g. a.jpg / a.png, or img_1.png / mask_1.png)"
        )
    return pairs
