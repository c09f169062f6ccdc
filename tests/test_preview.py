"""The class preview PNG: the raster's colours where its cells are, white where unknown, one panel each."""

import numpy as np
from PIL import Image

from aerialmap.io.preview import class_preview, thinned

COLORS = ["#808080", "#00c800", "#c80000"]


def _rgb(hex_colour):
    return tuple(int(hex_colour[i:i + 2], 16) for i in (1, 3, 5))


def test_class_preview_draws_the_classes_where_they_are(tmp_path):
    classes = np.full((400, 800), -1, dtype=np.int16)  # wider than tall: the panel keeps the aspect
    classes[:, :400] = 0
    classes[:200, 400:] = 1
    classes[200:, 400:600] = 2  # bottom right quarter stays unknown
    path = class_preview(tmp_path / "c.png", classes, ["road", "grass", "building"], COLORS, title="t",
                         side=320)
    img = np.asarray(Image.open(path).convert("RGB"))
    # find the panel by its road grey (rows with a long run of it: not the legend's swatch), then probe
    grey = np.all(img == _rgb(COLORS[0]), axis=2)
    grey[grey.sum(axis=1) < 50] = False
    rows, cols = np.nonzero(grey)
    top, left = rows.min(), cols.min()
    h = rows.max() - top + 1
    w = 2 * (cols.max() - left + 1)  # road covers the west half
    assert abs(w / h - 2.0) < 0.05 and abs(w - 320) <= 2
    assert tuple(img[top + h // 4, left + 3 * w // 4]) == _rgb(COLORS[1])
    assert tuple(img[top + 3 * h // 4, left + 5 * w // 8]) == _rgb(COLORS[2])
    assert tuple(img[top + 3 * h // 4, left + 7 * w // 8]) == (255, 255, 255)
    assert not list(tmp_path.glob(".*part*"))  # written through a temporary file


def test_class_preview_with_truth_has_two_panels(tmp_path):
    classes = np.zeros((50, 50), dtype=np.int16)
    one = np.asarray(Image.open(class_preview(tmp_path / "a.png", classes, ["a"], COLORS[:1], side=100)))
    two = np.asarray(Image.open(class_preview(tmp_path / "b.png", classes, ["a"], COLORS[:1], truth=classes,
                                              side=100)))
    assert two.shape[1] > 1.8 * one.shape[1] - 20
    grey = np.all(two[..., :3] == _rgb(COLORS[0]), axis=2)
    grey[grey.sum(axis=1) < 50] = False  # the legend's swatch
    assert grey[:, : two.shape[1] // 2].sum() == grey[:, two.shape[1] // 2:].sum() > 0


def test_thinned_bounds_the_longest_side():
    a = np.arange(3001 * 10).reshape(3001, 10)
    t = thinned(a, 1000)
    assert t.shape == (751, 3) and max(t.shape) <= 1000 and t[1, 1] == a[4, 4]
    assert thinned(a[:1000], 1000) is not None and thinned(a[:1000], 1000).shape == (1000, 10)
