"""Per-pair check of a (pseudo-)ground-truth relative pose, independent of where it came from.

Used by ``nacnet prepare --from photos`` (:mod:`nacnet.data.photos`) to keep only the pairs of
an SfM reconstruction whose pose the two images confirm on their own, and by
``benchmarks/pose_check_calibration.py``, which chose the rule's thresholds on the shared sets
with true GT (``benchmarks/RESULTS.md``, section *Pseudo-GT check*).

The check of a pair with candidate pose ``T_0to1 = (R, t)`` and intrinsics ``K0, K1``:

1. SIFT matches of the two stored images (:func:`nacnet.data.matching.match_images`,
   :data:`CHECK_KEYPOINTS` keypoints, Lowe ratio < :data:`CHECK_RATIO`), not the
   reconstruction's own matches;
2. PoseLib's 5-point LO-RANSAC (:func:`nacnet.geometry.classical.estimate`, ``poselib``, threshold
   :data:`CHECK_THRESHOLD_PX` px, fixed seed) on them: the images' own pose;
3. agreement of the candidate with that estimate: rotation error ``err_R`` and translation
   direction error ``err_t`` (degrees, :func:`nacnet.geometry.pose.pose_errors`), and the
   *support ratio*: matches within :data:`SUPPORT_PX` px (Sampson distance in pixels) of the
   candidate's epipolar geometry over those of the estimate's.

A pair passes (:func:`passes`) when PoseLib found at least ``min_inliers`` inliers and the
support ratio is at least ``min_support_ratio`` (0.8); angle thresholds on ``err_R`` / ``err_t``
are optional and off by default. How well the default rule separates true GT poses from wrong
poses near them is measured in ``benchmarks/RESULTS.md`` (*Pseudo-GT check*). Coordinates:
pixels, OpenCV convention.
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass
from typing import Any

import cv2
import numpy as np
import torch

from nacnet.data.matching import match_images
from nacnet.geometry.classical import estimate
from nacnet.geometry.pose import pose_errors

CHECK_KEYPOINTS = 4000  # SIFT keypoints per image for the check (as the shared sets' verify.json)
CHECK_RATIO = 0.8  # Lowe ratio of the check's matches
CHECK_THRESHOLD_PX = 1.0  # PoseLib's max_epipolar_error
SUPPORT_PX = 1.0  # Sampson distance (px) under which a match supports a pose
CHECK_SEED = 0
MIN_CHECK_MATCHES = 20  # fewer ratio-test matches than this: the pair cannot be checked


@dataclass(frozen=True)
class CheckRule:
    """When a candidate pose agrees with the images (thresholds measured, see module docstring).

    ``min_support_ratio``: candidate's supporting matches / the RANSAC estimate's; ``max_err_R``:
    degrees between the candidate's and the estimate's rotation, ``max_err_t``: degrees between
    the translation directions (``None``: not checked, the default); ``min_inliers``: RANSAC
    inliers needed for the estimate to count as an independent measurement.
    """

    min_support_ratio: float = 0.8
    max_err_R: float | None = None
    max_err_t: float | None = None
    min_inliers: int = 30

    def __post_init__(self) -> None:
        if not 0.0 < self.min_support_ratio <= 2.0:
            raise ValueError(f"min_support_ratio: expected a number in (0, 2], got {self.min_support_ratio!r}")
        if self.max_err_R is not None and not self.max_err_R > 0:
            raise ValueError(f"max_err_R: expected a positive angle in degrees or None, got {self.max_err_R!r}")
        if self.max_err_t is not None and not self.max_err_t > 0:
            raise ValueError(f"max_err_t: expected a positive angle in degrees or None, got {self.max_err_t!r}")
        if self.min_inliers < 5:
            raise ValueError(f"min_inliers: expected at least 5 (five-point solver), got {self.min_inliers!r}")

    def describe(self) -> str:
        """One line stating the rule."""
        r = f", err_R <= {self.max_err_R:g} deg" if self.max_err_R is not None else ""
        t = f", err_t <= {self.max_err_t:g} deg" if self.max_err_t is not None else ""
        return (
            f"support ratio >= {self.min_support_ratio:g} (matches within {SUPPORT_PX:g} px of the pseudo-GT's "
            f"epipolar lines / of PoseLib's){r}{t}, PoseLib inliers >= {self.min_inliers}"
        )

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def fundamental(R: np.ndarray, t: np.ndarray, K0: np.ndarray, K1: np.ndarray) -> np.ndarray:
    """``F (3, 3) = K1^-T [t]x R K0^-1`` (x1^T F x0 = 0 for OpenCV-convention pixels)."""
    t = np.asarray(t, np.float64).reshape(3)
    return np.linalg.inv(K1).T @ _skew(t / np.linalg.norm(t)) @ np.asarray(R, np.float64) @ np.linalg.inv(K0)


def sampson_px(F: np.ndarray, kpts0: np.ndarray, kpts1: np.ndarray) -> np.ndarray:
    """Sampson distance ``(N,)`` in pixels of matches ``kpts0, kpts1 (N, 2)`` under ``F``."""
    x0 = np.concatenate([np.asarray(kpts0, np.float64), np.ones((len(kpts0), 1))], 1)
    x1 = np.concatenate([np.asarray(kpts1, np.float64), np.ones((len(kpts1), 1))], 1)
    Fx0 = x0 @ F.T
    Ftx1 = x1 @ F
    num = np.einsum("ij,ij->i", x1, Fx0)
    den = Fx0[:, 0] ** 2 + Fx0[:, 1] ** 2 + Ftx1[:, 0] ** 2 + Ftx1[:, 1] ** 2
    return np.abs(num) / np.sqrt(np.maximum(den, 1e-300))


def pose_angles(R: np.ndarray, t: np.ndarray, R_ref: np.ndarray, t_ref: np.ndarray) -> tuple[float, float]:
    """``(err_R, err_t)`` degrees between two relative poses (t direction folded to [0, 90])."""
    eR, et = pose_errors(
        torch.as_tensor(np.asarray(R, np.float64)),
        torch.as_tensor(np.asarray(t, np.float64)),
        torch.as_tensor(np.asarray(R_ref, np.float64)),
        torch.as_tensor(np.asarray(t_ref, np.float64)),
    )
    return float(eR), float(et)


def ratio_matches(
    path0: str | os.PathLike,
    path1: str | os.PathLike,
    *,
    cache_dir: str | os.PathLike | None = None,
    max_keypoints: int = CHECK_KEYPOINTS,
    ratio: float = CHECK_RATIO,
) -> tuple[np.ndarray, np.ndarray]:
    """Ratio-test SIFT matches ``(kpts0 (M, 2), kpts1 (M, 2))`` of two image files (pixels, cached)."""
    m = match_images(path0, path1, max_keypoints, max_size=None, cache_dir=cache_dir)
    keep = m["ratios"] < ratio
    return m["kpts0"][keep].astype(np.float64), m["kpts1"][keep].astype(np.float64)


def estimate_pose(
    kpts0: np.ndarray, kpts1: np.ndarray, K0: np.ndarray, K1: np.ndarray, seed: int = CHECK_SEED
) -> dict[str, Any]:
    """PoseLib 5-point LO-RANSAC at :data:`CHECK_THRESHOLD_PX`: ``{"success", "R", "t",
    "num_inliers", "reason"}`` (R, t: ``T_0to1``, unit t)."""
    if len(kpts0) < MIN_CHECK_MATCHES:
        return {
            "success": False,
            "R": None,
            "t": None,
            "num_inliers": 0,
            "reason": f"{len(kpts0)} ratio-test matches (< {MIN_CHECK_MATCHES})",
        }
    res = estimate("poselib", kpts0, kpts1, K0, K1, threshold_px=CHECK_THRESHOLD_PX, seed=seed)
    return {
        "success": bool(res["success"]),
        "R": res["R"],
        "t": res["t"],
        "num_inliers": int(res["num_inliers"]),
        "reason": res.get("reason") or "",
    }


def support(R: np.ndarray, t: np.ndarray, kpts0: np.ndarray, kpts1: np.ndarray, K0: np.ndarray, K1: np.ndarray) -> int:
    """Number of matches within :data:`SUPPORT_PX` px (Sampson) of the epipolar geometry of (R, t)."""
    if len(kpts0) == 0:
        return 0
    return int((sampson_px(fundamental(R, t, K0, K1), kpts0, kpts1) < SUPPORT_PX).sum())


def compare(
    R: np.ndarray,
    t: np.ndarray,
    est: dict[str, Any],
    kpts0: np.ndarray,
    kpts1: np.ndarray,
    K0: np.ndarray,
    K1: np.ndarray,
) -> dict[str, Any]:
    """Agreement numbers of a candidate pose ``(R, t)`` with a :func:`estimate_pose` result:
    ``err_R``, ``err_t`` (deg), ``support``, ``support_est``, ``support_ratio``, ``num_inliers``."""
    out: dict[str, Any] = {
        "matches": int(len(kpts0)),
        "num_inliers": int(est["num_inliers"]),
        "support": support(R, t, kpts0, kpts1, K0, K1),
    }
    if not est["success"]:
        out.update(err_R=None, err_t=None, support_est=0, support_ratio=None, reason=est["reason"] or "RANSAC failed")
        return out
    eR, et = pose_angles(R, t, est["R"], est["t"])
    s_est = support(est["R"], est["t"], kpts0, kpts1, K0, K1)
    out.update(err_R=eR, err_t=et, support_est=s_est, support_ratio=out["support"] / max(s_est, 1))
    return out


def passes(c: dict[str, Any], rule: CheckRule) -> tuple[bool, str]:
    """``(kept, reason)`` of a :func:`compare` result under ``rule`` (reason empty when kept)."""
    if c.get("err_R") is None:
        return False, f"no independent pose ({c.get('reason', 'RANSAC failed')})"
    if c["num_inliers"] < rule.min_inliers:
        return False, f"PoseLib found {c['num_inliers']} inliers (< {rule.min_inliers})"
    if c["support_ratio"] < rule.min_support_ratio:
        return False, f"support ratio {c['support_ratio']:.2f} < {rule.min_support_ratio:g}"
    if rule.max_err_R is not None and c["err_R"] > rule.max_err_R:
        return False, f"rotation differs from PoseLib's by {c['err_R']:.2f} deg (> {rule.max_err_R:g})"
    if rule.max_err_t is not None and c["err_t"] > rule.max_err_t:
        return False, f"translation direction differs from PoseLib's by {c['err_t']:.2f} deg (> {rule.max_err_t:g})"
    return True, ""


def perturb(
    R: np.ndarray,
    t: np.ndarray,
    rng: np.random.Generator,
    rot_deg: tuple[float, float] = (3.0, 10.0),
    trans_deg: tuple[float, float] = (5.0, 20.0),
) -> tuple[np.ndarray, np.ndarray]:
    """A wrong pose near ``(R, t)``: R rotated by an angle uniform in ``rot_deg`` about a random
    axis, the direction of t by one uniform in ``trans_deg`` (the shared sets' null test)."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    dR = cv2.Rodrigues(axis * np.deg2rad(rng.uniform(*rot_deg)))[0]
    t = np.asarray(t, np.float64).reshape(3)
    u = t / np.linalg.norm(t)
    perp = np.cross(u, rng.normal(size=3))
    perp /= np.linalg.norm(perp)
    a = np.deg2rad(rng.uniform(*trans_deg))
    return dR @ np.asarray(R, np.float64), (np.cos(a) * u + np.sin(a) * perp) * np.linalg.norm(t)


def null_test(
    pairs: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]],
    num_wrong: int = 40,
    seed: int = 0,
) -> dict[str, Any]:
    """The shared sets' null test: matches within 1 px of the (pseudo-)GT epipolar lines, summed
    over the pairs ``(R, t, kpts0, kpts1, K0, K1)``, against the same sum under ``num_wrong``
    perturbed poses per pair (:func:`perturb`). Passes when the GT count exceeds every wrong
    count and ``z >= 3``."""
    rng = np.random.default_rng(seed)
    gt = 0
    wrong = np.zeros(num_wrong)
    for R, t, k0, k1, K0, K1 in pairs:
        gt += support(R, t, k0, k1, K0, K1)
        for w in range(num_wrong):
            Rw, tw = perturb(R, t, rng)
            wrong[w] += support(Rw, tw, k0, k1, K0, K1)
    sd = float(wrong.std())
    z = (gt - float(wrong.mean())) / max(sd, 1e-9)
    ok = bool(gt > wrong.max() and z >= 3.0) if len(pairs) else False
    return {
        "gt_inliers": int(gt),
        "wrong_mean": round(float(wrong.mean()), 1),
        "wrong_sd": round(sd, 1),
        "wrong_max": int(wrong.max()) if num_wrong else 0,
        "z": round(float(z), 1),
        "passed": ok,
    }
