"""Accuracy figures shared by every evaluation (aerial and rover): confusion matrices, kappa, ROC."""

from __future__ import annotations

import numpy as np

from ..errors import InputError


def confusion_counts(truth: np.ndarray, pred: np.ndarray, n_classes: int) -> np.ndarray:
    """(k, k) counts, rows = truth, columns = prediction. Entries with truth < 0 are ignored;
    predictions < 0 (unclassified) are not counted in any column but still count against the row total
    through :func:`metrics_dict`'s ``unclassified`` figure."""
    truth = np.asarray(truth).ravel()
    pred = np.asarray(pred).ravel()
    if truth.shape != pred.shape:
        raise InputError(f"truth and prediction differ in size ({truth.size} vs {pred.size})")
    keep = (truth >= 0) & (truth < n_classes) & (pred >= 0) & (pred < n_classes)
    idx = truth[keep].astype(np.int64) * n_classes + pred[keep].astype(np.int64)
    return np.bincount(idx, minlength=n_classes * n_classes).reshape(n_classes, n_classes)


def kappa(counts: np.ndarray) -> float:
    """Cohen's kappa of a confusion count matrix."""
    counts = np.asarray(counts, dtype=np.float64)
    n = counts.sum()
    if n == 0:
        return float("nan")
    po = np.trace(counts) / n
    pe = float((counts.sum(0) * counts.sum(1)).sum()) / (n * n)
    return float((po - pe) / (1 - pe)) if pe < 1 else 1.0


def metrics_dict(truth: np.ndarray, pred: np.ndarray, class_names: list[str]) -> dict:
    """The metrics of ``metrics.json``.

    Keys: ``classes``, ``confusion_percent`` (rows = truth, %), ``confusion_counts``, ``per_class_accuracy``
    (name -> % of that class's test cells predicted as it; classes absent from the truth are omitted),
    ``overall_accuracy`` (%), ``mean_class_accuracy`` (mean over classes present in the truth), ``kappa``,
    ``test_cells`` and ``unclassified_percent`` (test cells left unclassified, which count as errors);
    ``per_class_precision`` (name -> % of the test cells predicted as that class that are that class; the
    accuracy above is the recall, and a class predicted far too often scores well on recall alone) and
    ``per_class_iou`` (true positives over true positives, false positives and misses, unclassified cells
    counting as misses), both over the classes present in the truth or the prediction, and ``mean_iou``;
    ``mean_iou_truth_classes`` is the mean IoU over the classes present in the truth only (a class predicted
    on a file whose truth lacks it lowers ``mean_iou`` by a zero, not this one).
    """
    k = len(class_names)
    truth = np.asarray(truth).ravel()
    pred = np.asarray(pred).ravel()
    valid_truth = (truth >= 0) & (truth < k)
    counts = confusion_counts(truth, pred, k)
    row_tot = np.bincount(truth[valid_truth].astype(np.int64), minlength=k).astype(np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        pct = 100.0 * counts / row_tot[:, None]
    pct[row_tot == 0] = np.nan
    present = row_tot > 0
    per_class = {class_names[i]: float(100.0 * counts[i, i] / row_tot[i]) for i in range(k) if present[i]}
    n = float(row_tot.sum())
    overall = float(100.0 * np.trace(counts) / n) if n else float("nan")
    mean_cls = float(np.mean(list(per_class.values()))) if per_class else float("nan")
    unclassified = float(100.0 * (n - counts.sum()) / n) if n else float("nan")
    tp = np.diag(counts).astype(np.float64)
    col_tot = counts.sum(0).astype(np.float64)
    seen = present | (col_tot > 0)
    precision = {class_names[i]: round(float(100.0 * tp[i] / col_tot[i]), 3) if col_tot[i] else 0.0
                 for i in range(k) if seen[i]}
    iou = {class_names[i]: round(float(100.0 * tp[i] / (row_tot[i] + col_tot[i] - tp[i])), 3)
           for i in range(k) if seen[i]}
    return {
        "classes": list(class_names),
        "confusion_percent": [[None if np.isnan(v) else round(float(v), 3) for v in row] for row in pct],
        "confusion_counts": counts.tolist(),
        "per_class_accuracy": {kk: round(v, 3) for kk, v in per_class.items()},
        "overall_accuracy": round(overall, 3),
        "mean_class_accuracy": round(mean_cls, 3),
        "kappa": round(kappa(counts), 4),
        "test_cells": int(n),
        "unclassified_percent": round(unclassified, 3),
        "per_class_precision": precision,
        "per_class_iou": iou,
        "mean_iou": round(float(np.mean(list(iou.values()))), 3) if iou else float("nan"),
        "mean_iou_truth_classes": round(float(np.mean([iou[class_names[i]] for i in range(k) if present[i]])), 3)
        if present.any() else float("nan"),
    }


def roc_curve(scores: np.ndarray, positive: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """One-vs-rest ROC: ``(false_positive_rate, true_positive_rate, auc)`` for scores of the positive class."""
    scores = np.asarray(scores, dtype=np.float64).ravel()
    positive = np.asarray(positive, dtype=bool).ravel()
    n_pos, n_neg = int(positive.sum()), int((~positive).sum())
    if n_pos == 0 or n_neg == 0:
        return np.array([0.0, 1.0]), np.array([0.0, 1.0]), float("nan")
    order = np.argsort(-scores, kind="mergesort")
    s, p = scores[order], positive[order]
    distinct = np.r_[np.nonzero(np.diff(s))[0], s.size - 1]
    tps = np.cumsum(p)[distinct]
    fps = (distinct + 1) - tps
    tpr = np.r_[0.0, tps / n_pos]
    fpr = np.r_[0.0, fps / n_neg]
    auc = float(np.sum(np.diff(fpr) * (tpr[1:] + tpr[:-1]) / 2.0))  # trapezoidal area
    return fpr, tpr, auc
