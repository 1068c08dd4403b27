"""Validation during training: the lineage's protocol (:mod:`nacnet.eval.protocol`) on batches.

For every validation pair: a forward pass (``torch.inference_mode``), the pose from the
predicted E on the predicted inliers (outlier probability < 0.5, original coordinates), the
pair error ``max(err_R, err_t)`` (degrees; 180 on failure), and the classification scores
against the OTM labels (paper Sec. 4.1). Metrics (fractions in [0, 1]):

- ``mAP@5``, ``mAP@10``, ``mAP@20`` (OANet, :func:`nacnet.eval.metrics.pose_map`);
- ``AUC@5``, ``AUC@10``, ``AUC@20`` (SuperGlue, :func:`nacnet.eval.metrics.pose_auc`);
- ``precision``, ``recall``, ``f1`` (per pair, averaged; 0 when fewer than 4 predicted inliers);
- ``outlier_confidence``: the share of the weighted eight-point's confidence that lies on GT
  outliers (the sum of the last block's ``confidence`` over them; per pair, averaged). The
  solver needs it near 0: it is what a wrong match contributes to the DLT;
- ``effective_matches``: ``1 / sum_i C_i^2``, the number of matches the confidence effectively
  spreads over (per pair, averaged). The weighted DLT averages noise over them: few (tens) means
  an E from a handful of noisy, often clustered matches even when they are all inliers;
- ``median_error`` (degrees), ``num_pairs``;

over all validation pairs (plain keys) and per source (``<source>/mAP@5``, ...).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from nacnet.data.sample import to_device
from nacnet.eval.metrics import classification_scores, pose_auc, pose_error, pose_map
from nacnet.eval.protocol import evaluate_prediction


def _metrics(errors: np.ndarray, cls: list[dict[str, float]]) -> dict[str, float]:
    out: dict[str, float] = {}
    out.update(pose_map(errors))
    out.update(pose_auc(errors))
    for k in ("precision", "recall", "f1", "outlier_confidence", "effective_matches"):
        out[k] = float(np.mean([c[k] for c in cls])) if cls else 0.0
    out["median_error"] = float(np.median(errors)) if len(errors) else 180.0
    out["num_pairs"] = float(len(errors))
    return out


@torch.inference_mode()
def predict_batches(
    model: torch.nn.Module, batches: Sequence[dict[str, Any]], device: torch.device
) -> list[dict[str, Any]]:
    """Per pair: ``name``, ``source``, ``error`` (deg), ``err_R``, ``err_t``, ``precision``,
    ``recall``, ``f1``, ``num_inliers``, ``outlier_confidence``, ``effective_matches``."""
    was_training = model.training
    model.eval()
    rows: list[dict[str, Any]] = []
    try:
        for batch in batches:
            b = to_device(batch, device)
            pred = model(b)
            ev = evaluate_prediction(pred, b)
            err = pose_error(ev["err_R"].cpu().numpy(), ev["err_t"].cpu().numpy())
            inl = ev["inliers"].cpu().numpy()
            labels = batch["labels"].numpy()
            conf = pred["confidence"].double().cpu().numpy()
            for i, n in enumerate(batch["num_matches"].tolist()):
                c = classification_scores(inl[i, :n], labels[i, :n])
                rows.append(
                    {
                        "name": batch["name"][i],
                        "source": batch["source"][i],
                        "error": float(err[i]),
                        "err_R": float(ev["err_R"][i]),
                        "err_t": float(ev["err_t"][i]),
                        "num_inliers": int(inl[i, :n].sum()),
                        "outlier_confidence": float(conf[i, :n][~labels[i, :n].astype(bool)].sum()),
                        "effective_matches": float(1.0 / max(float((conf[i, :n] ** 2).sum()), 1e-300)),
                        **c,
                    }
                )
    finally:
        model.train(was_training)
    return rows


def summarize(rows: Sequence[dict[str, Any]]) -> dict[str, float]:
    """Metrics (see the module docstring) of per-pair rows from :func:`predict_batches`."""
    out = _metrics(np.array([r["error"] for r in rows]), list(rows))
    for src in sorted({r["source"] for r in rows}):
        sub = [r for r in rows if r["source"] == src]
        for k, v in _metrics(np.array([r["error"] for r in sub]), sub).items():
            out[f"{src}/{k}"] = v
    return out


def validate(model: torch.nn.Module, batches: Sequence[dict[str, Any]], device: torch.device) -> dict[str, float]:
    """Validation metrics of ``model`` on collated ``batches`` (from
    :func:`nacnet.data.sources.build_val_batches`)."""
    return summarize(predict_batches(model, batches, device))
