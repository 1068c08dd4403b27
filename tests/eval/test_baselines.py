"""Tests of nacnet.eval.baselines: the classical robust estimators behind one interface.

References are independent of the code under test: a synthetic scene with a known pose
(numpy), closed-form threshold conversion and OpenCV's own Sampson-error definition.
"""

from __future__ import annotations

import sys

import cv2
import numpy as np
import pytest

from nacnet.eval import baselines as B

OPENCV_METHODS = [m for m in B.METHODS if m.startswith("opencv-")]

try:  # poselib is an optional dependency: its tests are skipped when it is missing
    import poselib  # noqa: F401

    HAS_POSELIB = True
except ImportError:
    HAS_POSELIB = False

needs_poselib = pytest.mark.skipif(not HAS_POSELIB, reason="poselib not installed")
ALL_METHODS = [pytest.param(m, marks=needs_poselib) if m == "poselib" else m for m in B.METHODS]


# ----------------------------------------------------------------------------------------------
# Synthetic scene


def _rotation(axis, deg):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    a = np.deg2rad(deg)
    Kx = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(a) * Kx + (1 - np.cos(a)) * Kx @ Kx  # Rodrigues


def _project(K, X):
    x = X @ K.T
    return x[:, :2] / x[:, 2:]


def make_scene(n=300, noise_px=0.3, outlier_ratio=0.3, seed=0):
    """Random 3D points seen by two pinhole cameras with known T_0to1 (X1 = R X0 + t).

    Returns kpts0, kpts1 (n, 2) pixels (noisy; the first ``outlier_ratio * n`` matches have a
    uniformly random kpts1), K0, K1, R, t (unit) and the (n,) bool GT inlier labels.
    """
    rng = np.random.default_rng(seed)
    K0 = np.array([[800.0, 0, 319.5], [0, 790.0, 239.5], [0, 0, 1]])
    K1 = np.array([[700.0, 0, 331.0], [0, 710.0, 251.0], [0, 0, 1]])
    R = _rotation([0.3, 1.0, 0.1], 12.0)
    t = np.array([-1.0, 0.15, 0.25])
    t /= np.linalg.norm(t)
    size = np.array([640.0, 480.0])
    X0 = np.c_[rng.uniform(-3, 3, 5 * n), rng.uniform(-2, 2, 5 * n), rng.uniform(4, 9, 5 * n)]
    X1 = X0 @ R.T + t
    k0, k1 = _project(K0, X0), _project(K1, X1)
    visible = (X1[:, 2] > 0) & np.all((k0 >= 0) & (k0 < size), 1) & np.all((k1 >= 0) & (k1 < size), 1)
    k0, k1 = k0[visible][:n], k1[visible][:n]
    assert len(k0) == n
    k0 = k0 + rng.normal(0, noise_px, k0.shape)
    k1 = k1 + rng.normal(0, noise_px, k1.shape)
    n_out = int(round(outlier_ratio * n))
    k1[:n_out] = rng.uniform(0, 1, (n_out, 2)) * size
    labels = np.ones(n, bool)
    labels[:n_out] = False
    return k0, k1, K0, K1, R, t, labels


def rotation_error_deg(R, R_gt):
    return np.degrees(np.arccos(np.clip((np.trace(R @ R_gt.T) - 1) / 2, -1, 1)))


def signed_translation_error_deg(t, t_gt):
    """Angle between t and t_gt *with* sign: a flipped translation gives ~180 deg."""
    return np.degrees(np.arccos(np.clip(t @ t_gt / np.linalg.norm(t) / np.linalg.norm(t_gt), -1, 1)))


def skew(v):
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])


def normalized(k, K):
    return (np.c_[k, np.ones(len(k))] @ np.linalg.inv(K).T)[:, :2]


@pytest.fixture(scope="module")
def scene():
    return make_scene()


# ----------------------------------------------------------------------------------------------
# Correctness on a known scene


@pytest.mark.parametrize("method", ALL_METHODS)
def test_recovers_known_pose(method, scene):
    k0, k1, K0, K1, R_gt, t_gt, labels = scene
    res = B.estimate(method, k0, k1, K0, K1, threshold_px=1.0)
    assert res["success"], res["reason"]
    assert res["reason"] == "" and res["method"] == method
    R, t, E = res["R"], res["t"], res["E"]
    assert R.shape == (3, 3) and t.shape == (3,) and E.shape == (3, 3)
    assert R.dtype == t.dtype == E.dtype == np.float64
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-9)
    assert np.linalg.norm(t) == pytest.approx(1.0, abs=1e-12)
    # Pose convention X1 = R X0 + t against the generating pose: R (not R^T) and t (not -t).
    # Plain RANSAC returns an unrefined minimal-sample model: looser bound.
    max_err = 2.0 if method == "opencv-ransac" else 1.0
    assert rotation_error_deg(R, R_gt) < max_err
    assert signed_translation_error_deg(t, t_gt) < 2 * max_err
    # E = [t]x R with unit Frobenius norm, equal to the GT essential matrix up to sign.
    E_gt = skew(t_gt) @ R_gt
    E_gt /= np.linalg.norm(E_gt)
    assert np.linalg.norm(E) == pytest.approx(1.0, abs=1e-12)
    assert min(np.linalg.norm(E - E_gt), np.linalg.norm(E + E_gt)) < 0.03
    # Inlier mask: shape, dtype, count, and agreement with the GT labels.
    inl = res["inliers"]
    assert inl.shape == (len(k0),) and inl.dtype == bool
    assert res["num_inliers"] == int(inl.sum())
    assert (inl & labels).sum() / inl.sum() > 0.95  # precision
    assert (inl & labels).sum() / labels.sum() > 0.80  # recall at 1 px with 0.3 px noise
    assert res["time_s"] > 0


@pytest.mark.parametrize("method", ALL_METHODS)
def test_default_threshold_is_tuned_value(method, scene):
    k0, k1, K0, K1, R_gt, t_gt, _ = scene
    res = B.estimate(method, k0, k1, K0, K1)
    assert res["threshold_px"] == B.DEFAULT_THRESHOLDS_PX[method] == 0.5
    assert res["success"]
    assert rotation_error_deg(res["R"], R_gt) < 2.0
    assert signed_translation_error_deg(res["t"], t_gt) < 3.0


def test_default_threshold_tables():
    assert set(B.DEFAULT_THRESHOLDS_PX) == set(B.METHODS) == set(B.DEFAULT_THRESHOLDS_PX_UNFILTERED)
    assert B.default_threshold_px("opencv-lo-ransac") == 0.5
    assert B.default_threshold_px("opencv-lo-ransac", ratio_filtered=False) == 1.0
    assert B.default_threshold_px("opencv-gc-ransac", ratio_filtered=False) == 1.0
    assert B.SWEEP_THRESHOLDS_PX == (0.25, 0.5, 1.0, 2.0, 4.0)
    with pytest.raises(ValueError, match="unknown method"):
        B.default_threshold_px("ransac")


# ----------------------------------------------------------------------------------------------
# Thresholds


def test_px_to_normalized_threshold():
    K0 = np.array([[800.0, 0, 320], [0, 600.0, 240], [0, 0, 1]])
    K1 = np.array([[1000.0, 0, 320], [0, 1200.0, 240], [0, 0, 1]])
    assert B.px_to_normalized_threshold(2.0, K0, K1) == pytest.approx(2.0 / 900.0, rel=1e-15)
    with pytest.raises(ValueError, match="threshold_px"):
        B.px_to_normalized_threshold(0.0, K0, K1)


def test_opencv_threshold_reaches_opencv_in_normalized_units(scene):
    """OpenCV RANSAC's inlier mask is {Sampson error (normalized) <= threshold_norm} for its E."""
    k0, k1, K0, K1, *_ = scene
    for th_px in (0.5, 2.0):
        res = B.estimate("opencv-ransac", k0, k1, K0, K1, threshold_px=th_px)
        th = th_px / np.mean([K0[0, 0], K0[1, 1], K1[0, 0], K1[1, 1]])
        assert res["threshold_norm"] == pytest.approx(th, rel=1e-15)
        x0 = np.c_[normalized(k0, K0), np.ones(len(k0))]
        x1 = np.c_[normalized(k1, K1), np.ones(len(k1))]
        E = res["E"]  # [t]x R of the recovered pose = OpenCV's five-point E up to scale
        Ex0, Etx1 = x0 @ E.T, x1 @ E
        num = np.einsum("ij,ij->i", x1, Ex0) ** 2
        sampson_sq = num / (Ex0[:, 0] ** 2 + Ex0[:, 1] ** 2 + Etx1[:, 0] ** 2 + Etx1[:, 1] ** 2)
        expected = sampson_sq <= th**2
        assert (expected != res["inliers"]).sum() <= 2  # borderline points only


@pytest.mark.parametrize("method", ["opencv-lo-ransac", pytest.param("poselib", marks=needs_poselib)])
def test_sweep_thresholds(method, scene):
    k0, k1, K0, K1, *_ = scene
    out = B.sweep_thresholds(method, k0, k1, K0, K1, thresholds_px=(0.5, 4.0))
    assert list(out) == [0.5, 4.0]
    assert all(r["threshold_px"] == th and r["success"] for th, r in out.items())
    assert out[4.0]["num_inliers"] >= out[0.5]["num_inliers"]
    with pytest.raises(ValueError, match="thresholds_px"):
        B.sweep_thresholds(method, k0, k1, K0, K1, thresholds_px=())


# ----------------------------------------------------------------------------------------------
# Determinism, threads, multiple solutions, OpenCV errors


@pytest.mark.parametrize("method", ALL_METHODS)
def test_deterministic(method, scene):
    k0, k1, K0, K1, *_ = scene
    a = B.estimate(method, k0, k1, K0, K1, threshold_px=1.0, seed=3)
    b = B.estimate(method, k0, k1, K0, K1, threshold_px=1.0, seed=3)
    np.testing.assert_array_equal(a["R"], b["R"])
    np.testing.assert_array_equal(a["t"], b["t"])
    np.testing.assert_array_equal(a["inliers"], b["inliers"])


def test_opencv_threads_restored(scene):
    k0, k1, K0, K1, *_ = scene
    before = cv2.getNumThreads()
    B.estimate("opencv-magsac", k0, k1, K0, K1)
    assert cv2.getNumThreads() == before


def test_stacked_solutions_pick_most_cheirality(monkeypatch, scene):
    """findEssentialMat may return (3k, 3): the candidate with most inliers in front wins.

    The wrong candidate puts every GT inlier in front of both cameras (checked below), so only
    a threshold fit separates the two.
    """
    k0, k1, K0, K1, R_gt, t_gt, labels = scene
    E_gt = skew(t_gt) @ R_gt
    E_wrong = skew(np.array([0.0, 1.0, 0.0])) @ _rotation([1.0, 0.0, 0.0], 40.0)
    mask = labels.astype(np.uint8).reshape(-1, 1)

    def fake(*args, **kwargs):
        return np.vstack([E_wrong, E_gt]), mask.copy()

    x0, x1 = normalized(k0, K0), normalized(k1, K1)
    assert cv2.recoverPose(E_wrong, x0, x1, np.eye(3), mask=mask.copy())[0] == labels.sum()
    monkeypatch.setattr(cv2, "findEssentialMat", fake)
    res = B.estimate("opencv-ransac", k0, k1, K0, K1)
    assert res["success"] and res["info"]["num_candidates"] == 2
    assert rotation_error_deg(res["R"], R_gt) < 1e-5
    assert signed_translation_error_deg(res["t"], t_gt) < 1e-5
    assert res["num_inliers"] > 0.9 * labels.sum()


def test_five_matches(scene):
    k0, k1, K0, K1, R_gt, t_gt, labels = make_scene(n=40, noise_px=0.0, outlier_ratio=0.0, seed=1)
    res = B.estimate("opencv-ransac", k0[:5], k1[:5], K0, K1, threshold_px=1.0)
    assert res["success"], res["reason"]
    assert res["info"]["num_candidates"] >= 1 and res["info"]["num_cheirality"] == 5
    x0 = np.c_[normalized(k0[:5], K0), np.ones(5)]
    x1 = np.c_[normalized(k1[:5], K1), np.ones(5)]
    assert np.abs(np.einsum("ij,ij->i", x1, x0 @ res["E"].T)).max() < 1e-6


def test_opencv_error_becomes_failure(monkeypatch, scene):
    k0, k1, K0, K1, *_ = scene

    def boom(*args, **kwargs):
        raise cv2.error("synthetic failure")

    monkeypatch.setattr(cv2, "findEssentialMat", boom)
    before = cv2.getNumThreads()
    res = B.estimate("opencv-lo-ransac", k0, k1, K0, K1)
    assert not res["success"] and "OpenCV error" in res["reason"]
    assert res["E"] is None and res["R"] is None and res["t"] is None
    assert cv2.getNumThreads() == before


# ----------------------------------------------------------------------------------------------
# Degenerate input -> success=False (never NaN poses)


def _assert_failed(res, n, match):
    assert res["success"] is False
    assert match in res["reason"]
    assert res["E"] is None and res["R"] is None and res["t"] is None
    assert res["inliers"].shape == (n,) and not res["inliers"].any() and res["num_inliers"] == 0


@pytest.mark.parametrize("method", ALL_METHODS)
def test_degenerate_inputs_fail_cleanly(method, scene):
    k0, k1, K0, K1, *_ = scene
    for n in (0, 4):
        _assert_failed(B.estimate(method, k0[:n], k1[:n], K0, K1), n, "at least 5")
    same = np.tile([[100.0, 200.0]], (50, 1))
    _assert_failed(B.estimate(method, same, same + 3.0, K0, K1), 50, "degenerate")
    line = np.c_[np.linspace(10, 600, 50), np.full(50, 239.5)]
    _assert_failed(B.estimate(method, line, line + [5.0, 0.0], K0, K0), 50, "degenerate")


@pytest.mark.parametrize("method", OPENCV_METHODS)
def test_zero_baseline_fails_cheirality(method, scene):
    k0, _, K0, *_ = scene
    rng = np.random.default_rng(5)
    res = B.estimate(method, k0, k0 + rng.normal(0, 0.3, k0.shape), K0, K0)
    _assert_failed(res, len(k0), "cheirality")


# ----------------------------------------------------------------------------------------------
# Bad arguments -> ValueError


def test_bad_arguments_raise(scene):
    k0, k1, K0, K1, *_ = scene
    cases = [
        (dict(method="ransac"), "unknown method"),
        (dict(kpts0=k0[:, :1]), "kpts0"),
        (dict(kpts1=np.c_[k1, k1[:, :1]]), "kpts1"),
        (dict(kpts0=k0[None]), "kpts0"),
        (dict(kpts1=k1[:-1]), "same number"),
        (dict(kpts0=np.where(np.arange(len(k0))[:, None] == 3, np.nan, k0)), "NaN"),
        (dict(kpts0=np.array([["a", "b"]] * 10)), "numeric"),
        (dict(K0=K0[:2]), "K0"),
        (dict(K1=np.full((3, 3), np.nan)), "K1"),
        (dict(K0=np.diag([-800.0, 800.0, 1.0])), "focal"),
        (dict(K1=np.ones((3, 3))), "K1"),
        (dict(threshold_px=0.0), "threshold_px"),
        (dict(threshold_px=float("nan")), "threshold_px"),
        (dict(threshold_px="one"), "threshold_px"),
        (dict(seed=-1), "seed"),
        (dict(seed=1.5), "seed"),
        (dict(max_iter=10), "unknown option"),
        (dict(max_iters=0), "max_iters"),
        (dict(prob=1.5), "prob"),
        (dict(num_threads=0), "num_threads"),
    ]
    base = dict(method="opencv-ransac", kpts0=k0, kpts1=k1, K0=K0, K1=K1)
    for change, match in cases:
        args = {**base, **change}
        with pytest.raises(ValueError, match=match):
            B.estimate(**args)
    # an option typo is an error even when the input would fail as degenerate
    with pytest.raises(ValueError, match="unknown option"):
        B.estimate("opencv-magsac", k0[:3], k1[:3], K0, K1, maxIters=10)


@needs_poselib
def test_poselib_options(scene):
    k0, k1, K0, K1, R_gt, _, _ = scene
    with pytest.raises(ValueError, match="unknown option"):
        B.estimate("poselib", k0, k1, K0, K1, prob=0.99)
    with pytest.raises(ValueError, match="unknown PoseLib option"):
        B.estimate("poselib", k0, k1, K0, K1, ransac_opt={"max_epipolar_eror": 1.0})
    K_skew = K0.copy()
    K_skew[0, 1] = 1.0
    with pytest.raises(ValueError, match="skew"):
        B.estimate("poselib", k0, k1, K_skew, K1)
    with pytest.raises(ValueError, match="image_size1"):
        B.estimate("poselib", k0, k1, K0, K1, image_size1=640)
    with pytest.raises(ValueError, match="max_iters"):
        B.estimate("poselib", k0, k1, K0, K1, max_iters=0)
    # option errors are raised even when the input is too small to run
    with pytest.raises(ValueError, match="unknown PoseLib option"):
        B.estimate("poselib", k0[:3], k1[:3], K0, K1, bundle_opt={"loss": "HUBER"})
    res = B.estimate("poselib", k0, k1, K0, K1, max_iters=200, bundle_opt={"loss_type": "TRUNCATED"})
    assert res["success"] and res["info"]["iterations"] <= 200
    assert rotation_error_deg(res["R"], R_gt) < 1.0


def test_poselib_missing_gives_install_hint(monkeypatch, scene):
    k0, k1, K0, K1, *_ = scene
    monkeypatch.setitem(sys.modules, "poselib", None)  # makes `import poselib` raise ImportError
    for n in (len(k0), 3):  # also when the input would fail as too small
        with pytest.raises(ImportError, match=r'pip install "poselib>=2.0.5,<3"'):
            B.estimate("poselib", k0[:n], k1[:n], K0, K1)
    assert B.estimate("opencv-ransac", k0, k1, K0, K1)["success"]  # OpenCV methods unaffected


def test_accepts_torch_and_lists(scene):
    torch = pytest.importorskip("torch")
    k0, k1, K0, K1, *_ = scene
    ref = B.estimate("opencv-lo-ransac", k0, k1, K0, K1)
    res = B.estimate("opencv-lo-ransac", torch.from_numpy(k0), torch.from_numpy(k1), torch.from_numpy(K0), K1.tolist())
    np.testing.assert_array_equal(ref["R"], res["R"])
    np.testing.assert_array_equal(ref["inliers"], res["inliers"])


# ----------------------------------------------------------------------------------------------
# Ratio filter


def test_ratio_filter():
    r = np.array([0.1, 0.79, 0.8, 0.95, 1.0, np.nan])
    np.testing.assert_array_equal(B.ratio_filter(r), [True, True, False, False, False, False])
    np.testing.assert_array_equal(B.ratio_filter(r, threshold=0.9), [True, True, True, False, False, False])
    torch = pytest.importorskip("torch")
    np.testing.assert_array_equal(B.ratio_filter(torch.tensor([0.5, 0.85])), [True, False])
    with pytest.raises(ValueError, match="ratios"):
        B.ratio_filter(np.ones((3, 2)))
    with pytest.raises(ValueError, match="threshold"):
        B.ratio_filter(r, threshold=0.0)
