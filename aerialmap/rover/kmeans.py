"""Semi-supervised k-means (seeded and constrained, after Basu, Banerjee and Mooney 2002).

Centroids are seeded from the labelled windows (``clusters_per_class`` centroids per class, from a k-means of
that class's labelled windows), then refined by Lloyd iterations over labelled *and* unlabelled windows:
labelled windows may only join a centroid of their own class, unlabelled windows join the nearest centroid.
Each centroid keeps the class it was seeded from, so the clustering is also a classifier. Features are
standardised with statistics of all training windows.

``predict_proba`` turns squared distances into posteriors with an isotropic Gaussian per centroid whose
variance
is the mean within-cluster squared distance per feature, i.e. a softmax of ``-d^2 / (2 sigma^2)`` summed over
a
class's centroids.
"""

from __future__ import annotations

import numpy as np
from scipy.special import logsumexp

from ..errors import LabelError
from ._threads import single_threaded


def _sqdist(X: np.ndarray, C: np.ndarray) -> np.ndarray:
    d = (X * X).sum(1)[:, None] - 2.0 * X @ C.T + (C * C).sum(1)[None, :]
    return np.maximum(d, 0.0)


class SemiSupervisedKMeans:
    """Seeded, constrained k-means classifier.

    Parameters
    ----------
    classes : list of str
        Class names; labels passed to :meth:`fit` index into it (``-1`` = unlabelled).
    clusters_per_class : int
        Centroids per class.
    max_iter : int
        Lloyd iterations after seeding.
    tol : float
        Stop when no centroid moves more than this (standardised units).
    seed : int
        Seed of the per-class seeding k-means.
    """

    def __init__(
        self,
        classes: list[str],
        *,
        clusters_per_class: int = 2,
        max_iter: int = 50,
        tol: float = 1e-4,
        seed: int = 0,
    ) -> None:
        self.classes_ = list(classes)
        self.clusters_per_class = int(clusters_per_class)
        self.max_iter = int(max_iter)
        self.tol = float(tol)
        self.seed = int(seed)

    # ------------------------------------------------------------------ fitting
    def _scale(self, X: np.ndarray) -> np.ndarray:
        return (np.asarray(X, dtype=np.float64) - self.mean_) / self.scale_

    def _seed(self, Z: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        from sklearn.cluster import KMeans

        cents, owner = [], []
        for k in range(len(self.classes_)):
            Zk = Z[y == k]
            if len(Zk) == 0:
                raise LabelError(
                    f"class '{self.classes_[k]}' has no labelled windows; semi-supervised "
                    f"k-means needs at least one labelled window per class"
                )
            m = min(self.clusters_per_class, len(np.unique(Zk, axis=0)))
            if m == 1:
                cents.append(Zk.mean(0, keepdims=True))
            else:
                km = KMeans(n_clusters=m, n_init=3, random_state=self.seed).fit(Zk)
                cents.append(km.cluster_centers_)
            owner.extend([k] * m)
        return np.concatenate(cents), np.asarray(owner, dtype=np.int64)

    @single_threaded
    def fit(self, X: np.ndarray, y: np.ndarray) -> SemiSupervisedKMeans:
        """Seed from the labelled rows (``y >= 0``) and refine over all rows.

        Parameters
        ----------
        X : (n, d) array
        y : (n,) int array
            Class index, or ``-1`` for unlabelled rows (used only in the refinement).
        """
        X = np.asarray(X, dtype=np.float64)
        y = np.asarray(y, dtype=np.int64)
        self.mean_ = X.mean(0)
        sd = X.std(0)
        self.scale_ = np.where(sd > 1e-12, sd, 1.0)
        Z = self._scale(X)
        C, owner = self._seed(Z, y)
        lab = y >= 0
        allowed = owner[None, :] == y[lab][:, None]  # (n_labelled, n_centroids)
        for it in range(self.max_iter):
            d = _sqdist(Z, C)
            dl = d[lab]
            dl[~allowed] = np.inf
            d[lab] = dl
            assign = np.argmin(d, axis=1)
            newC = C.copy()
            for j in range(len(C)):
                members = Z[assign == j]
                if len(members):
                    newC[j] = members.mean(0)
            shift = float(np.max(np.abs(newC - C))) if len(C) else 0.0
            C = newC
            self.n_iter_ = it + 1
            if shift <= self.tol:
                break
        self.centroids_ = C
        self.centroid_class_ = owner
        d = _sqdist(Z, C)
        dl = d[lab]
        dl[~allowed] = np.inf
        d[lab] = dl
        within = np.min(d, axis=1)
        self.sigma2_ = max(float(np.mean(within)) / Z.shape[1], 1e-6)
        return self

    # ------------------------------------------------------------------ prediction
    @single_threaded
    def log_likelihood(self, X: np.ndarray) -> np.ndarray:
        """(n, k) log-likelihood (up to a constant) of each class under its centroids' isotropic Gaussians."""
        d = _sqdist(self._scale(X), self.centroids_)
        logp = -d / (2.0 * self.sigma2_)
        out = np.full((logp.shape[0], len(self.classes_)), -np.inf)
        for k in range(len(self.classes_)):
            cols = self.centroid_class_ == k
            out[:, k] = logsumexp(logp[:, cols], axis=1) - np.log(cols.sum())
        return out

    def predict_proba(self, X: np.ndarray) -> np.ndarray:
        """(n, k) class posteriors (equal class priors)."""
        ll = self.log_likelihood(X)
        return np.exp(ll - logsumexp(ll, axis=1, keepdims=True))

    def predict_cluster(self, X: np.ndarray) -> np.ndarray:
        """Index of the nearest centroid of each row."""
        return np.argmin(_sqdist(self._scale(X), self.centroids_), axis=1)
