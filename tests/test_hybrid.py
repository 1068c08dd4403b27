"""Hybrid mode (issue 24): the network's scores choose and order the matches for PoseLib.

References are independent of the code under test: the ground-truth pose of a numpy-built scene,
PoseLib called directly with the same options, hand-computed selections, the RANSAC-free mode's
own error messages (same input, other mode) and the single-pair call for the batch.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from helpers import scene_np, tiny_model

from nacnet.api import estimate_relative_pose, estimate_relative_pose_batch
from nacnet.hybrid import HybridOptions, count_in_front, estimate_from_scores, select_matches

poselib = pytest.importorskip("poselib")

K = np.array([[800.0, 0.0, 320.0], [0.0, 780.0, 240.0], [0.0, 0.0, 1.0]])


def _angle(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))


def pixel_pair(seed: int = 0, n: int = 300, outliers: float = 0.4, noise_px: float = 0.3):
    """Pixel matches of a numpy scene (``helpers.scene_np``) with a share of random outliers;
    returns kpts0, kpts1 (n, 2), R, t (GT, X1 = R X0 + t), labels (n,) bool."""
    rng = np.random.default_rng(seed)
    x, R, t, _ = scene_np(rng, n=n, noise=0.0, max_deg=20.0)
    k0 = x[:, :2] * [K[0, 0], K[1, 1]] + K[:2, 2] + noise_px * rng.normal(size=(n, 2))
    k1 = x[:, 2:] * [K[0, 0], K[1, 1]] + K[:2, 2] + noise_px * rng.normal(size=(n, 2))
    labels = rng.random(n) >= outliers
    k1[~labels] = rng.uniform([0, 0], [640, 480], size=(int((~labels).sum()), 2))
    return k0, k1, R, t, labels


def _pose_err(R, t, R_gt, t_gt) -> float:
    cos = abs(float(np.dot(t, t_gt)))
    return max(_angle(R @ R_gt.T), float(np.degrees(np.arccos(min(1.0, cos)))))


# ----------------------------------------------------------------------------------------------
# selection: hand-computed cases


def test_select_matches_hand_computed():
    s = np.array([0.1, 0.9, 0.5, 0.9, 0.3, 0.7])
    o = HybridOptions(selection="top", fraction=0.5, min_selected=1)  # ceil(3): 0.9, 0.9, 0.7
    assert select_matches(s, None, o).tolist() == [1, 3, 5]  # score order, ties in input order
    o = HybridOptions(selection="top", fraction=0.34, min_selected=1)  # k = 3 as well
    assert select_matches(s, None, o).tolist() == [1, 3, 5]
    o = HybridOptions(selection="top", fraction=0.2, min_selected=1)  # k = 2: both 0.9
    assert select_matches(s, None, o).tolist() == [1, 3]
    o = HybridOptions(selection="prob", min_prob=0.5, min_selected=1)  # strictly above 0.5
    assert select_matches(s, None, o).tolist() == [1, 3, 5]
    r = np.array([0.5, 0.95, 0.9, 0.95, 0.7, 0.95])  # ratio test < 0.8: matches 0 and 4
    o = HybridOptions(selection="union", min_prob=0.5, ratio_max=0.8, min_selected=1)
    assert select_matches(s, r, o).tolist() == [1, 3, 5, 4, 0]
    o = HybridOptions(selection="prob", min_prob=0.95, min_selected=2)  # nothing above: the best 2
    assert select_matches(s, None, o).tolist() == [1, 3]
    o = HybridOptions(selection="all", min_selected=1)
    assert select_matches(s, None, o).tolist() == [1, 3, 5, 2, 4, 0]
    # ties at the cut are kept: a constant score keeps every match, in input order
    o = HybridOptions(selection="top", fraction=0.3, min_selected=1)
    assert select_matches(np.full(7, 0.4), None, o).tolist() == list(range(7))
    with pytest.raises(ValueError, match="union.*ratios"):
        select_matches(s, None, HybridOptions(selection="union"))


def test_count_in_front_hand_computed():
    rng = np.random.default_rng(3)
    x, R, t, _ = scene_np(rng, n=50)
    assert count_in_front(R, t, x[:, :2], x[:, 2:]) == 50  # every point at depth 4-8 in front
    assert count_in_front(R, -t, x[:, :2], x[:, 2:]) == 0  # the twisted solution: all behind


# ----------------------------------------------------------------------------------------------
# accuracy against the ground truth


@pytest.mark.parametrize("prosac", [False, True])
def test_recovers_known_pose_from_informative_scores(prosac):
    k0, k1, R, t, labels = pixel_pair(seed=1, outliers=0.6)
    rng = np.random.default_rng(0)
    scores = np.clip(np.where(labels, 0.8, 0.2) + 0.15 * rng.normal(size=len(labels)), 0, 1)
    opts = HybridOptions(selection="top", fraction=0.5, prosac=prosac)
    res = estimate_from_scores(k0, k1, K, K, scores, options=opts, seed=0)
    assert res["success"] and res["solver"] == "poselib"
    assert _pose_err(res["R"], res["t"], R, t) < 1.0
    # E = [t]x R, unit norm, satisfied by the GT inliers (normalized coordinates)
    E = res["E"]
    tx = np.array([[0, -res["t"][2], res["t"][1]], [res["t"][2], 0, -res["t"][0]], [-res["t"][1], res["t"][0], 0]])
    assert np.allclose(E, tx @ res["R"] / np.linalg.norm(tx @ res["R"]))
    h0 = np.c_[k0, np.ones(len(k0))] @ np.linalg.inv(K).T
    h1 = np.c_[k1, np.ones(len(k1))] @ np.linalg.inv(K).T
    assert np.median(np.abs(np.einsum("ij,jk,ik->i", h1[labels], E, h0[labels]))) < 1e-3
    # inliers: only selected matches, mostly GT inliers, and the solver's inliers are in front
    assert not (res["inliers"] & ~res["selected"]).any()
    assert labels[res["inliers"]].mean() > 0.95
    assert res["num_cheirality"] >= 0.95 * res["num_inliers"]
    assert res["num_selected"] == int(np.ceil(0.5 * len(labels)))


def test_api_hybrid_recovers_known_pose_with_a_random_network():
    """An untrained network's scores carry no information; the hybrid mode must still find the
    pose (PoseLib on its selection), where the RANSAC-free pose of that network is wrong."""
    k0, k1, R, t, _ = pixel_pair(seed=2, outliers=0.3)
    model = tiny_model()
    res = estimate_relative_pose(k0, k1, K, K, model=model, mode="hybrid")
    assert res["success"] and res["solver"] == "poselib" and res["mode"] == "hybrid"
    assert _pose_err(res["R"], res["t"], R, t) < 1.0
    free = estimate_relative_pose(k0, k1, K, K, model=model)
    for key in ("scores", "confidence", "kpts0_denoised", "num_matches"):  # the network's outputs are kept
        assert np.array_equal(np.asarray(res[key]), np.asarray(free[key]))
    assert res["inliers"].shape == (len(k0),) and res["num_inliers"] == int(res["inliers"].sum())
    assert res["ransac_iterations"] > 0 and res["time_ransac_s"] > 0


# ----------------------------------------------------------------------------------------------
# uninformative scores: plain PoseLib


@pytest.mark.parametrize("prosac", [False, True])
@pytest.mark.parametrize("selection", ["top", "prob", "all"])
def test_constant_scores_give_plain_poselib(selection, prosac):
    k0, k1, _, _, _ = pixel_pair(seed=4, outliers=0.5)
    opts = HybridOptions(selection=selection, fraction=0.3, min_prob=0.5, prosac=prosac, threshold_px=0.75)
    res = estimate_from_scores(k0, k1, K, K, np.full(len(k0), 0.5), options=opts, seed=7)
    cam = {"model": "PINHOLE", "width": 641, "height": 481, "params": [K[0, 0], K[1, 1], K[0, 2], K[1, 2]]}
    pose, info = poselib.estimate_relative_pose(
        k0, k1, cam, cam, {"max_epipolar_error": 0.75, "seed": 7, "progressive_sampling": prosac}, {}
    )
    assert res["num_selected"] == len(k0)
    assert np.allclose(res["R"], pose.R, atol=1e-12)
    assert np.allclose(res["t"], pose.t / np.linalg.norm(pose.t), atol=1e-12)
    assert np.array_equal(res["inliers"], np.asarray(info["inliers"], bool))
    assert res["ransac_iterations"] == info["iterations"]


def test_ranked_prosac_equals_poselib_on_hand_sorted_matches():
    """The hybrid pipeline = PoseLib called directly on the top half of the matches sorted by
    decreasing score (Python's sorted, stable), with PROSAC: same pose, inliers, iterations."""
    k0, k1, R, t, labels = pixel_pair(seed=12, outliers=0.5)
    rng = np.random.default_rng(5)
    scores = np.round(np.where(labels, 0.7, 0.3) + 0.2 * rng.normal(size=len(labels)), 2)  # with ties
    res = estimate_from_scores(
        k0, k1, K, K, scores, options=HybridOptions(selection="top", fraction=0.5, min_selected=1), seed=11
    )
    order = sorted(range(len(scores)), key=lambda i: -scores[i])
    kth = sorted(scores, reverse=True)[int(np.ceil(0.5 * len(scores))) - 1]
    order = [i for i in order if scores[i] >= kth]  # the top half, ties at the cut kept
    cam = {"model": "PINHOLE", "width": 641, "height": 481, "params": [K[0, 0], K[1, 1], K[0, 2], K[1, 2]]}
    pose, info = poselib.estimate_relative_pose(
        k0[order], k1[order], cam, cam, {"max_epipolar_error": 0.5, "seed": 11, "progressive_sampling": True}, {}
    )
    assert res["num_selected"] == len(order)
    assert np.allclose(res["R"], pose.R, atol=1e-12)
    assert np.allclose(res["t"], pose.t / np.linalg.norm(pose.t), atol=1e-12)
    ref_inl = np.zeros(len(k0), bool)
    ref_inl[np.array(order)[np.asarray(info["inliers"], bool)]] = True
    assert np.array_equal(res["inliers"], ref_inl) and res["ransac_iterations"] == info["iterations"]
    assert _pose_err(res["R"], res["t"], R, t) < 1.0


def test_deterministic_with_a_seed():
    """Same seed: bit-identical results (API, network + PoseLib); the seed reaches PoseLib."""
    k0, k1, _, _, _ = pixel_pair(seed=13, outliers=0.6)
    model = tiny_model()
    a = estimate_relative_pose(k0, k1, K, K, model=model, mode="hybrid", seed=4)
    b = estimate_relative_pose(k0, k1, K, K, model=model, mode="hybrid", seed=4)
    assert a["success"] and b["success"]
    for key in ("R", "t", "E", "inliers", "scores"):
        assert np.array_equal(a[key], b[key]), key
    assert a["ransac_iterations"] == b["ransac_iterations"]
    # estimate_from_scores: the same; other seeds give PoseLib other samples (iteration counts differ
    # for at least one of a few seeds, all near the same pose)
    scores = np.random.default_rng(0).random(len(k0))
    opts = HybridOptions(selection="all", prosac=False)
    runs = [estimate_from_scores(k0, k1, K, K, scores, options=opts, seed=s) for s in (0, 0, 1, 2, 3)]
    assert np.array_equal(runs[0]["R"], runs[1]["R"]) and np.array_equal(runs[0]["inliers"], runs[1]["inliers"])
    assert len({r["ransac_iterations"] for r in runs[1:]}) > 1 or any(
        not np.array_equal(r["inliers"], runs[0]["inliers"]) for r in runs[2:]
    )


def test_opencv_solver_matches_opencv_usac():
    import cv2

    k0, k1, R, t, _ = pixel_pair(seed=5, outliers=0.3)
    res = estimate_from_scores(
        k0, k1, K, K, np.full(len(k0), 0.5), options=HybridOptions(selection="all", solver="opencv")
    )
    x0 = cv2.undistortPoints(k0.reshape(-1, 1, 2), K, None).reshape(-1, 2)
    x1 = cv2.undistortPoints(k1.reshape(-1, 1, 2), K, None).reshape(-1, 2)
    E, mask = cv2.findEssentialMat(
        x0,
        x1,
        np.eye(3),
        method=cv2.USAC_DEFAULT,
        prob=0.999,
        threshold=0.5 / np.mean([K[0, 0], K[1, 1]]),
        maxIters=1000,
    )
    _, R_cv, t_cv, _ = cv2.recoverPose(E, x0, x1, np.eye(3), mask=mask.copy())
    assert res["success"] and res["solver"] == "opencv" and res["ransac_iterations"] is None
    assert np.allclose(res["R"], R_cv, atol=1e-9) and np.allclose(res["t"], t_cv.ravel(), atol=1e-9)
    assert _pose_err(res["R"], res["t"], R, t) < 1.0


# ----------------------------------------------------------------------------------------------
# fallback, batch


def test_fallback_to_ransac_free_with_warning(monkeypatch):
    import nacnet.hybrid as hy

    k0, k1, _, _, _ = pixel_pair(seed=6, outliers=0.2)
    model = tiny_model(all_inlier=True)
    free = estimate_relative_pose(k0, k1, K, K, model=model)
    monkeypatch.setattr(hy, "_run_poselib", lambda *a, **k: (None, None, np.zeros(len(a[0]), bool), 3, "no model"))
    with pytest.warns(UserWarning, match="no model.*RANSAC-free pose"):
        res = estimate_relative_pose(k0, k1, K, K, model=model, mode="hybrid")
    assert res["solver"] == "ransac-free (fallback)" and "RANSAC-free pose" in res["warning"]
    assert res["success"] == free["success"] and res["reason"] == free["reason"]
    for key in ("R", "t", "E", "inliers"):
        assert (res[key] is None and free[key] is None) or np.array_equal(res[key], free[key])


def test_batch_hybrid_equals_single_pair_calls():
    model = tiny_model()
    pairs = [pixel_pair(seed=s, n=n, outliers=0.3) for s, n in ((10, 200), (11, 150))]
    singles = [estimate_relative_pose(p[0], p[1], K, K, model=model, mode="hybrid", seed=3) for p in pairs]
    batch = estimate_relative_pose_batch(
        [p[0] for p in pairs], [p[1] for p in pairs], K, K, model=model, mode="hybrid", seed=3
    )
    # padded input with a mask: the pose of the real matches only
    N = 200
    kp0 = np.zeros((2, N, 2))
    kp1 = np.zeros((2, N, 2))
    mask = np.zeros((2, N), bool)
    for b, p in enumerate(pairs):
        kp0[b, : len(p[0])], kp1[b, : len(p[0])], mask[b, : len(p[0])] = p[0], p[1], True
    padded = estimate_relative_pose_batch(kp0, kp1, K, K, model=model, mask=mask, mode="hybrid", seed=3)
    for s, b, pd, p in zip(singles, batch, padded, pairs):
        n = len(p[0])
        assert s["success"] and b["success"] and pd["success"] and b["solver"] == "poselib"
        # network scores agree to float32 summation order; the selection and PoseLib see the same order
        assert np.allclose(b["R"], s["R"], atol=1e-6) and np.allclose(pd["R"], s["R"], atol=1e-6)
        assert np.array_equal(b["inliers"], s["inliers"])
        assert np.array_equal(pd["inliers"][:n], s["inliers"]) and not pd["inliers"][n:].any()


def test_too_few_matches_same_as_ransac_free():
    k0, k1, _, _, _ = pixel_pair(seed=7, n=6)
    model = tiny_model()
    free = estimate_relative_pose(k0, k1, K, K, model=model)
    res = estimate_relative_pose(k0, k1, K, K, model=model, mode="hybrid")
    assert not res["success"] and res["reason"] == free["reason"] and res["solver"] == "none"


# ----------------------------------------------------------------------------------------------
# bad inputs: the same clear errors as the RANSAC-free mode


def _error(fn, *a, **k) -> str:
    with pytest.raises(ValueError) as exc:
        fn(*a, **k)
    return str(exc.value)


@pytest.mark.parametrize(
    "case", ["nan", "shape3", "transposed", "lengths", "K_singular", "K_nan", "ratios_big", "strings"]
)
def test_bad_inputs_same_errors_as_ransac_free(case):
    model = tiny_model()
    k0, k1, _, _, _ = pixel_pair(seed=8, n=40)
    K0 = K.copy()
    kw = {}
    if case == "nan":
        k0[3, 0] = np.nan
    elif case == "shape3":
        k0 = np.c_[k0, np.ones(len(k0))]
    elif case == "transposed":
        k0 = k0.T
    elif case == "lengths":
        k1 = k1[:-1]
    elif case == "K_singular":
        K0 = np.zeros((3, 3))
    elif case == "K_nan":
        K0[0, 2] = np.nan
    elif case == "ratios_big":
        kw["ratios"] = np.full(len(k0), 1.5)
    elif case == "strings":
        k0 = np.array([["a", "b"]] * len(k1))
    free = _error(estimate_relative_pose, k0, k1, K0, K, model=model, **kw)
    hyb = _error(estimate_relative_pose, k0, k1, K0, K, model=model, mode="hybrid", **kw)
    assert hyb == free
    if case != "ratios_big":  # estimate_from_scores: same messages (it has no model)
        scores = np.full(len(np.atleast_2d(k1)), 0.5)
        assert _error(estimate_from_scores, k0, k1, K0, K, scores) == free


def test_bad_mode_and_options():
    model = tiny_model()
    k0, k1, _, _, _ = pixel_pair(seed=9, n=40)
    with pytest.raises(ValueError, match="mode: expected one of 'nacnet', 'hybrid'"):
        estimate_relative_pose(k0, k1, K, K, model=model, mode="ransac")
    # "ransac-free" is the default mode's other name: the same result as mode="nacnet"
    a = estimate_relative_pose(k0, k1, K, K, model=model, mode="ransac-free")
    b = estimate_relative_pose(k0, k1, K, K, model=model)
    assert a["success"] == b["success"] and a["reason"] == b["reason"] and np.array_equal(a["inliers"], b["inliers"])
    with pytest.raises(ValueError, match="mode: expected"):
        estimate_relative_pose_batch([k0], [k1], K, K, model=model, mode=None)
    with pytest.raises(ValueError, match="pass mode='hybrid'"):
        estimate_relative_pose(k0, k1, K, K, model=model, hybrid={"fraction": 0.3})
    with pytest.raises(ValueError, match=r"unknown key\(s\) \['frac'\]"):
        estimate_relative_pose(k0, k1, K, K, model=model, mode="hybrid", hybrid={"frac": 0.3})
    for bad, match in (
        ({"fraction": 0.0}, "fraction"),
        ({"fraction": 1.5}, "fraction"),
        ({"selection": "best"}, "selection"),
        ({"solver": "magsac"}, "solver"),
        ({"threshold_px": -1}, "threshold_px"),
        ({"max_iters": 0}, "max_iters"),
        ({"prosac": "yes"}, "prosac"),
        ({"min_prob": float("nan")}, "min_prob"),
    ):
        with pytest.raises(ValueError, match=match):
            estimate_relative_pose(k0, k1, K, K, model=model, mode="hybrid", hybrid=bad)
    with pytest.raises(ValueError, match="union.*ratios="):
        estimate_relative_pose(k0, k1, K, K, model=model, mode="hybrid", hybrid={"selection": "union"})
    with pytest.raises(ValueError, match=r"scores: expected \(40,\)"):
        estimate_from_scores(k0, k1, K, K, np.ones(39))
    with pytest.raises(ValueError, match="scores: expected finite"):
        estimate_from_scores(k0, k1, K, K, np.full(40, np.nan))


def test_benchmark_method_registered():
    from nacnet.eval.benchmark import BenchmarkConfig, build_variants, parse_methods

    assert parse_methods("nacnet+poselib") == ("nacnet+poselib",)
    (v,) = build_variants(BenchmarkConfig(methods=("nacnet+poselib",)))
    assert v.input == "all" and v.threshold_px == HybridOptions().threshold_px
    (v,) = build_variants(BenchmarkConfig(methods=("nacnet+poselib",), thresholds_px="nacnet+poselib=1"))
    assert v.threshold_px == 1.0


def test_cli_estimate_mode_hybrid(tmp_path, capsys):
    import json

    from nacnet.cli import main
    from nacnet.commands.demo import DEMO_DIR
    from nacnet.pretrained import save_weights

    w = save_weights(tiny_model(), tmp_path / "tiny.pt")
    js = tmp_path / "r.json"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rc = main(
            [
                "estimate",
                str(DEMO_DIR / "castle_0003.jpg"),
                str(DEMO_DIR / "castle_0006.jpg"),
                "--weights",
                str(w),
                "--pairs",
                str(DEMO_DIR / "pairs.txt"),
                "--mode",
                "hybrid",
                "--json",
                str(js),
            ]
        )
    out = capsys.readouterr().out
    res = json.loads(js.read_text())
    assert rc == 0 and res["success"] and res["mode"] == "hybrid" and res["solver"] == "poselib"
    assert "mode: hybrid, solver poselib" in out
    # the random network's ranking still gives PoseLib enough: the bundled pair's pose is recovered
    assert max(res["ground_truth"]["err_R_deg"], res["ground_truth"]["err_t_deg"]) < 2.0


def test_demo_shows_the_three_rows(tmp_path, capsys):
    import json

    from nacnet.cli import main
    from nacnet.pretrained import save_weights

    w = save_weights(tiny_model(), tmp_path / "tiny.pt")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rc = main(["demo", "--weights", str(w), "--out", str(tmp_path / "demo")])
    out = capsys.readouterr().out
    assert rc == 0
    assert "nacnet refined (default)" in out or "RANSAC-free" in out or "nacnet (" in out
    assert "nacnet hybrid (its scores -> poselib)" in out and "OpenCV RANSAC (0.5 px" in out
    res = json.loads((tmp_path / "demo" / "demo.json").read_text())
    hyb = res["nacnet_hybrid"]
    # the bundled ground truth; OpenCV RANSAC on this pair is < 2 deg (test_cli_estimate), so is the hybrid
    assert hyb["success"] and hyb["solver"] == "poselib" and max(hyb["err_R_deg"], hyb["err_t_deg"]) < 2.0
    assert hyb["num_selected"] > 0 and hyb["ransac_iterations"] > 0


@pytest.mark.skipif(not __import__("torch").cuda.is_available(), reason="needs CUDA")
def test_cuda_inputs_same_as_cpu():
    """Device follows the inputs: torch CUDA keypoints give the CPU call's pose (PoseLib runs on
    the host either way)."""
    import torch

    k0, k1, R, t, _ = pixel_pair(seed=14, outliers=0.3)
    model = tiny_model()
    cpu = estimate_relative_pose(k0, k1, K, K, model=model, mode="hybrid")
    gpu = estimate_relative_pose(
        torch.tensor(k0, device="cuda"), torch.tensor(k1, device="cuda"), K, K, model=model.to("cuda"), mode="hybrid"
    )
    assert gpu["success"] and gpu["solver"] == "poselib"
    assert _pose_err(gpu["R"], gpu["t"], R, t) < 1.0
    assert _pose_err(gpu["R"], gpu["t"], cpu["R"], cpu["t"]) < 0.1
