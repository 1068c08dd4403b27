"""The lineage's evaluation protocol: from a network's prediction to a pose and its errors.

The paper, Sec. 4.1 (mAP over the max of the rotation and translation errors): the pose is recovered from E on the predicted inliers (outlier probability
< 0.5), in the original (not denoised) coordinates, with the cheirality test of
``cv2.recoverPose`` (reimplemented batched and exactly in :func:`nacnet.geometry.pose_from_essential`).
A pair with fewer than ``min_inliers`` (5) predicted inliers, or a non-finite E, fails:
rotation error 180 deg, translation error 90 deg.
"""

from __future__ import annotations

import torch

from nacnet.geometry import pose_errors, pose_from_essential

OUTLIER_PROB_THRESHOLD = 0.5
MIN_INLIERS = 5


def pose_from_prediction(
    E: torch.Tensor,
    x: torch.Tensor,
    inliers: torch.Tensor,
    min_inliers: int = MIN_INLIERS,
) -> dict[str, torch.Tensor]:
    """Relative pose from a predicted E and inlier mask (batched).

    Args:
        E: ``(B, 3, 3)`` predicted essential matrix.
        x: ``(B, N, 4)`` original normalized matches (view 0 first).
        inliers: ``(B, N)`` bool predicted inliers (False on padding).
        min_inliers: fewer predicted inliers than this is a failure.
    Returns:
        dict with ``R (B, 3, 3)``, ``t (B, 3)`` unit (``T_0to1``), ``success (B,)`` bool,
        ``num_inliers (B,)``, ``num_cheirality (B,)`` (inliers in front of both cameras),
        ``cheirality (B, N)`` bool. R and t are NaN where ``success`` is False.
    """
    n_in = inliers.sum(-1)
    R, t, good, n_good = pose_from_essential(E, x, inliers)
    finite = torch.isfinite(E).all(-1).all(-1) & torch.isfinite(R).all(-1).all(-1) & torch.isfinite(t).all(-1)
    success = (n_in >= min_inliers) & finite & (n_good > 0)
    nan = torch.full_like(R, float("nan"))
    R = torch.where(success[:, None, None], R, nan)
    t = torch.where(success[:, None], t, torch.full_like(t, float("nan")))
    return {"R": R, "t": t, "success": success, "num_inliers": n_in, "num_cheirality": n_good, "cheirality": good}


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
