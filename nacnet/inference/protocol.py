"""The lineage's rule from a network's prediction to a pose (paper Sec. 4.1).

The pose is recovered from E on the predicted inliers (outlier probability <
:data:`OUTLIER_PROB_THRESHOLD`), in the original (not denoised) normalized coordinates, with the
cheirality test of ``cv2.recoverPose`` (reimplemented batched and exactly in
:func:`nacnet.geometry.pose_from_essential`). A pair with fewer than ``min_inliers``
(:data:`MIN_INLIERS`) predicted inliers, a non-finite E or no inlier in front of both cameras
fails. :mod:`nacnet.eval.protocol` re-exports these names and adds the pose errors.
"""

from __future__ import annotations

import torch

from nacnet.geometry import pose_from_essential

__all__ = ["MIN_INLIERS", "OUTLIER_PROB_THRESHOLD", "pose_from_prediction"]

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
