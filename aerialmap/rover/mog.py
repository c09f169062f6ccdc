"""Mixture-of-Gaussians classifier: one Gaussian mixture per class fitted by EM, maximum-likelihood decision.

Each class's density is a Gaussian mixture whose number of modes (3 to 5 by default) is chosen by the Bayesian
information criterion; the posterior of a row is its class likelihood times the class prior, normalised.
Features
are standardised with the training statistics (kept in the model, not re-fitted on new data).
"""

from __future__ import annotations

import numpy as np
from scipy.special import logsumexp

from ..errors import LabelError
from ._threads import single_threaded


class MoGClassifier:
    """Per-class Gaussian mixtures (scikit-learn EM).

    Parameters
    ----------
    classes : list of str
        Class names; labels index into it.
    components : tuple of int
        Candidate numbers of modes; the one with the lowest BIC is kept per class (capped so that every mode
        has
        enough training rows).
    covariance : {"full", "diag"}
        Covariance type of the modes; ``"full"`` falls back to ``"diag"`` for a class with fewer than
        ``5 * d`` rows per mode, unless ``diag_fallback`` is False.
    reg_covar : float
        Added to the covariance diagonals (standardised units).
    priors : {"equal", "empirical"}
        Class priors of the decision; ``"equal"`` is the maximum-likelihood rule.
    seed : int
    """

    def __init__(
        self,
        classes: list[str],
        *,
        components: tuple[int, ...] = (3, 4, 5),
        covariance: str = "full",
        reg_covar: float = 1e-2,
        priors: str = "equal",
        diag_fallback: bool = True,
        seed: int = 0,
    ) -> None:
        self.classes_ = list(classes)
        self.components = tuple(int(c) for c in components)
        self.covariance = covariance
        self.reg_covar = float(reg_covar)
        self.priors = priors
        self.diag_fallback = bool(diag_fallback)
        self.seed = int(seed)

    @single_threaded
    def fit(self, X: np.ndarray, y: np.ndarray) -> MoGClassifier:
        """Fit one mixture per class on the rows labelled with it (rows with ``y < 0`` are ignored)."""
        from sklearn.mixture import GaussianMixture

        X = np.asarray(X, dtype=np.float64)
        y = np.asarray(y, dtype=np.int64)
        keep = y >= 0
        X, y = X[keep], y[keep]
        self.mean_ = X.mean(0)
        sd = X.std(0)
        self.scale_ = np.where(sd > 1e-12, sd, 1.0)
        Z = (X - self.mean_) / self.scale_
        d = Z.shape[1]
        self.models_ = []
        counts = np.bincount(y, minlength=len(self.classes_))
        for k, name in enumerate(self.classes_):
            Zk = Z[y == k]
            if len(Zk) < 2:
                raise LabelError(
                    f"class '{name}' has {len(Zk)} training rows; a mixture of Gaussians "
                    f"needs at least 2 (label more of it or drop the class)"
                )
            best, best_bic = None, np.inf
            for m in self.components:
                m_eff = max(1, min(m, len(Zk) // 10))  # at least 10 rows per mode
                cov = self.covariance
                if cov == "full" and self.diag_fallback and len(Zk) < 5 * d * m_eff:
                    cov = "diag"
                gm = GaussianMixture(
                    n_components=m_eff,
                    covariance_type=cov,
                    reg_covar=self.reg_covar,
                    random_state=self.seed,
                    max_iter=200,
                    n_init=1,
                ).fit(Zk)
                bic = gm.bic(Zk)
                if bic < best_bic:
                    best, best_bic = gm, bic
            self.models_.append(best)
        if self.priors == "empirical":
            self.log_prior_ = np.log(counts / counts.sum())
        else:
            self.log_prior_ = np.full(len(self.classes_), -np.log(len(self.classes_)))
        return self

    @single_threaded
    def log_likelihood(self, X: np.ndarray) -> np.ndarray:
        """(n, k) log-density of each row under each class's mixture."""
        Z = (np.asarray(X, dtype=np.float64) - self.mean_) / self.scale_
        return np.stack([m.score_samples(Z) for m in self.models_], axis=1)

    def predict_proba(self, X: np.ndarray) -> np.ndarray:
        """(n, k) class posteriors."""
        lp = self.log_likelihood(X) + self.log_prior_
        return np.exp(lp - logsumexp(lp, axis=1, keepdims=True))
