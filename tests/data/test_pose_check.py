"""The pose-check functions of :mod:`nacnet.data.pose_check` on their own (issue 27: before, only
through one 8-image ``nacnet prepare --from photos`` build).

References: OpenCV (the eight-point fundamental matrix of exact matches, ``cv2.sampsonDistance``)
and synthetic scenes built with numpy whose counts are known by construction.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from helpers import rotation_np

from nacnet.data import pose_check

K0 = np.array([[800.0, 0.0, 320.0], [0.0, 790.0, 240.0], [0.0, 0.0, 1.0]])
K1 = np.array([[950.0, 2.0, 300.0], [0.0, 940.0, 250.0], [0.0, 0.0, 1.0]])


def pixel_scene(n: int, seed: int):
    """``(R, t, kpts0, kpts1)``: n points in front of both cameras, exact pixel projections."""
    rng = np.random.default_rng(seed)
    R = rotation_np(rng, 20.0)
    t = rng.normal(size=3)
    t /= np.linalg.norm(t)
    X = np.column_stack([rng.uniform(-2, 2, n), rng.uniform(-1.5, 1.5, n), rng.uniform(4, 8, n)])
    X1 = X @ R.T + t
    h0, h1 = (X @ K0.T), (X1 @ K1.T)
    return R, t, h0[:, :2] / h0[:, 2:], h1[:, :2] / h1[:, 2:]


def sampson_cv(F: np.ndarray, k0: np.ndarray, k1: np.ndarray) -> np.ndarray:
    return np.sqrt([cv2.sampsonDistance(np.r_[a, 1.0][:, None], np.r_[b, 1.0][:, None], F) for a, b in zip(k0, k1)])


def test_fundamental_is_opencvs_eight_point_on_exact_matches():
    R, t, k0, k1 = pixel_scene(60, seed=1)
    F = pose_check.fundamental(R, 3.0 * t, K0, K1)  # the scale of t does not matter
    F_cv, _ = cv2.findFundamentalMat(k0, k1, cv2.FM_8POINT)
    F_n, F_cv_n = F / np.linalg.norm(F), F_cv / np.linalg.norm(F_cv)
    assert min(np.abs(F_n - F_cv_n).max(), np.abs(F_n + F_cv_n).max()) < 1e-6
    assert np.linalg.matrix_rank(F, tol=1e-9 * np.linalg.norm(F)) == 2
    x0, x1 = np.c_[k0, np.ones(60)], np.c_[k1, np.ones(60)]
    assert np.abs(np.einsum("ij,jk,ik->i", x1, F_n, x0)).max() < 1e-9  # x1^T F x0 = 0


def test_support_counts_matches_within_one_pixel():
    """100 exact matches, 30 moved 0.5 px and 40 moved 5 px off their epipolar line in view 1:
    support = 130, the count of OpenCV's Sampson distances under 1 px."""
    R, t, k0, k1 = pixel_scene(170, seed=2)
    F = pose_check.fundamental(R, t, K0, K1)
    line = np.c_[k0, np.ones(170)] @ F.T  # epipolar lines in view 1
    normal = line[:, :2] / np.linalg.norm(line[:, :2], axis=1, keepdims=True)
    k1 = k1.copy()
    k1[100:130] += 0.5 * normal[100:130]
    k1[130:] += 5.0 * normal[130:]
    ref = sampson_cv(F, k0, k1)
    assert (ref[:100] < 1e-6).all() and (ref[100:130] < 1.0).all() and (ref[130:] > 1.0).all()
    assert pose_check.support(R, t, k0, k1, K0, K1) == 130 == int((ref < pose_check.SUPPORT_PX).sum())
    np.testing.assert_allclose(pose_check.sampson_px(F, k0, k1), ref, rtol=1e-9, atol=1e-12)
    assert pose_check.support(R, t, k0[:0], k1[:0], K0, K1) == 0


def test_null_test_passes_on_the_true_pose_and_fails_on_noise():
    pairs = [pixel_scene(80, seed=s) for s in (3, 4, 5)]
    exact = [(R, t, k0, k1, K0, K1) for R, t, k0, k1 in pairs]
    out = pose_check.null_test(exact, num_wrong=20, seed=0)
    # every match supports its true pose; a pose 3-10 deg / 5-20 deg off keeps few of them
    assert out["gt_inliers"] == 240 and out["wrong_max"] < 240 and out["z"] >= 3.0 and out["passed"] is True
    assert out["wrong_mean"] < 0.5 * 240
    # the same matches under wrong "ground truth" poses: the test cannot pass
    rng = np.random.default_rng(7)
    wrong = [(rotation_np(rng, 40.0), rng.normal(size=3), k0, k1, K0, K1) for _, _, k0, k1 in pairs]
    bad = pose_check.null_test(wrong, num_wrong=20, seed=0)
    assert bad["passed"] is False and bad["gt_inliers"] < 240
    empty = pose_check.null_test([], num_wrong=5)
    assert empty["passed"] is False and empty["gt_inliers"] == 0


def test_compare_and_passes_against_a_known_estimate():
    R, t, k0, k1 = pixel_scene(120, seed=6)
    est = {"success": True, "R": R, "t": t, "num_inliers": 120, "reason": ""}
    c = pose_check.compare(R, t, est, k0, k1, K0, K1)
    assert c["support"] == c["support_est"] == 120 and c["support_ratio"] == 1.0
    assert c["err_R"] < 1e-6 and c["err_t"] < 1e-6
    assert pose_check.passes(c, pose_check.CheckRule()) == (True, "")
    # a wrong candidate (4 deg off): its support ratio and angles say so
    Rw = cv2.Rodrigues(np.array([0.0, np.deg2rad(4.0), 0.0]))[0] @ R
    cw = pose_check.compare(Rw, t, est, k0, k1, K0, K1)
    assert cw["err_R"] == pytest.approx(4.0, abs=1e-9) and cw["support"] < 0.8 * 120
    kept, why = pose_check.passes(cw, pose_check.CheckRule())
    assert not kept and why == f"support ratio {cw['support_ratio']:.2f} < 0.8"
    kept, why = pose_check.passes(dict(c, err_R=4.0), pose_check.CheckRule(max_err_R=2.0))
    assert not kept and why == "rotation differs from PoseLib's by 4.00 deg (> 2)"
    kept, why = pose_check.passes(dict(c, num_inliers=12), pose_check.CheckRule())
    assert not kept and why == "PoseLib found 12 inliers (< 30)"
    failed = pose_check.compare(
        R, t, {"success": False, "R": None, "t": None, "num_inliers": 0, "reason": "x"}, k0, k1, K0, K1
    )
    assert failed["support"] == 120 and pose_check.passes(failed, pose_check.CheckRule()) == (
        False,
        "no independent pose (x)",
    )


def test_too_few_matches_for_an_estimate():
    out = pose_check.estimate_pose(np.zeros((19, 2)), np.zeros((19, 2)), K0, K1)
    assert out == {"success": False, "R": None, "t": None, "num_inliers": 0, "reason": "19 ratio-test matches (< 20)"}


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"min_support_ratio": 0.0}, "min_support_ratio"),
        ({"max_err_R": -1.0}, "max_err_R"),
        ({"max_err_t": 0.0}, "max_err_t"),
        ({"min_inliers": 4}, "min_inliers: expected at least 5"),
    ],
)
def test_check_rule_rejects_bad_values(kwargs, match):
    with pytest.raises(ValueError, match=match):
        pose_check.CheckRule(**kwargs)
