"""Evaluation metrics of the lineage (OANet mAP, SuperGlue AUC, per-pair classification).

All functions take numpy arrays (or anything ``np.asarray`` accepts) and return floats in
[0, 1] (multiply by 100 for the papers' percentages).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def pose_error(err_R: Sequence[float], err_t: Sequence[float]) -> np.ndarray:
    """Pair error ``max(err_R, err_t)`` in degrees; non-finite values become 180 (failure)."""
    e = np.maximum(np.asarray(err_R, dtype=np.float64), np.asarray(err_t, dtype=np.float64))
    return np.where(np.isfinite(e), e, 180.0)


def pose_map(errors: Sequence[float], thresholds: Sequence[int] = (5, 10, 20)) -> dict[str, float]:
    """OANet-style mAP of pose errors (degrees, one per pair).

    ``acc_k`` = fraction of *all* pairs with error ``< 5 k`` degrees; mAP@T is the mean of
    ``acc_1 .. acc_{T/5}`` (so mAP@5 = acc_1, mAP@10 = mean(acc_1, acc_2), mAP@20 = mean(acc_1..4)).
    Failures (NaN) count as errors above every threshold.

    Returns ``{"mAP@5": ..., "mAP@10": ..., "mAP@20": ...}``.
    """
    e = np.asarray(errors, dtype=np.float64).reshape(-1)
    out = {}
    for T in thresholds:
        if T % 5 != 0 or T <= 0:
            raise ValueError(f"pose_map: thresholds must be positive multiples of 5, got {T}")
        if len(e) == 0:
            out[f"mAP@{T}"] = 0.0
            continue
        accs = [np.mean(np.nan_to_num(e, nan=np.inf) < 5 * k) for k in range(1, T // 5 + 1)]
        out[f"mAP@{T}"] = float(np.mean(accs))
    return out


def pose_auc(errors: Sequence[float], thresholds: Sequence[float] = (5, 10, 20)) -> dict[str, float]:
    """SuperGlue-style AUC: area under the recall-vs-error curve up to T, divided by T.

    Recall at error ``e`` is the fraction of all pairs with error <= e (a step curve through
    the sorted errors, linearly interpolated as SuperGlue's ``np.trapz``). Returns
    ``{"AUC@5": ..., "AUC@10": ..., "AUC@20": ...}``.
    """
    e = np.sort(np.nan_to_num(np.asarray(errors, dtype=np.float64).reshape(-1), nan=np.inf))
    out = {}
    n = len(e)
    for T in thresholds:
        if n == 0:
            out[f"AUC@{T:g}"] = 0.0
            continue
        recall = np.arange(1, n + 1) / n
        xs = np.concatenate([[0.0], e])
        ys = np.concatenate([[0.0], recall])
        k = int(np.searchsorted(xs, T))  # points with error < T
        xs_t = np.concatenate([xs[:k], [T]])
        ys_t = np.concatenate([ys[:k], [ys[k - 1]]])
        area = float(np.sum(0.5 * (ys_t[1:] + ys_t[:-1]) * np.diff(xs_t)))
        out[f"AUC@{T:g}"] = area / T
    return out


def classification_scores(pred_inliers: np.ndarray, labels: np.ndarray, min_predicted: int = 4) -> dict[str, float]:
    """Precision, recall and F1 of one pair's predicted inlier mask against GT labels.

    All three are 0 when fewer than ``min_predicted`` matches are predicted inliers (the protocol, docs/benchmark.md).
    """
    p = np.asarray(pred_inliers, dtype=bool).reshape(-1)
    y = np.asarray(labels, dtype=bool).reshape(-1)
    if p.shape != y.shape:
        raise ValueError(f"classification_scores: mask shape {p.shape} != labels shape {y.shape}")
    if p.sum() < min_predicted:
        return {"precision": 0.0, "recall": 0.0, "f1": 0.0}
    tp = float(np.sum(p & y))
    precision = tp / max(float(p.sum()), 1.0)
    recall = tp / max(float(y.sum()), 1.0) if y.sum() > 0 else 0.0
    f1 = 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
    return {"precision": precision, "recall": recall, "f1": f1}


def mean_classification_scores(
    preds: Sequence[np.ndarray], labels: Sequence[np.ndarray], min_predicted: int = 4
) -> dict[str, float]:
    """Per-pair precision/recall/F1 (:func:`classification_scores`) averaged over pairs."""
    if len(preds) != len(labels):
        raise ValueError("mean_classification_scores: need as many predictions as label arrays")
    if len(preds) == 0:
        return {"precision": 0.0, "recall": 0.0, "f1": 0.0}
    rows = [classification_scores(p, y, min_predicted) for p, y in zip(preds, labels)]
    return {k: float(np.mean([r[k] for r in rows])) for k in ("precision", "recall", "f1")}
