"""Tests of nacnet.eval.benchmark / report and the ``nacnet benchmark`` command.

References: a synthetic scene with a known pose built with numpy, hand-computed metric values,
and OpenCV called directly on the same matches. The network wrapper is checked with a tiny
model whose heads are set by hand (every match an inlier with equal weight, no denoising): on
noise-free matches its weighted eight-point E is exact whatever the rest of the weights are, so
the wrapper must return the true pose.
"""

from __future__ import annotations

import json
import os

import cv2
import numpy as np
import pytest
import torch
from conftest import require_shared

from nacnet.cli import main as cli_main
from nacnet.data.sample import make_sample
from nacnet.eval import benchmark as bm
from nacnet.eval import report as rep

try:
    import poselib  # noqa: F401

    HAS_POSELIB = True
except ImportError:
    HAS_POSELIB = False

CLASSICAL = [
    pytest.param(m, marks=pytest.mark.skipif(not HAS_POSELIB, reason="poselib not installed")) if m == "poselib" else m
    for m in bm.CLASSICAL_METHODS
]


# ----------------------------------------------------------------------------------------------
# Synthetic scene (numpy)


def _rotation(axis, deg):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    a = np.deg2rad(deg)
    Kx = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(a) * Kx + (1 - np.cos(a)) * Kx @ Kx


def _angle_deg(R, R_gt):
    return np.degrees(np.arccos(np.clip((np.trace(R @ R_gt.T) - 1) / 2, -1, 1)))


def scene_sample(n_in=200, n_out=60, noise_px=0.0, seed=0, name="synthetic/0"):
    """A sample dict: ``n_in`` projected points (ratios 0.5) then ``n_out`` random matches
    (ratios 0.95, removed by the ratio test), known K0, K1, R, t."""
    rng = np.random.default_rng(seed)
    K0 = np.array([[800.0, 0, 319.5], [0, 800.0, 239.5], [0, 0, 1]])
    K1 = np.array([[760.0, 0, 320.5], [0, 760.0, 240.5], [0, 0, 1]])
    R = _rotation([0.2, 1.0, 0.1], 10.0)
    t = np.array([-1.0, 0.1, 0.2])
    t /= np.linalg.norm(t)
    X0 = np.c_[rng.uniform(-2, 2, 4 * n_in), rng.uniform(-1.5, 1.5, 4 * n_in), rng.uniform(5, 9, 4 * n_in)]
    X1 = X0 @ R.T + t
    k0 = X0 @ K0.T
    k0 = k0[:, :2] / k0[:, 2:]
    k1 = X1 @ K1.T
    k1 = k1[:, :2] / k1[:, 2:]
    size = np.array([640.0, 480.0])
    vis = np.all((k0 >= 0) & (k0 < size) & (k1 >= 0) & (k1 < size), 1)
    k0, k1 = k0[vis][:n_in], k1[vis][:n_in]
    assert len(k0) == n_in
    k0 = k0 + rng.normal(0, noise_px, k0.shape)
    k1 = k1 + rng.normal(0, noise_px, k1.shape)
    o0, o1 = rng.uniform(0, 1, (n_out, 2)) * size, rng.uniform(0, 1, (n_out, 2)) * size
    ratios = np.r_[np.full(n_in, 0.5), np.full(n_out, 0.95)]
    return make_sample(R, t, kpts0=np.r_[k0, o0], kpts1=np.r_[k1, o1], K0=K0, K1=K1, name=name, ratios=ratios), R, t


def _config(**kw):
    kw.setdefault("progress", False)
    return bm.BenchmarkConfig(**kw)


def _clean_model(dim=16):
    """A tiny NACNet that calls every match an inlier with equal confidence and never denoises."""
    from nacnet.models.nacnet import NACNet

    torch.manual_seed(0)
    model = NACNet(dim=dim, num_res_blocks=1, num_nac_blocks=2)
    with torch.no_grad():
        for block in model.blocks:
            last = block.cls_head[-1]
            last.weight.zero_()
            last.bias.copy_(torch.tensor([-8.0, 0.0]))  # outlier logit -8: p_out ~ 3e-4
            block.noise_head[-1].weight.zero_()
            block.noise_head[-1].bias.zero_()
    return model.eval()


# ----------------------------------------------------------------------------------------------
# Wrappers on a clean synthetic pair


@pytest.mark.parametrize("method", CLASSICAL)
def test_classical_wrapper_recovers_pose(method):
    sample, R, t = scene_sample(noise_px=0.0)
    (variant,) = bm.build_variants(_config(methods=(method,)))
    est = bm.ClassicalEstimator(variant, _config(methods=(method,)))(sample)
    assert est["success"], est["reason"]
    assert _angle_deg(est["R"], R) < 0.05
    assert np.degrees(np.arccos(min(1.0, abs(est["t"] @ t)))) < 0.1
    # the ratio test removed the 60 random matches; the mask covers all 260 matches
    assert est["num_input"] == 200 and est["inliers"].shape == (260,)
    assert not est["inliers"][200:].any() and est["inliers"][:200].mean() > 0.95
    rec = bm.evaluate_pair(est, sample)
    assert max(rec["err_R"], rec["err_t"]) < 0.1 and rec["precision"] == 1.0


def test_classical_wrapper_all_input_and_pixel_inputs_without_keypoints():
    """``input='all'`` passes every match; a sample with only normalized x (OANet HDF5) gets its
    pixels back from K, or from an assumed focal length, and the same pose."""
    sample, R, t = scene_sample(noise_px=0.0)
    cfg = _config(methods=("opencv-ransac",), classical_input="all")
    (variant,) = bm.build_variants(cfg)
    est = bm.ClassicalEstimator(variant, cfg)(sample)
    assert est["num_input"] == 260 and est["success"]
    assert _angle_deg(est["R"], R) < 0.05
    hdf5_like = {k: v for k, v in sample.items() if k not in ("kpts0", "kpts1")}
    k0, k1, K0, K1 = bm.pixel_inputs(hdf5_like)
    np.testing.assert_allclose(k0, sample["kpts0"].double().numpy(), atol=1e-3)  # x is float32
    np.testing.assert_allclose(K1, sample["K1"].numpy())
    no_K = {k: v for k, v in hdf5_like.items() if k not in ("K0", "K1")}
    with pytest.raises(ValueError, match="--assume-focal"):
        bm.pixel_inputs(no_K)
    k0, _, K0, _ = bm.pixel_inputs(no_K, focal_px=780.0)
    np.testing.assert_allclose(K0, np.diag([780.0, 780.0, 1.0]))
    np.testing.assert_allclose(k0, sample["x"][:, :2].double().numpy() * 780.0)
    cfg2 = _config(methods=("opencv-ransac",), assume_focal_px=780.0)
    est2 = bm.ClassicalEstimator(variant, cfg2)(no_K)
    assert est2["success"] and _angle_deg(est2["R"], R) < 0.05


@pytest.mark.parametrize("method", ["nacnet", "nacnet+refine", "nacnet+ransac"])
def test_network_wrapper_recovers_pose(method):
    sample, R, t = scene_sample(n_out=0, noise_px=0.0)
    cfg = _config(methods=(method,))
    (variant,) = bm.build_variants(cfg)
    est = bm.NACNetEstimator(variant, _clean_model(), cfg)(sample)
    assert est["success"], est["reason"]
    assert _angle_deg(est["R"], R) < 0.2
    assert np.degrees(np.arccos(min(1.0, abs(est["t"] @ t)))) < 0.5
    assert est["num_input"] == 200 and est["inliers"].sum() >= 190 and est["time_s"] > 0


def test_refine_row_is_the_apis_refined_pose_and_records_quality():
    """``nacnet`` is the api core's ``refine=False`` pose, ``nacnet+refine`` its ``refine=True``
    pose (the pair's mean focal for the pixel scale), both RANSAC-free rows record the quality."""
    from nacnet.api import estimate_from_normalized

    sample, R, t = scene_sample(n_out=0, noise_px=1.0)
    model = _clean_model()
    x = sample["x"].double()[None]
    K0, K1 = sample["K0"].double(), sample["K1"].double()
    focal = 0.25 * (K0[0, 0] + K0[1, 1] + K1[0, 0] + K1[1, 1])
    for method, refine in (("nacnet", False), ("nacnet+refine", True)):
        cfg = _config(methods=(method,))
        est = bm.NACNetEstimator(bm.build_variants(cfg)[0], model, cfg)(sample)
        core = estimate_from_normalized(
            x.float(),
            model,
            max_matches=None,
            checks=False,
            refine=refine,
            focal=focal[None],
            ratios=sample["ratios"][None],
        )
        assert est["success"] and bool(core["refined"][0]) == refine
        np.testing.assert_allclose(est["R"], core["R"][0].numpy(), atol=1e-9)
        assert est["quality"] == pytest.approx(float(core["quality"][0]))
        rec = bm.evaluate_pair(est, sample)
        assert rec["quality"] == est["quality"] and 0.0 <= rec["quality"] <= 1.0
    assert bm.build_variants(_config(methods=("nacnet+refine",)))[0].threshold_text == "p_out < 0.5, refined"
    with pytest.raises(ValueError, match="unthresholded"):
        bm.parse_thresholds("nacnet+refine=1")


def test_network_wrapper_failure_with_few_predicted_inliers():
    sample, _, _ = scene_sample(n_out=0)
    model = _clean_model()
    with torch.no_grad():
        model.blocks[-1].cls_head[-1].bias.copy_(torch.tensor([8.0, 0.0]))  # everything an outlier
    cfg = _config(methods=("nacnet",))
    est = bm.NACNetEstimator(bm.build_variants(cfg)[0], model, cfg)(sample)
    assert not est["success"] and "predicted inlier" in est["reason"]
    rec = bm.evaluate_pair(est, sample)
    assert (rec["err_R"], rec["err_t"]) == (180.0, 90.0) and rec["f1"] == 0.0


# ----------------------------------------------------------------------------------------------
# Report metrics on a hand-computed case


def test_summarize_hand_computed():
    # pair errors max(err_R, err_t) = 1, 6, 11, 180 (the last a failure)
    recs = [
        {
            "err_R": 1.0,
            "err_t": 0.5,
            "success": True,
            "time_s": 0.010,
            "peak_mib": 1.0,
            "precision": 0.5,
            "recall": 2 / 3,
            "f1": 4 / 7,
            "num_input": 10,
        },
        {
            "err_R": 2.0,
            "err_t": 6.0,
            "success": True,
            "time_s": 0.020,
            "peak_mib": 3.0,
            "precision": 1.0,
            "recall": 1.0,
            "f1": 1.0,
            "num_input": 20,
        },
        {
            "err_R": 11.0,
            "err_t": 3.0,
            "success": True,
            "time_s": 0.030,
            "peak_mib": None,
            "precision": 0.0,
            "recall": 0.0,
            "f1": 0.0,
            "num_input": 30,
        },
        {
            "err_R": 180.0,
            "err_t": 90.0,
            "success": False,
            "time_s": 0.040,
            "peak_mib": 2.0,
            "precision": 0.0,
            "recall": 0.0,
            "f1": 0.0,
            "num_input": 40,
        },
    ]
    s = rep.summarize(recs)
    assert s["num_pairs"] == 4 and s["failures"] == 1
    assert s["mAP@5"] == pytest.approx(0.25)
    assert s["mAP@10"] == pytest.approx(0.375)
    assert s["mAP@20"] == pytest.approx(0.5625)
    # SuperGlue AUC: trapezoids of the recall curve through (0,0), (1,.25), (6,.5), (11,.75)
    assert s["AUC@5"] == pytest.approx((0.125 + 4 * 0.25) / 5)
    assert s["AUC@10"] == pytest.approx((0.125 + 1.875 + 4 * 0.5) / 10)
    assert s["AUC@20"] == pytest.approx((0.125 + 1.875 + 3.125 + 9 * 0.75) / 20)
    assert s["median_err_R"] == pytest.approx(6.5) and s["median_err_t"] == pytest.approx(4.5)
    assert s["precision"] == pytest.approx(0.375) and s["recall"] == pytest.approx((2 / 3 + 1) / 4)
    assert s["f1"] == pytest.approx((4 / 7 + 1) / 4)
    assert s["time_median_ms"] == pytest.approx(25.0)
    assert s["time_p90_ms"] == pytest.approx(37.0)  # linear interpolation: 30 + 0.7 * 10
    assert s["peak_mib"] == 3.0 and s["mean_num_input"] == 25.0
    table = rep.markdown_table([{"label": "m", "input": "all", "threshold": "1 px", "summary": s}])
    assert "| m | all | 1 px | 25.0 | 37.5 | 56.2 |" in table


def test_classification_scores_of_evaluate_pair():
    """P/R/F1 over all matches: a hand-made mask against the SPEC labels of the sample."""
    sample, R, t = scene_sample(n_in=20, n_out=10)
    labels = sample["labels"].numpy()
    assert labels[:20].all() and not labels[20:].any()
    inl = np.zeros(30, bool)
    inl[:10] = True  # 10 true positives
    inl[20:25] = True  # 5 false positives
    est = bm.PairEstimate(R=R, t=t, inliers=inl, success=True, reason="", time_s=0.0, num_input=30, num_inliers=15)
    rec = bm.evaluate_pair(est, sample)
    assert rec["err_R"] < 1e-6 and rec["err_t"] < 1e-6
    assert rec["precision"] == pytest.approx(10 / 15) and rec["recall"] == pytest.approx(0.5)
    assert rec["f1"] == pytest.approx(2 * (2 / 3) * 0.5 / (2 / 3 + 0.5))


def test_parse_and_config_errors():
    assert bm.parse_methods("opencv-ransac, poselib,opencv-ransac") == ("opencv-ransac", "poselib")
    assert bm.parse_methods("classical") == bm.CLASSICAL_METHODS
    with pytest.raises(ValueError, match="unknown method 'ransac'"):
        bm.parse_methods("ransac")
    assert bm.parse_thresholds("1.5") == {"*": 1.5}
    assert bm.parse_thresholds("opencv-magsac=1,poselib=0.25") == {"opencv-magsac": 1.0, "poselib": 0.25}
    with pytest.raises(ValueError, match="unthresholded"):
        bm.parse_thresholds("nacnet=1")
    with pytest.raises(ValueError, match="positive"):
        bm.parse_thresholds("-1")
    with pytest.raises(ValueError, match="ratio"):
        bm.BenchmarkConfig(ratio=1.5)
    with pytest.raises(ValueError, match="classical_input"):
        bm.BenchmarkConfig(classical_input="mutual")
    v = bm.build_variants(
        bm.BenchmarkConfig(methods=("opencv-magsac", "nacnet"), sweep=True, sweep_thresholds_px=(1.0, 2.0))
    )
    assert [x.label for x in v] == ["opencv-magsac@0.5px", "opencv-magsac@1px", "opencv-magsac@2px", "nacnet"]
    assert [x.default for x in v] == [True, False, False, True]


# ----------------------------------------------------------------------------------------------
# End to end on a shared set


@pytest.fixture
def lund_door(shared_data):
    path = os.path.join(shared_data, "lund_door")
    return require_shared(path, "lund_door in the shared data")


@pytest.mark.slow
def test_cli_end_to_end_on_lund_door(lund_door, tmp_path):
    from nacnet.pretrained import save_weights

    weights = save_weights(_clean_model(), tmp_path / "tiny.pt")
    out = tmp_path / "out"
    methods = "opencv-ransac,opencv-magsac,poselib,nacnet" if HAS_POSELIB else "opencv-ransac,opencv-magsac,nacnet"
    argv = [
        "benchmark",
        "--data",
        lund_door,
        "--methods",
        methods,
        "--out",
        str(out),
        "--max-pairs",
        "3",
        "--weights",
        str(weights),
        "--no-progress",
        "--quiet",
    ]
    assert cli_main(argv) == 0
    for f in ("results.md", "results.json", "curves.png"):
        assert (out / f).stat().st_size > 0
    assert (out / "curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    res = json.loads((out / "results.json").read_text())
    (s,) = res["sets"]
    assert s["name"] == "lund_door" and s["num_pairs"] == 3
    rows = {r["label"]: r for r in s["variants"]}
    assert set(rows) == set(methods.split(","))
    for label, r in rows.items():
        assert len(r["pairs"]) == 3 and all("err_R" in p and "err_t" in p for p in r["pairs"])
        if label != "nacnet":  # lund_door is easy: SIFT + RANSAC gets every pair within 5 deg
            assert r["summary"]["mAP@5"] == 1.0 and r["input"] == "ratio<0.8"
    assert rows["nacnet"]["input"] == "all" and rows["nacnet"]["threshold"] == "p_out < 0.5"
    md = (out / "results.md").read_text()
    assert "## lund_door" in md and "| opencv-ransac | ratio<0.8 | 0.5 px |" in md

    # independent reference: OpenCV called directly on the same (ratio-filtered) matches
    from nacnet.data.image_pairs import ImagePairDataset

    ds = ImagePairDataset(lund_door)
    for i in range(3):
        smp = ds[i]
        keep = smp["ratios"].numpy() < 0.8
        x = smp["x"].double().numpy()[keep]
        K0, K1 = smp["K0"].numpy(), smp["K1"].numpy()
        k0 = smp["kpts0"].double().numpy()[keep]
        k1 = smp["kpts1"].double().numpy()[keep]
        x0 = cv2.undistortPoints(k0.reshape(-1, 1, 2), K0, None).reshape(-1, 2)
        x1 = cv2.undistortPoints(k1.reshape(-1, 1, 2), K1, None).reshape(-1, 2)
        np.testing.assert_allclose(x0, x[:, :2], atol=1e-6)
        f = np.mean([K0[0, 0], K0[1, 1], K1[0, 0], K1[1, 1]])
        E, mask = cv2.findEssentialMat(
            x0, x1, np.eye(3), method=cv2.RANSAC, prob=0.999, threshold=0.5 / f, maxIters=1000
        )
        _, R, t, _ = cv2.recoverPose(E[:3], x0, x1, np.eye(3), mask=mask)
        R_gt, t_gt = smp["R"].numpy(), smp["t"].numpy()
        err = max(_angle_deg(R, R_gt), np.degrees(np.arccos(min(1.0, abs(t.ravel() @ t_gt)))))
        p = rows["opencv-ransac"]["pairs"][i]
        assert max(p["err_R"], p["err_t"]) == pytest.approx(err, abs=2e-3)


@pytest.mark.slow
def test_deterministic_resumable_and_sweep(lund_door, tmp_path):
    cfg = dict(
        methods=("opencv-ransac", "opencv-lo-ransac", "opencv-gc-ransac"),
        max_pairs=2,
        sweep=True,
        sweep_thresholds_px=(0.5, 2.0),
    )
    a = bm.run_benchmark([lund_door], _config(**cfg, resume=False), out_dir=tmp_path / "a")
    b = bm.run_benchmark([lund_door], _config(**cfg, resume=False), out_dir=tmp_path / "b")

    def poses(res):
        return [
            (r["label"], p["err_R"], p["err_t"], p["R"], p["t"]) for r in res["sets"][0]["variants"] for p in r["pairs"]
        ]

    assert poses(a) == poses(b)  # two runs give the same numbers
    assert len(a["sets"][0]["variants"]) == 6
    assert set(a["sweep"]["best_per_set"]) == set(cfg["methods"])
    assert any("opencv-gc-ransac@0.5px` gave bit-identical poses" in n for n in a["sets"][0]["notes"])
    assert "## Threshold sweep" in a["markdown"]

    # resume: cut the store of one variant after its first pair (and leave a broken line)
    store = next((tmp_path / "a" / "pairs").glob("*/opencv-ransac_0.5px-*.jsonl"))
    first = store.read_text().splitlines()[0]
    store.write_text(first + "\n" + '{"index": 1, "rec')
    c = bm.run_benchmark([lund_door], _config(**cfg), out_dir=tmp_path / "a")
    assert poses(c) == poses(a)
    times_a = [p["time_s"] for r in a["sets"][0]["variants"] for p in r["pairs"]]
    times_c = [p["time_s"] for r in c["sets"][0]["variants"] for p in r["pairs"]]
    assert times_c[0] == times_a[0]  # pair 0 of opencv-ransac@0.5px came from the store
    assert sum(tc == ta for tc, ta in zip(times_c, times_a)) >= len(times_a) - 1  # only one pair rerun
    assert c["meta"]["pair_estimates"] == {"computed": 1, "resumed": len(times_a) - 1}
    d = bm.run_benchmark([lund_door], _config(**cfg), out_dir=tmp_path / "a")  # nothing left to compute
    assert [p["time_s"] for r in d["sets"][0]["variants"] for p in r["pairs"]] == times_c
    assert d["meta"]["pair_estimates"] == {"computed": 0, "resumed": len(times_a)}


def test_cli_user_errors(tmp_path, capsys):
    assert cli_main(["benchmark", "--data", str(tmp_path / "missing"), "--out", str(tmp_path / "o")]) == 2
    assert "data not found" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert cli_main(["benchmark", "--data", str(tmp_path / "empty"), "--out", str(tmp_path / "o")]) == 2
    assert "no pairs.txt" in capsys.readouterr().err
    assert cli_main(["benchmark", "--data", str(tmp_path), "--methods", "foo", "--out", str(tmp_path / "o")]) == 2
    assert "unknown method 'foo'" in capsys.readouterr().err


def _write_oanet_hdf5(path, samples, intrinsics=True, ratios=True):
    """A small OANet-layout file (one group per key, one dataset per pair) written with h5py."""
    import h5py

    with h5py.File(path, "w") as f:
        groups = {k: f.create_group(k) for k in ("xs", "ys", "Rs", "ts", "mutuals") + (("ratios",) if ratios else ())}
        if intrinsics:
            groups.update({k: f.create_group(k) for k in ("cx1s", "cy1s", "f1s", "cx2s", "cy2s", "f2s")})
        for i, smp in enumerate(samples):
            n = smp["x"].shape[0]
            groups["xs"].create_dataset(str(i), data=smp["x"].numpy()[None])
            groups["ys"].create_dataset(str(i), data=np.zeros((n, 1), np.float32))
            groups["Rs"].create_dataset(str(i), data=smp["R"].numpy())
            groups["ts"].create_dataset(str(i), data=smp["t"].numpy().reshape(3, 1))
            if ratios:
                groups["ratios"].create_dataset(str(i), data=smp["ratios"].numpy())
            groups["mutuals"].create_dataset(str(i), data=np.ones(n, np.float32))
            if intrinsics:
                for v, (cx, cy, fk) in enumerate((("cx1s", "cy1s", "f1s"), ("cx2s", "cy2s", "f2s"))):
                    K = smp[f"K{v}"].numpy()
                    groups[cx].create_dataset(str(i), data=np.array([K[0, 2]]))
                    groups[cy].create_dataset(str(i), data=np.array([K[1, 2]]))
                    groups[fk].create_dataset(str(i), data=np.array([K[0, 0], K[1, 1]]))


def test_hdf5_input_end_to_end(tmp_path):
    pytest.importorskip("nacnet.data.oanet_hdf5")
    samples = [scene_sample(n_in=150, n_out=50, seed=s, name=f"s{s}")[0] for s in range(2)]
    _write_oanet_hdf5(tmp_path / "test.hdf5", samples)
    cfg = _config(methods=("opencv-ransac", "nacnet"), resume=False)
    threads = torch.get_num_threads()
    res = bm.run_benchmark([tmp_path / "test.hdf5"], cfg, out_dir=tmp_path / "out", model=_clean_model())
    assert torch.get_num_threads() == threads  # torch_threads=1 during the run only
    assert res["meta"]["threads"]["torch"] == 1
    (s,) = res["sets"]
    assert s["kind"] == "hdf5" and s["num_pairs"] == 2
    rows = {r["label"]: r for r in s["variants"]}
    assert rows["opencv-ransac"]["summary"]["mAP@5"] == 1.0
    assert rows["opencv-ransac"]["summary"]["precision"] == pytest.approx(1.0)
    # the hand-set network calls every match an inlier, so its E is spoiled by the 50 outliers;
    # on the ratio-filtered input (outliers removed) it is exact
    cfg_r = _config(methods=("nacnet",), nacnet_input="ratio", resume=False)
    res_r = bm.run_benchmark([tmp_path / "test.hdf5"], cfg_r, out_dir=None, model=_clean_model())
    assert res_r["sets"][0]["variants"][0]["summary"]["mAP@5"] == 1.0
    # without intrinsics in the file the classical methods need --assume-focal
    _write_oanet_hdf5(tmp_path / "noK.hdf5", samples, intrinsics=False)
    with pytest.raises(ValueError, match="--assume-focal"):
        bm.run_benchmark([tmp_path / "noK.hdf5"], _config(methods=("opencv-ransac",)), out_dir=None)
    res2 = bm.run_benchmark(
        [tmp_path / "noK.hdf5"], _config(methods=("opencv-ransac",), assume_focal_px=790.0), out_dir=None
    )
    assert res2["sets"][0]["variants"][0]["summary"]["mAP@5"] == 1.0
    # without Lowe ratios the ratio-test input is refused, the unfiltered one works
    _write_oanet_hdf5(tmp_path / "noratio.hdf5", samples, ratios=False)
    with pytest.raises(ValueError, match="no 'ratios' group"):
        bm.run_benchmark([tmp_path / "noratio.hdf5"], _config(methods=("opencv-ransac",)), out_dir=None)
    res3 = bm.run_benchmark(
        [tmp_path / "noratio.hdf5"], _config(methods=("opencv-ransac",), classical_input="all"), out_dir=None
    )
    assert res3["sets"][0]["variants"][0]["summary"]["num_pairs"] == 2


# ----------------------------------------------------------------------------------------------
# Side-information models (NACNet(side_info=[...])): the benchmark passes each sample's ratios /
# mutual flags; the reference is the model's own forward on the sample with them


def _side_model():
    from nacnet.models.nacnet import NACNet

    torch.manual_seed(3)
    return NACNet(dim=16, num_res_blocks=1, num_nac_blocks=2, side_info=["ratio", "mutual"]).eval()


def _direct(model, sample):
    with torch.inference_mode():
        return model(
            {
                "x": sample["x"][None].float(),
                "ratios": sample["ratios"][None].float(),
                "mutual": sample["mutual"][None].bool(),
            }
        )


def _direct_inliers(model, sample):
    return (_direct(model, sample)["prob_outlier"][0] < 0.5).numpy()


def _balance(model, sample):
    """Shift the last block's outlier-logit bias so that about half of ``sample``'s matches are
    predicted inliers (a random model calls all or none inliers; this makes counts informative)."""
    with torch.no_grad():
        model.blocks[-1].cls_head[-1].bias[0] -= _direct(model, sample)["logits"][0].median()
    return model


def test_side_info_model_on_an_image_pair_set(tmp_path):
    from nacnet.commands.demo import DEMO_DIR
    from nacnet.data.image_pairs import ImagePairDataset
    from nacnet.pretrained import load_pretrained, save_weights

    sample = ImagePairDataset(DEMO_DIR)[0]
    weights = save_weights(_balance(_side_model(), sample), tmp_path / "side.pt")
    cfg = _config(methods=("nacnet", "nacnet+ransac"), weights=str(weights), resume=False)
    res = bm.run_benchmark([DEMO_DIR], cfg, out_dir=tmp_path / "out")
    (s,) = res["sets"]
    rows = {r["label"]: r for r in s["variants"]}
    assert s["num_pairs"] == 1 and set(rows) == {"nacnet", "nacnet+ransac"}
    assert res["meta"]["model"]["model_conf"]["side_info"] == ["ratio", "mutual"]
    assert "side information ratio, mutual" in res["markdown"]
    ref = _direct_inliers(load_pretrained(weights, "cpu"), sample)  # loaded as the benchmark loads it
    rec = rows["nacnet"]["pairs"][0]
    assert rec["num_matches"] == len(ref) and rec["num_inliers"] == int(ref.sum()) > 100
    assert rows["nacnet+ransac"]["pairs"][0]["num_inliers"] <= int(ref.sum())


def test_side_info_model_on_hdf5(tmp_path):
    pytest.importorskip("nacnet.data.oanet_hdf5")
    from nacnet.data.oanet_hdf5 import OANetHDF5Dataset

    rng = np.random.default_rng(0)
    samples = [scene_sample(n_in=120, n_out=40, seed=s, name=f"s{s}")[0] for s in range(2)]
    for smp in samples:  # varied ratios, so that the network's output depends on them
        smp["ratios"] = torch.tensor(rng.uniform(0.05, 1.0, smp["x"].shape[0]), dtype=torch.float32)
    _write_oanet_hdf5(tmp_path / "side.hdf5", samples)
    ds = OANetHDF5Dataset(tmp_path / "side.hdf5", cache=False)
    model = _balance(_side_model(), ds[0])
    res = bm.run_benchmark(
        [tmp_path / "side.hdf5"], _config(methods=("nacnet",), resume=False), out_dir=None, model=model
    )
    recs = res["sets"][0]["variants"][0]["pairs"]
    for i, rec in enumerate(recs):
        smp = ds[i]
        assert smp["mutual"].all()  # the file's 'mutuals' (all 1) were read
        assert rec["num_inliers"] == int(_direct_inliers(model, smp).sum())
    # the ratios reach the network: other ratios give another inlier count
    flat = {**ds[0], "ratios": torch.ones(ds[0]["x"].shape[0])}
    assert int(_direct_inliers(model, flat).sum()) != recs[0]["num_inliers"]
    # a file without the 'ratios' group: refused before any work, with what is missing
    _write_oanet_hdf5(tmp_path / "noratio.hdf5", samples, ratios=False)
    with pytest.raises(ValueError, match=r"reads side information \['ratio', 'mutual'\].*no 'ratios' group"):
        bm.run_benchmark([tmp_path / "noratio.hdf5"], _config(methods=("nacnet",)), out_dir=None, model=model)
    # a 4-channel model runs on it as before
    res4 = bm.run_benchmark(
        [tmp_path / "noratio.hdf5"], _config(methods=("nacnet",)), out_dir=None, model=_clean_model()
    )
    assert res4["sets"][0]["variants"][0]["summary"]["num_pairs"] == 2
