"""The lineage's evaluation protocol: from a network's prediction to a pose and its errors.

The paper, Sec. 4.1 (mAP over the max of the rotation and translation errors): the pose is recovered from E on the predicted inliers (outlier probability
< 0.5), in the original (not denoised) coordinates, with the cheirality test of
``cv2.recoverPose`` (reimplemented batched and exactly in :func:`nacnet.geometry.pose_from_essential`;
the rule itself, :func:`pose_from_prediction`, is :mod:`nacnet.inference.protocol`'s).
A pair with fewer than ``min_inliers`` (5) predicted inliers, or a non-finite E, fails:
rotation error 180 deg, translation error 90 deg.
"""

from __future__ import annotations

import torch

from nacnet.geometry import pose_errors

# the pose rule lives in the inference layer (below eval and api); re-exported here
from nacnet.inference.protocol import MIN_INLIERS, OUTLIER_PROB_THRESHOLD, pose_from_prediction

__all__ = ["MIN_INLIERS", "OUTLIER_PROB_THRESHOLD", "evaluate_prediction", "pose_from_prediction"]


def evaluate_prediction(
    pred: dict[str, torch.Tensor],
    batch: dict[str, torch.Tensor],
    threshold: float = OUTLIER_PROB_THRESHOLD,
    min_inliers: int = MIN_INLIERS,
) -> dict[str, torch.Tensor]:
    """Pose errors of a model output ``pred`` on a collated ``batch`` (``x``, ``mask``, ``R``, ``t``).

    Returns ``err_R``, ``err_t`` ``(B,)`` degrees (180 / 90 on failure), ``success (B,)`` and
    ``inliers (B, N)`` (the predicted inlier mask, outlier probability < ``threshold``).
    """
    mask = batch.get("mask")
    inliers = pred["prob_outlier"] < threshold
    if mask is not None:
        inliers = inliers & mask
    x = batch["x"].to(pred["E"].device)
    out = pose_from_prediction(pred["E"], x, inliers, min_inliers)
    err_R, err_t = pose_errors(out["R"], out["t"], batch["R"].to(out["R"]), batch["t"].to(out["t"]))
    return {"err_R": err_R, "err_t": err_t, "success": out["success"], "inliers": inliers}
