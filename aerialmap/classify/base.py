"""The classifier protocol every model (aerial MLP, rover MoG/SVM/k-means, fusion) follows."""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class Classifier(Protocol):
    """``fit(X, y)`` on (n, d) features and integer labels 0..k-1; ``predict_proba(X)`` -> (n, k)."""

    classes_: list[str]

    def fit(self, X: np.ndarray, y: np.ndarray) -> Classifier: ...

    def predict_proba(self, X: np.ndarray) -> np.ndarray: ...


def predict(model: Classifier, X: np.ndarray) -> np.ndarray:
    """Most probable class index per row."""
    return np.argmax(model.predict_proba(X), axis=1)
