"""Per-pair quality score of a RANSAC-free pose (beyond the paper; issue 26).

``quality`` in ``[0, 1]`` is a small logistic model of signals the pipeline already has, all
computed on the pose that is returned (the refined one, :mod:`nacnet.refine`, else the linear
one):

- ``support_ratio``: matches among *all* of the pair's matches within :data:`SUPPORT_PX`
  (1 px) Sampson distance of the returned E, divided by the predicted inliers (outlier
  probability < 0.5), clipped to ``[0, 2]``;
- ``log_support``: ``log(1 + support)``;
- ``block_angle``: angle (degrees) between the last two NAC blocks' E as 9-vectors (sign
  invariant, ``arccos |<E_a, E_b>| / (|E_a| |E_b|)``): blocks that disagree are unsure;
- ``log_neff``: ``log`` of the effective number of matches ``1 / sum w^2`` of the eight-point
  weights (a pose resting on ~10 matches is fragile);
- ``cheirality``: share of the predicted inliers in front of both cameras under the linear pose;
- ``inlier_mass``: mean inlier probability over the matches the network saw;
- ``refine_shift``: how far the refinement moved the pose (degrees, the larger of the rotation
  angle and the translation-direction angle; 0 when not refined).

Calibration: :data:`WEIGHTS` / :data:`BIAS` fitted by ``benchmarks/quality_fit.py`` on the
**training scenes only** (``instantngp_fox``, ``lund_door``, ``strecha_herzjesusp25``,
``astrovision_vesta``, ``ethiopianhead``: 889 pairs, SIFT-2000, the shipped ``nacnet-cpu-v5``,
the default refinement, no degeneracy checks): a logistic regression of "error < 5 deg"
(825 poses) against "error > 20 deg" (46 poses; pairs in between are left out), class-balanced
(both classes weigh half: the network was trained on these scenes, so they have few wrong
poses), ridge 1 on standardized features. So ``quality`` reads as the probability that the pose
is within 5 deg rather than more than 20 deg off, at even prior odds. The operating point
:data:`QUALITY_MIN` is the largest 0.05 step that keeps at least 95 % of the training poses
within 5 deg. The validation scenes (``strecha_castlep30``, ``middlebury_dino``,
``sceaux_castle``, ``bundler_kermit``, never trained on) were only scored: there, among the
poses with ``quality >= QUALITY_MIN``, 1.2 % are more than 20 deg off, and 86 % of the poses
within 5 deg pass (benchmarks/RESULTS.md, "Issue 26", with the API's checks and per mode).
"""

from __future__ import annotations

import torch

from nacnet.geometry import rotation_angle
from nacnet.refine import NOMINAL_FOCAL_PX, SUPPORT_PX, support_counts

__all__ = ["FEATURES", "WEIGHTS", "BIAS", "QUALITY_MIN", "quality_features", "quality_score", "e_angle"]

FEATURES = ("support_ratio", "log_support", "block_angle", "log_neff", "cheirality", "inlier_mass", "refine_shift")
# fitted by benchmarks/quality_fit.py on the training scenes (standardized features folded in)
WEIGHTS = (6.01595, 2.70977, 0.0719976, -1.1281, 13.717, 11.5744, -0.100915)
BIAS = -31.1352
QUALITY_MIN = 0.55


def e_angle(Ea: torch.Tensor, Eb: torch.Tensor) -> torch.Tensor:
    """Angle in degrees between ``(B, 3, 3)`` matrices as 9-vectors, sign invariant, ``(B,)``
    (180 / 2 = 90 where either is not finite or zero)."""
    a, b = Ea.flatten(1).double(), Eb.flatten(1).double()
    fin = torch.isfinite(a).all(1) & torch.isfinite(b).all(1)
    a = torch.where(fin[:, None], a, torch.zeros_like(a))
    b = torch.where(fin[:, None], b, torch.zeros_like(b))
    den = a.norm(dim=1) * b.norm(dim=1)
    c = ((a * b).sum(1).abs() / den.clamp_min(1e-300)).clamp(0.0, 1.0)
    ang = torch.rad2deg(torch.arccos(c))
    return torch.where(fin & (den > 0), ang, torch.full_like(ang, 90.0))


def _pose_shift(R0: torch.Tensor, t0: torch.Tensor, R1: torch.Tensor, t1: torch.Tensor) -> torch.Tensor:
    """Larger of the rotation angle of ``R1 R0^T`` and the angle between the t directions (deg)."""
    rot = rotation_angle(R1 @ R0.transpose(-1, -2))
    c = ((t0 * t1).sum(-1).abs() / (t0.norm(dim=-1) * t1.norm(dim=-1)).clamp_min(1e-300)).clamp(0.0, 1.0)
    return torch.maximum(rot, torch.rad2deg(torch.arccos(c)))


def quality_features(
    x: torch.Tensor,
    mask: torch.Tensor,
    sampled: torch.Tensor,
    num_inliers: torch.Tensor,
    num_cheirality: torch.Tensor,
    scores: torch.Tensor,
    confidence: torch.Tensor,
    E: torch.Tensor,
    E_last: torch.Tensor,
    E_prev: torch.Tensor,
    R_linear: torch.Tensor,
    t_linear: torch.Tensor,
    R: torch.Tensor,
    t: torch.Tensor,
    focal: torch.Tensor | None = None,
) -> dict[str, torch.Tensor]:
    """The signals of the module docstring, each ``(B,)`` float64.

    Args:
        x: ``(B, N, 4)`` original normalized matches; mask: ``(B, N)`` real matches;
            sampled: ``(B, N)`` the matches the network saw.
        num_inliers, num_cheirality: ``(B,)`` predicted inliers (of the sampled matches) and
            those in front of both cameras under the linear pose.
        scores, confidence: ``(B, N)`` inlier probability and eight-point weights.
        E: ``(B, 3, 3)`` the returned E (NaN where there is no pose); E_last, E_prev: the last
            and the previous NAC block's E.
        R_linear, t_linear, R, t: the linear and the returned pose (T_0to1).
        focal: ``(B,)`` mean focal length in pixels (None: :data:`nacnet.refine.NOMINAL_FOCAL_PX`).
    """
    B = x.shape[0]
    dev = x.device
    f = (
        focal.double().to(dev)
        if focal is not None
        else torch.full((B,), NOMINAL_FOCAL_PX, dtype=torch.float64, device=dev)
    )
    sup = support_counts(E.double(), x.double(), mask, SUPPORT_PX / f).double()
    n_in = num_inliers.double().to(dev)
    w = confidence.double()
    s2 = (w * w).sum(1)
    neff = torch.where(s2 > 0, 1.0 / s2.clamp_min(1e-300), torch.zeros_like(s2))
    n_s = sampled.sum(1).double().clamp_min(1.0)
    shift = _pose_shift(R_linear.double(), t_linear.double(), R.double(), t.double())
    shift = torch.where(torch.isfinite(shift), shift, torch.zeros_like(shift))
    return {
        "support_ratio": (sup / n_in.clamp_min(1.0)).clamp(0.0, 2.0),
        "log_support": torch.log1p(sup),
        "block_angle": e_angle(E_last, E_prev),
        "log_neff": torch.log1p(neff),
        "cheirality": num_cheirality.double().to(dev) / n_in.clamp_min(1.0),
        "inlier_mass": torch.where(sampled, scores.double(), torch.zeros_like(w)).sum(1) / n_s,
        "refine_shift": shift,
    }


def quality_score(features: dict[str, torch.Tensor], has_pose: torch.Tensor) -> torch.Tensor:
    """``quality (B,)`` in ``[0, 1]``: ``sigmoid(WEIGHTS . features + BIAS)``; 0 where
    ``has_pose`` is False."""
    z = torch.full_like(features[FEATURES[0]], float(BIAS))
    for name, wgt in zip(FEATURES, WEIGHTS):
        v = features[name]
        z = z + float(wgt) * torch.where(torch.isfinite(v), v, torch.zeros_like(v))
    q = torch.sigmoid(z)
    return torch.where(has_pose, q, torch.zeros_like(q))
