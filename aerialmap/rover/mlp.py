"""The shared torch MLP (:mod:`aerialmap.classify.mlp`) behind the rover classifier protocol.

Features are rescaled to [-1, 1] with the training minimum and maximum (kept in the model) before the network,
as the aerial path does; training is class-balanced and seeded.
"""

from __future__ import annotations

import numpy as np

from ..classify import mlp as _mlp


class MLPClassifier:
    """Class-balanced torch MLP.

    Parameters
    ----------
    classes : list of str
    hidden : tuple of int
        Hidden layer widths.
    steps : int
        Optimisation steps (each sees ``batch_per_class`` rows of every class).
    lr : float
    seed : int
    """

    def __init__(
        self,
        classes: list[str],
        *,
        hidden: tuple[int, ...] = (64, 32),
        steps: int = 1500,
        lr: float = 0.005,
        weight_decay: float = 1e-3,
        batch_per_class: int = 64,
        seed: int = 0,
    ) -> None:
        self.classes_ = list(classes)
        self.config = _mlp.MLPConfig(
            hidden=tuple(hidden),
            activation="tanh",
            optimizer="adam",
            lr=lr,
            weight_decay=weight_decay,
            steps=steps,
            batch_per_class=batch_per_class,
            seed=seed,
        )

    def _scale(self, X: np.ndarray) -> np.ndarray:
        return np.clip(2.0 * (np.asarray(X, dtype=np.float64) - self.lo_) / self.span_ - 1.0, -3.0, 3.0)

    def fit(self, X: np.ndarray, y: np.ndarray) -> MLPClassifier:
        """Train on the labelled rows (``y >= 0``)."""
        X = np.asarray(X, dtype=np.float64)
        y = np.asarray(y, dtype=np.int64)
        keep = y >= 0
        X, y = X[keep], y[keep]
        self.lo_ = np.percentile(X, 1, axis=0)
        hi = np.percentile(X, 99, axis=0)
        self.span_ = np.where(hi - self.lo_ > 1e-12, hi - self.lo_, 1.0)
        present = np.unique(y)
        self.present_ = present
        remap = np.full(len(self.classes_), -1, dtype=np.int64)
        remap[present] = np.arange(len(present))
        net = _mlp.train_network(
            self._scale(X),
            remap[y],
            len(present),
            self.config,
            class_names=[self.classes_[k] for k in present],
        )
        self.n_in_ = X.shape[1]
        self.state_ = _mlp.network_state(net)
        self._net = net
        return self

    def _network(self):
        if getattr(self, "_net", None) is None:
            self._net = _mlp.network_from_state(self.state_, self.n_in_, len(self.present_), self.config)
        return self._net

    def predict_proba(self, X: np.ndarray) -> np.ndarray:
        """(n, k) softmax posteriors; classes absent from training get probability 0."""
        p = _mlp.predict_proba(self._network(), self._scale(X)).astype(np.float64)
        out = np.zeros((p.shape[0], len(self.classes_)))
        out[:, self.present_] = p
        return out

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_net"] = None  # the weights travel as ``state_``; the module is rebuilt on first use
        return state
