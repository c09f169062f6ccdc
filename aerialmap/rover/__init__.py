"""The rover image path: terrain classes of a rover's camera windows (texture paper) and multi-sensor fusion
(multi-sensor paper), feeding the same cost and planning code as the aerial path.

Modules: :mod:`~aerialmap.rover.windows` (windows, window grid, window truth), :mod:`~aerialmap.rover.texture`
(FS1 / FS2 / FS3, fractal signature), :mod:`~aerialmap.rover.features` (named feature sets),
:mod:`~aerialmap.rover.kmeans`, :mod:`~aerialmap.rover.mog`, :mod:`~aerialmap.rover.svm`,
:mod:`~aerialmap.rover.mlp` (classifiers), :mod:`~aerialmap.rover.fusion`, :mod:`~aerialmap.rover.stereo`
(range features), :mod:`~aerialmap.rover.vibration`, :mod:`~aerialmap.rover.scenes` (embedded scenes),
:mod:`~aerialmap.rover.labels` (label sets, image and mask readers), :mod:`~aerialmap.rover.model` (models),
:mod:`~aerialmap.rover.evaluate` and :mod:`~aerialmap.rover.demo` (tool functions behind ``aerialmap rover``).
See docs/rover.md.
"""

from .evaluate import classify_image, classify_tool, evaluate_pairs, evaluate_tool
from .features import FeatureConfig, window_features
from .model import load_model, make_classifier, save_model

__all__ = [
    "FeatureConfig",
    "classify_image",
    "classify_tool",
    "evaluate_pairs",
    "evaluate_tool",
    "load_model",
    "make_classifier",
    "save_model",
    "window_features",
]
