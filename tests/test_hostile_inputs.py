"""Hostile inputs (issue 6): one checklist of every case of the issue and what each returns.

Sections (the same grouping as ``docs/robustness.md``):

1. API inputs of :func:`nacnet.estimate_relative_pose` (and the batch / core entry points);
2. images (``load_image``) and every CLI subcommand with bad arguments or paths: in-process
   through :func:`nacnet.cli.main` with ``capfd`` (file-descriptor capture, so the C libraries'
   stderr output counts too) and, for a subset, as real processes (``python -m nacnet``);
3. files: ``pairs.txt``, OANet HDF5, weights, and the data sources built from them;
4. training faults: non-finite loss / gradient (interrupted and disk-full checkpoint writes: tests/training/test_checkpoint.py);
5. properties (hypothesis): finite in -> finite out, never NaN as a pose, invariances.

Every case asserts its documented outcome: an exception type and a message fragment, or
``success=False`` with a reason fragment, or a finite pose (checked against the synthetic ground
truth, built here with numpy). "Never NaN presented as a pose" is checked on every result.
Models: tiny random-init ones (fast; the "oracle" calls every match an inlier and has its noise
head muted, so on noise-free matches its pose is exact) and, where the outcome depends on
training (pure noise), the shipped weights.
"""

from __future__ import annotations

import concurrent.futures
import json
import os
import re
import subprocess
import sys
import warnings
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest
import torch
import yaml
from helpers import K_A, K_B, rotation_np, scene, tiny_model, write_odd_images
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

import nacnet
from nacnet import NACNet
from nacnet.api import (
    MAX_MATCHES,
    RESULT_KEYS,
    estimate_from_normalized,
    estimate_relative_pose,
    estimate_relative_pose_batch,
)
from nacnet.cli import main
from nacnet.commands.demo import DEMO_DIR
from nacnet.data.image_pairs import ImagePairDataset, read_pairs_file
from nacnet.data.matching import load_image, match_images
from nacnet.data.oanet_hdf5 import OANetHDF5Dataset
from nacnet.data.synthetic import SyntheticConfig
from nacnet.geometry import (
    epipolar_residual,
    essential_from_pose,
    inlier_labels,
    optimal_triangulation,
    pose_errors,
    pose_from_essential,
    sampson_distance,
    symmetric_epipolar_distance,
    weighted_eight_point,
)
from nacnet.pretrained import DEFAULT_WEIGHTS, FORMAT, WEIGHTS_DIR, load_pretrained, save_weights

REPO = Path(__file__).resolve().parents[1]
DEMO0, DEMO1 = DEMO_DIR / "castle_0003.jpg", DEMO_DIR / "castle_0006.jpg"
DEMO_K = "919.8266667 921.8365625 506.5633333 335.4339502"
PROPS = settings(max_examples=15, deadline=None, suppress_health_check=list(HealthCheck))


# ----------------------------------------------------------------------------------------------
# models and scenes


@pytest.fixture(scope="module")
def shipped() -> NACNet:
    if not (WEIGHTS_DIR / f"{DEFAULT_WEIGHTS}.pt").is_file():
        pytest.skip("no shipped weights in this build")
    return nacnet.load_pretrained(device="cpu")


def pose_error(res, R, t) -> float:
    eR, et = pose_errors(torch.tensor(res["R"]), torch.tensor(res["t"]), torch.tensor(R), torch.tensor(t))
    return max(float(eR), float(et))


def assert_no_nan_pose(res) -> None:
    """The issue's rule: a pose is finite, a failure has no pose and says why."""
    assert set(res) == set(RESULT_KEYS)
    if res["success"]:
        for k in ("E", "R", "t"):
            assert np.isfinite(res[k]).all(), k
        assert res["reason"] == ""
    else:
        assert res["E"] is None and res["R"] is None and res["t"] is None
        assert res["reason"]
    for k in ("scores", "confidence", "kpts0_denoised", "kpts1_denoised"):
        assert np.isfinite(res[k]).all(), k


# ----------------------------------------------------------------------------------------------
# 1. API inputs


def _K(**entries) -> np.ndarray:
    K = K_A.copy()
    for key, v in entries.items():
        K[int(key[1]), int(key[2])] = v
    return K


def _with(a: np.ndarray, i: int, j: int, v: float) -> np.ndarray:
    a = np.array(a, dtype=np.float64)
    a[i, j] = v
    return a


_G = scene(100, seed=1)  # a clean general scene
_G8 = scene(8, seed=7)
_NOISY = scene(400, seed=13, noise_px=0.5)
_NOISY1 = scene(400, seed=13, noise_px=1.0)


def _noise(seed=14, n=500):
    rng = np.random.default_rng(seed)
    return rng.uniform(0, 640, (n, 2)), rng.uniform(0, 480, (n, 2))


def _few(n: int) -> str:
    return re.escape(f"only {n} match(es); the eight-point solver needs at least 8")


# The full reason, as a regular expression (re.fullmatch): exact text, numbers as _NUM
# (api._fmt with the pixel equivalent); the numbers themselves are recomputed in test_api_reasons.py.
_NUM = r"\d\.\d\de[+-]\d\d normalized \(\d+\.\d\d px\)"
_COLLINEAR = (
    rf"degenerate: the 100 inliers are collinear or coincide in view [01] \(spread across their best-fit line {_NUM}\)"
)
_PLANAR = (
    rf"degenerate: planar scene: one homography explains the inliers about as well as E \(median transfer error "
    rf"{_NUM} vs {_NUM}\); the eight-point solver cannot determine E from a plane"
)
_ROTATION = (
    rf"degenerate: pure rotation \(zero baseline\): one rotation explains the inliers about as well as E "
    rf"\(median residual {_NUM} vs {_NUM}\); the translation is not observable"
)
_NOISE = rf"E does not fit its own inliers \(median Sampson distance {_NUM}\); the matches look like noise"
_RANK = re.escape(
    "degenerate: the inliers give fewer than 8 independent epipolar constraints (duplicated or too "
    "few distinct matches); E is not determined"
)

# Pose error bounds (max of rotation / translation error, degrees) from the measurement on each
# scene (all-inlier model, AMD EPYC CPU): 8 matches 0.00095, integer pixels 0.072, float16 0.125,
# 0.5 px noise 0.91, 1 px noise 3.33. Bound: 1.5x the measurement (deterministic seeds; the margin
# is for BLAS and platform rounding). Exact inputs are checked at 1e-3 deg.
_FACTOR = 1.5

# id -> (inputs: kpts0, kpts1, K0, K1, model name; expected outcome)
#   ("raise", exception type, message fragment) | ("fail", the whole reason as a regex) |
#   ("pose", max pose error in degrees vs the scene's ground truth)
API_CASES = {
    "0 matches": ((_G[0][:0], _G[1][:0], K_A, K_B, "oracle"), ("fail", _few(0))),
    "empty lists": (([], [], K_A, K_B, "oracle"), ("fail", _few(0))),
    "1 match": ((_G[0][:1], _G[1][:1], K_A, K_B, "oracle"), ("fail", _few(1))),
    "7 matches": ((_G[0][:7], _G[1][:7], K_A, K_B, "oracle"), ("fail", _few(7))),
    "exactly 8 matches": ((_G8[0], _G8[1], K_A, K_B, "oracle"), ("pose", _FACTOR * 0.00095, _G8)),
    "lengths differ": (
        (_G[0], _G[1][:99], K_A, K_B, "model"),
        ("raise", ValueError, "same number of matches, got 100 and 99"),
    ),
    "shape (N, 3)": ((np.c_[_G[0], np.ones(100)], _G[1], K_A, K_B, "model"), ("raise", ValueError, "homogeneous")),
    "shape (2, N)": ((_G[0].T, _G[1].T, K_A, K_B, "model"), ("raise", ValueError, "transposed")),
    "1-D": ((_G[0].ravel(), _G[1].ravel(), K_A, K_B, "model"), ("raise", ValueError, "flat array")),
    "3-D": ((_G[0][None], _G[1][None], K_A, K_B, "model"), ("raise", ValueError, "shape (N, 2), got (1, 100, 2)")),
    "scalar": ((3.0, 4.0, K_A, K_B, "model"), ("raise", ValueError, "shape (N, 2)")),
    "int dtype": (
        (np.round(_G[0]).astype(np.int32), np.round(_G[1]).astype(np.int64), K_A, K_B, "oracle"),
        ("pose", _FACTOR * 0.072, _G),
    ),
    "float16": (
        (_G[0].astype(np.float16), _G[1].astype(np.float16), K_A, K_B, "oracle"),
        ("pose", _FACTOR * 0.125, _G),
    ),
    "torch float16": (
        (torch.tensor(_G[0], dtype=torch.float16), torch.tensor(_G[1], dtype=torch.float16), K_A, K_B, "oracle"),
        ("pose", _FACTOR * 0.125, _G),
    ),
    "object dtype": (
        (_G[0].astype(object), _G[1], K_A, K_B, "model"),
        ("raise", ValueError, "convert with .astype(float)"),
    ),
    "None": ((None, None, K_A, K_B, "model"), ("raise", ValueError, "dtype object")),
    "bool dtype": ((_G[0] > 100, _G[1], K_A, K_B, "model"), ("raise", ValueError, "dtype bool")),
    "complex dtype": ((_G[0].astype(complex), _G[1], K_A, K_B, "model"), ("raise", ValueError, "complex")),
    "strings": ((_G[0].astype(str), _G[1], K_A, K_B, "model"), ("raise", ValueError, "dtype <U")),
    "ragged list": (
        ([[1.0, 2.0], [3.0]], [[1.0, 2.0], [3.0, 4.0]], K_A, K_B, "model"),
        ("raise", ValueError, "numpy cannot convert"),
    ),
    "nested lists": ((_G[0].tolist(), _G[1].tolist(), K_A.tolist(), K_B.tolist(), "oracle"), ("pose", 1e-3, _G)),
    "torch tensors": (
        (torch.tensor(_G[0]), torch.tensor(_G[1]), torch.tensor(K_A), torch.tensor(K_B), "oracle"),
        ("pose", 1e-3, _G),
    ),
    "NaN in kpts0": (
        (_with(_G[0], 5, 0, np.nan), _G[1], K_A, K_B, "model"),
        ("raise", ValueError, "kpts0: 1 keypoint(s) with NaN or inf (first at index 5)"),
    ),
    "inf in kpts1": (
        (_G[0], _with(_G[1], 9, 1, np.inf), K_A, K_B, "model"),
        ("raise", ValueError, "kpts1: 1 keypoint(s) with NaN or inf (first at index 9)"),
    ),
    "-inf in kpts1": ((_G[0], _with(_G[1], 0, 0, -np.inf), K_A, K_B, "model"), ("raise", ValueError, "NaN or inf")),
    "NaN in K0": (
        (_G[0], _G[1], _K(k00=np.nan), K_B, "model"),
        ("raise", ValueError, "K0: intrinsics contain NaN or inf"),
    ),
    "inf in K1": (
        (_G[0], _G[1], K_A, _K(k12=np.inf), "model"),
        ("raise", ValueError, "K1: intrinsics contain NaN or inf"),
    ),
    "singular K (fx = 0)": ((_G[0], _G[1], _K(k00=0.0), K_B, "model"), ("raise", ValueError, "singular")),
    "singular K (zeros)": ((_G[0], _G[1], np.zeros((3, 3)), K_B, "model"), ("raise", ValueError, "last row (0, 0, 1)")),
    "negative focal": (
        (_G[0], _G[1], _K(k11=-780.0), K_B, "model"),
        ("raise", ValueError, "focal lengths must be positive"),
    ),
    "K not upper triangular": ((_G[0], _G[1], _K(k10=3.0), K_B, "model"), ("raise", ValueError, "upper-triangular")),
    "K last row": ((_G[0], _G[1], _K(k22=2.0), K_B, "model"), ("raise", ValueError, "last row (0, 0, 1)")),
    "K 4x4": ((_G[0], _G[1], np.eye(4), K_B, "model"), ("raise", ValueError, "expected a (3, 3) intrinsic matrix")),
    "K as 4 numbers": (
        (_G[0], _G[1], np.array([800.0, 780, 319.5, 239.5]), K_B, "model"),
        ("raise", ValueError, "(3, 3)"),
    ),
    "K huge (f = 1e300)": (
        (_G[0], _G[1], _K(k00=1e300, k11=1e300), K_B, "model"),
        ("raise", ValueError, "|K| <= 1e+08"),
    ),
    "K tiny (f = 1e-300)": (
        (_G[0], _G[1], _K(k00=1e-300, k11=1e-300), K_B, "model"),
        ("raise", ValueError, "in magnitude; expected at most 1e+06"),
    ),
    "keypoints 1e300 px": (
        (_G[0] * 1e300, _G[1], K_A, K_B, "model"),
        ("raise", ValueError, "are the keypoints and K in pixels"),
    ),
    "all matches identical": (
        (np.tile([[100.0, 120.0]], (50, 1)), np.tile([[130.0, 90.0]], (50, 1)), K_A, K_B, "oracle"),
        (
            "fail",
            re.escape(
                "degenerate: the 50 inliers are collinear or coincide in view 0 "
                "(spread across their best-fit line 0.00e+00 normalized (0.00 px))"
            ),
        ),
    ),
    "duplicated matches": ((np.r_[_G[0], _G[0]], np.r_[_G[1], _G[1]], K_A, K_B, "oracle"), ("pose", 1e-3, _G)),
    "6 distinct matches repeated": (
        (np.tile(_G[0][:6], (5, 1)), np.tile(_G[1][:6], (5, 1)), K_A, K_B, "oracle"),
        ("fail", _RANK),
    ),
    "collinear points": (scene(100, 10, kind="line")[:2] + (K_A, K_B, "oracle"), ("fail", _COLLINEAR)),
    "collinear points, 0.5 px": (scene(100, 10, 0.5, kind="line")[:2] + (K_A, K_B, "oracle"), ("fail", _COLLINEAR)),
    "one plane": (scene(300, 11, kind="plane")[:2] + (K_A, K_B, "oracle"), ("fail", _PLANAR)),
    "one plane, 0.5 px": (scene(300, 11, 0.5, kind="plane")[:2] + (K_A, K_B, "oracle"), ("fail", _PLANAR)),
    "pure rotation": (scene(300, 12, kind="rotation")[:2] + (K_A, K_B, "oracle"), ("fail", _ROTATION)),
    "pure rotation, 0.5 px": (scene(300, 12, 0.5, kind="rotation")[:2] + (K_A, K_B, "oracle"), ("fail", _ROTATION)),
    "same image twice": ((_G[0], _G[0], K_A, K_A, "oracle"), ("fail", _ROTATION)),
    "pure noise, all-inlier model": (_noise() + (K_A, K_B, "oracle"), ("fail", _NOISE)),
    "pure noise, random model": (_noise() + (K_A, K_B, "model"), ("fail", _NOISE)),
    "pure noise, shipped model": (_noise() + (K_A, K_B, "shipped"), ("fail", _NOISE)),
    "general scene, 0.5 px (not flagged)": (
        (_NOISY[0], _NOISY[1], K_A, K_B, "oracle"),
        ("pose", _FACTOR * 0.91, _NOISY),
    ),
    "general scene, 1 px (not flagged)": (
        (_NOISY1[0], _NOISY1[1], K_A, K_B, "oracle"),
        ("pose", _FACTOR * 3.33, _NOISY1),
    ),
}


@pytest.mark.parametrize("case", list(API_CASES))
def test_api_input(case, request):
    (k0, k1, K0, K1, which), expected = API_CASES[case]
    m = request.getfixturevalue(which)
    side = _noise_side(m, 14, len(k0)) if which == "shipped" else {}
    if expected[0] == "raise":
        with pytest.raises(expected[1]) as info:
            estimate_relative_pose(k0, k1, K0, K1, model=m, **side)
        assert expected[2] in str(info.value)
        return
    res = estimate_relative_pose(k0, k1, K0, K1, model=m, **side)
    assert_no_nan_pose(res)
    if expected[0] == "fail":
        assert res["success"] is False and re.fullmatch(expected[1], res["reason"]), res["reason"]
    else:
        assert res["success"], res["reason"]
        _, _, R, t = expected[2]
        assert pose_error(res, R, t) < expected[1]


def test_api_duplicates_count_twice(oracle):
    res = estimate_relative_pose(np.r_[_G[0], _G[0]], np.r_[_G[1], _G[1]], K_A, K_B, model=oracle)
    assert res["num_matches"] == 200 and res["num_inliers"] == 200


def _noise_side(model, seed: int, n: int) -> dict:
    """Side information of random matches for a side-information model (none otherwise): Lowe
    ratios of unrelated descriptors are high (uniform in [0.8, 1]), few are mutual."""
    if not model.conf.get("side_info"):
        return {}
    rng = np.random.default_rng(10_000 + seed)
    return {"ratios": rng.uniform(0.8, 1.0, n), "mutual": rng.random(n) < 0.2}


def _few_inliers_warning(n: int) -> str:
    return (
        f"only {n} inliers: too few to tell a geometry from noise (an E can fit up to ~30 random matches); "
        "verify the pose"
    )


# the quality gate's failure (nacnet.quality, min_quality=None: QUALITY_MIN)
_UNTRUSTED = (
    r"untrusted: quality \d\.\d\d < 0\.55 \(support \d+ of \d+ predicted inliers within 1 px, "
    r"nacnet\.quality\); the pose is likely wrong \(min_quality=0 returns it anyway\)"
)


def test_api_pure_noise_shipped_model_seeds(shipped):
    """With the trained model pure noise is flagged, whatever the size: a failure (reason: E does
    not fit its inliers, too few inliers, or the quality gate) or, where the model keeps fewer than FEW_INLIERS
    matches and an E fits them, the few-inliers warning (the API's contract, never a plain
    pose; nacnet-cpu-v5 keeps 26 of seed 2's 300 matches)."""
    for seed, n in ((1, 100), (2, 300), (3, 1000)):
        res = estimate_relative_pose(*_noise(seed, n), K_A, K_B, model=shipped, **_noise_side(shipped, seed, n))
        assert_no_nan_pose(res)
        if res["success"]:
            assert res["num_inliers"] < nacnet.api.FEW_INLIERS, res["num_inliers"]
            assert res["warning"].endswith(_few_inliers_warning(res["num_inliers"])), res["warning"]
        else:
            assert re.fullmatch(
                rf"{_NOISE}|{_UNTRUSTED}|only \d+ predicted inlier\(s\) \(outlier probability < 0\.5\); "
                "need at least 5",
                res["reason"],
            ), res["reason"]


def test_api_small_pure_noise_never_a_silent_pose(shipped):
    """Pure noise of 30-300 matches: the shipped model keeps a few "inliers" and an E can fit
    them; such a result is either a failure or carries the few-inliers warning, never a plain
    pose."""
    for seed in range(60):
        rng = np.random.default_rng(7000 + seed)
        n = (30, 50, 100, 150, 200, 300)[seed % 6]
        res = estimate_relative_pose(
            rng.uniform(0, 640, (n, 2)),
            rng.uniform(0, 480, (n, 2)),
            K_A,
            K_B,
            model=shipped,
            **_noise_side(shipped, seed, n),
        )
        assert_no_nan_pose(res)
        if res["success"]:
            assert res["num_inliers"] < nacnet.api.FEW_INLIERS
            assert res["warning"].endswith(_few_inliers_warning(res["num_inliers"])), res["warning"]


@pytest.mark.parametrize("n", [1, 7])
def test_api_too_few_huge_keypoints_raise_like_many(model, n):
    """Fewer than 8 matches at 1e300 px: the same magnitude ValueError as for 8 or more (found by
    hypothesis: the too-few result returned float32 denoised keypoints of inf)."""
    k = np.full((n, 2), 1e300)
    with pytest.raises(ValueError, match=r"normalized keypoints K\^-1 \[u, v, 1\] reach 1\.28e\+297 in magnitude"):
        estimate_relative_pose(k, np.zeros((n, 2)), K_A, K_B, model=model)
    res = estimate_relative_pose(np.ones((n, 2)), np.zeros((n, 2)), K_A, K_B, model=model)
    assert_no_nan_pose(res)
    assert res["reason"] == f"only {n} match(es); the eight-point solver needs at least 8"


def test_api_few_inliers_warning_on_a_clean_scene(oracle):
    """A correct pose from 12 clean matches is returned, with the few-inliers warning (the
    warning does not depend on the model); 200 matches give none."""
    k0, k1, R, t = scene(12, seed=4)
    res = estimate_relative_pose(k0, k1, K_A, K_B, model=oracle)
    assert res["success"] and res["num_inliers"] == 12
    assert "only 12 inliers: too few to tell a geometry from noise" in res["warning"]
    cos = (np.trace(np.asarray(res["R"]).T @ R) - 1) / 2  # the pose itself is the exact one
    assert np.degrees(np.arccos(np.clip(cos, -1, 1))) < 1e-3
    assert np.degrees(np.arccos(np.clip(abs(np.dot(res["t"], t / np.linalg.norm(t))), -1, 1))) < 1e-3
    k0, k1, R, t = scene(200, seed=4)
    res = estimate_relative_pose(k0, k1, K_A, K_B, model=oracle)
    assert res["success"] and res["warning"] == ""


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(max_matches=3), "max_matches: expected an integer >= 8"),
        (dict(max_matches=1.5), "max_matches"),
        (dict(seed=-1), "seed: expected a non-negative integer"),
        (dict(seed=1.5), "seed"),
        (dict(min_inliers=0), "min_inliers: expected a positive integer"),
        (dict(device="bogus"), "device: expected e.g. 'cpu'"),
        (dict(device="meta"), "but the model is on 'cpu'"),
        (dict(model=torch.nn.Linear(2, 2)), "model: expected a nacnet.NACNet"),
    ],
)
def test_api_bad_options(model, kwargs, match):
    kwargs = {"model": model, **kwargs}
    with pytest.raises(ValueError, match=match.replace("(", r"\(").replace(")", r"\)").replace(".", r"\.")):
        estimate_relative_pose(_G[0], _G[1], K_A, K_B, **kwargs)


def test_batch_and_core_hostile_inputs(model, oracle):
    # a bad pair in a list names the pair; too few matches in a batch is that pair's failure
    with pytest.raises(ValueError, match="pair 1: kpts0: expected pixel keypoints of shape"):
        estimate_relative_pose_batch([_G[0], _G[0][:, :1]], [_G[1], _G[1]], K_A, K_B, model=model)
    with pytest.raises(ValueError, match="NaN or inf at real matches"):
        estimate_relative_pose_batch(np.stack([_with(_G[0], 3, 0, np.nan)]), np.stack([_G[1]]), K_A, K_B, model=model)
    res = estimate_relative_pose_batch([_G[0], _G[0][:3], []], [_G[1], _G[1][:3], []], K_A, K_B, model=oracle)
    assert res[0]["success"] and not res[1]["success"] and "only 3 match" in res[1]["reason"]
    assert not res[2]["success"] and "only 0 match" in res[2]["reason"]
    for r in res:
        assert_no_nan_pose(r)
    # the core on normalized matches
    x = torch.zeros(1, 20, 4, dtype=torch.float64)
    with pytest.raises(ValueError, match="NaN or inf"):
        estimate_from_normalized(x.clone().fill_(float("nan")), model)
    with pytest.raises(ValueError, match=r"reach 1e\+07 in magnitude"):
        estimate_from_normalized(x.clone().fill_(1e7), model)
    with pytest.raises(ValueError, match=r"floating \(B, N, 4\)"):
        estimate_from_normalized(x[0], model)
    core = estimate_from_normalized(x, model)  # all matches at the principal point
    assert not bool(core["success"][0]) and torch.isnan(core["R"]).all()
    assert core["reason"] == [
        "degenerate: the 20 inliers are collinear or coincide in view 0 (spread across their "
        "best-fit line 0.00e+00 normalized)"
    ]  # no focal length given: no pixels


def test_api_100k_matches_subsampled_with_a_warning(model):
    """100,000 matches: a UserWarning, full-length finite outputs, the subsampling note on the
    result, and the network never sees more than max_matches columns (what bounds its memory;
    the time and peak memory are measured by benchmarks/large_n_memory.py, not asserted here)."""
    rng = np.random.default_rng(0)
    k0, k1 = rng.uniform(0, 640, (100_000, 2)), rng.uniform(0, 480, (100_000, 2))
    seen = []
    hook = model.register_forward_pre_hook(lambda mod, args: seen.append(tuple(args[0]["x"].shape)))
    try:
        with pytest.warns(
            UserWarning, match=re.escape(f"1 pair(s) have more than max_matches={MAX_MATCHES} matches (up to 100000)")
        ):
            res = estimate_relative_pose(k0, k1, K_A, K_B, model=model)
    finally:
        hook.remove()
    assert_no_nan_pose(res)
    assert res["inliers"].shape == (100_000,) and res["num_matches"] == 100_000
    assert int((res["confidence"] > 0).sum()) == MAX_MATCHES
    assert seen and max(s[1] for s in seen) == MAX_MATCHES
    assert re.fullmatch(_NOISE, res["reason"]), res["reason"]  # uniform noise
    assert res["warning"] == (
        f"the network ran on a random subset of {MAX_MATCHES} of the 100000 matches (seed 0); "
        "the others are scored by their Sampson distance to its E"
    )


# ----------------------------------------------------------------------------------------------
# hostile files, built once


def _pairs_line(path0: str = "castle_0003.jpg", path1: str = "castle_0006.jpg", **replace) -> str:
    """The demo pair's pairs.txt line with columns replaced (0-based column index -> text)."""
    cols = (DEMO_DIR / "pairs.txt").read_text().split()
    cols[0], cols[1] = path0, path1
    for key, v in replace.items():
        cols[int(key[1:])] = str(v)
    return " ".join(cols)


def _write_oanet(path: Path, n_pairs: int = 3, drop: tuple[str, ...] = ()) -> Path:
    rng = np.random.default_rng(0)
    with h5py.File(path, "w") as f:
        groups = {k: f.create_group(k) for k in ("xs", "ys", "Rs", "ts", "ratios", "mutuals") if k not in drop}
        for i in range(n_pairs):
            R = rotation_np(rng, 20.0)
            t = rng.normal(size=3)
            t /= np.linalg.norm(t)
            X = np.column_stack([rng.uniform(-1, 1, 60), rng.uniform(-1, 1, 60), rng.uniform(4, 8, 60)])
            X1 = X @ R.T + t
            x = np.column_stack([X[:, :2] / X[:, 2:], X1[:, :2] / X1[:, 2:]])
            x = np.concatenate([x, rng.uniform(-0.8, 0.8, (40, 4))])
            data = {
                "xs": x[None],
                "ys": np.zeros((100, 1)),
                "Rs": R,
                "ts": t[:, None],
                "ratios": rng.uniform(0.3, 1.0, 100),
                "mutuals": (rng.random(100) < 0.5).astype(float),
            }
            for k, g in groups.items():
                g.create_dataset(str(i), data=np.asarray(data[k], np.float32))
    return path


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("hostile")
    f: dict[str, Path] = {}
    # weights
    f["weights"] = save_weights(tiny_model(), d / "tiny.pt")
    f["weights_other"] = save_weights(NACNet(dim=8, num_res_blocks=1, num_nac_blocks=1), d / "other.pt")
    good = f["weights"].read_bytes()
    f["weights_trunc"] = d / "trunc.pt"
    f["weights_trunc"].write_bytes(good[: len(good) // 2])
    f["weights_junk"] = d / "junk.pt"
    f["weights_junk"].write_bytes(np.random.default_rng(0).bytes(1000))
    f["weights_empty"] = d / "empty.pt"
    f["weights_empty"].write_bytes(b"")
    f["weights_shape"] = d / "shape.pt"  # config says dim 32, tensors are dim 16
    torch.save(
        {
            "format": FORMAT,
            "format_version": 1,
            "model_conf": {"dim": 32, "num_res_blocks": 1, "num_nac_blocks": 2},
            "state_dict": tiny_model().state_dict(),
            "meta": {},
        },
        f["weights_shape"],
    )
    f["weights_badkey"] = d / "badkey.pt"
    torch.save(
        {
            "format": FORMAT,
            "format_version": 1,
            "model_conf": {"dim": 16, "width": 3},
            "state_dict": tiny_model().state_dict(),
            "meta": {},
        },
        f["weights_badkey"],
    )
    f["weights_newer"] = d / "newer.pt"
    torch.save(
        {"format": FORMAT, "format_version": 99, "model_conf": {}, "state_dict": {}, "meta": {}}, f["weights_newer"]
    )
    f["weights_foreign"] = d / "foreign.pt"
    torch.save({"weights": torch.zeros(3)}, f["weights_foreign"])
    # images
    src = cv2.resize(cv2.imread(str(DEMO0)), (400, 267), interpolation=cv2.INTER_AREA)
    f["small"] = d / "small.jpg"
    cv2.imwrite(str(f["small"]), src)
    jpg = DEMO0.read_bytes()
    f["trunc_jpg"] = d / "cut.jpg"
    f["trunc_jpg"].write_bytes(jpg[: len(jpg) // 3])
    corrupt = bytearray(jpg)
    rng = np.random.default_rng(0)
    for i in rng.integers(2000, len(corrupt) - 1000, 50):
        corrupt[i] = int(rng.integers(0, 256))
    f["corrupt_jpg"] = d / "garbled.jpg"
    f["corrupt_jpg"].write_bytes(bytes(corrupt))
    png = cv2.imencode(".png", src)[1].tobytes()
    f["trunc_png"] = d / "cut.png"
    f["trunc_png"].write_bytes(png[: len(png) // 2])
    bad_crc = bytearray(png)
    bad_crc[len(png) // 2] ^= 0xFF
    f["crc_png"] = d / "crc.png"
    f["crc_png"].write_bytes(bytes(bad_crc))
    tif = cv2.imencode(".tif", src)[1].tobytes()
    f["trunc_tif"] = d / "cut.tif"
    f["trunc_tif"].write_bytes(tif[: len(tif) // 2])
    f["empty_img"] = d / "empty.jpg"
    f["empty_img"].write_bytes(b"")
    f["text_img"] = d / "notes.png"
    f["text_img"].write_text("this is not an image\n")
    f["folder"] = d / "a_folder"
    f["folder"].mkdir()
    f.update(write_odd_images(d, src))
    # pairs files and set folders
    f["pairs_bad"] = d / "bad_pairs.txt"
    f["pairs_bad"].write_text("# a comment\n" + _pairs_line(c3="x") + "\n")
    f["pairs_other"] = d / "other_pairs.txt"
    f["pairs_other"].write_text(_pairs_line("other0.jpg", "other1.jpg") + "\n")
    for name, lines in (
        ("set_missing", [_pairs_line("gone.jpg")]),
        ("set_badpairs", ["a b c"]),
        ("set_corrupt", [_pairs_line()]),
    ):
        s = d / name
        s.mkdir()
        (s / "pairs.txt").write_text("\n".join(lines) + "\n")
        (s / "castle_0006.jpg").write_bytes(DEMO1.read_bytes())
        if name == "set_corrupt":
            (s / "castle_0003.jpg").write_bytes(jpg[: len(jpg) // 3])
        f[name] = s
    # HDF5
    f["h5"] = _write_oanet(d / "good.hdf5")
    f["h5_no_Rs"] = _write_oanet(d / "noR.hdf5", drop=("Rs",))
    f["h5_no_ratios"] = _write_oanet(d / "noratios.hdf5", drop=("ratios",))
    data = f["h5"].read_bytes()
    f["h5_trunc"] = d / "cut.hdf5"
    f["h5_trunc"].write_bytes(data[: int(len(data) * 0.9)])
    f["h5_text"] = d / "text.hdf5"
    f["h5_text"].write_text("not hdf5\n")
    f["h5_missing_pair"] = _write_oanet(d / "short.hdf5")
    with h5py.File(f["h5_missing_pair"], "a") as h:
        del h["ts"]["2"]
    # configs
    f["yaml_badkey"] = d / "badkey.yaml"
    f["yaml_badkey"].write_text("train:\n  stepz: 3\n")
    f["yaml_invalid"] = d / "invalid.yaml"
    f["yaml_invalid"].write_text("train: [\n")
    raw = _tiny_train_raw(2)
    raw["data"]["train"]["sources"] = {"h": {"type": "hdf5", "path": str(f["h5_no_Rs"])}}
    f["yaml_h5_no_Rs"] = d / "h5_no_rs.yaml"
    f["yaml_h5_no_Rs"].write_text(yaml.safe_dump(raw))
    raw = _tiny_train_raw(2, init_from=str(f["weights_junk"]))
    f["yaml_init_junk"] = d / "init_junk.yaml"
    f["yaml_init_junk"].write_text(yaml.safe_dump(raw))
    f["a_file"] = f["weights"]  # a regular file, used as a folder below
    f["dir"] = d
    return f


# ----------------------------------------------------------------------------------------------
# 2. images


@pytest.mark.parametrize(
    "key, exc, match",
    [
        ("missing", FileNotFoundError, "image not found"),
        ("folder", ValueError, "image path is not a file"),
        ("empty_img", ValueError, "image file is empty"),
        ("trunc_jpg", ValueError, "corrupt or truncated JPEG"),
        ("corrupt_jpg", ValueError, "corrupt or truncated JPEG"),
        ("trunc_png", ValueError, "corrupt or truncated PNG file"),
        ("crc_png", ValueError, "corrupt or truncated PNG file"),
        ("trunc_tif", ValueError, "corrupt or truncated TIFF file"),
        ("text_img", ValueError, "could not decode image (not an image"),
    ],
)
def test_bad_image_files(files, capfd, key, exc, match):
    path = files.get(key, files["dir"] / "missing.jpg")
    with pytest.raises(exc) as info:
        load_image(path)
    assert match in str(info.value) and str(path) in str(info.value)
    assert capfd.readouterr().err == ""  # the codecs' own messages do not leak to stderr


@pytest.mark.parametrize(
    "key, shape", [("gray", (267, 400)), ("rgba", (267, 400)), ("16bit", (267, 400)), ("tiny", (16, 16))]
)
def test_image_formats_are_read(files, key, shape):
    gray, scale = load_image(files[key])
    assert gray.shape == shape and gray.dtype == np.uint8 and np.all(scale == 1)
    ref = cv2.cvtColor(cv2.imread(str(files["small"])), cv2.COLOR_BGR2GRAY)
    if key != "tiny":  # the same content, whatever the storage (8-bit JPEG vs PNG: a few grey levels)
        assert np.abs(gray.astype(int) - ref).mean() < 3


def test_huge_and_tiny_images():
    big = np.tile(np.linspace(0, 255, 8000, dtype=np.float32).astype(np.uint8), (6000, 1))
    gray, scale = load_image(big)  # 8000 x 6000 -> 4096 px long side
    assert gray.shape == (3072, 4096) and np.allclose(scale, 8000 / 4096, rtol=1e-3)
    m = match_images(np.zeros((16, 16), np.uint8), np.zeros((16, 16), np.uint8), cache=False)
    assert m["kpts0"].shape == (0, 2)  # no texture, no keypoints: the API then reports 0 matches
    with pytest.raises(ValueError, match="zero size"):
        load_image(np.zeros((0, 5), np.uint8))
    with pytest.raises(ValueError, match="unsupported image dtype"):
        load_image(np.zeros((5, 5), np.int64))


# ----------------------------------------------------------------------------------------------
# 2. the CLI, in process (capfd: C-level stderr counts)


def _cli_cases(f: dict[str, Path]) -> dict[str, tuple[list, str]]:
    est = ["estimate", DEMO0, DEMO1, "--weights", f["weights"], "--K0", DEMO_K, "--no-cache"]
    bench = ["--out", f["dir"] / "bench", "--no-progress", "--assume-focal", "1000"]
    h5 = ["benchmark", "--methods", "opencv-ransac", "--data"]
    return {
        # estimate: images
        "estimate missing image": (
            ["estimate", f["dir"] / "nope.jpg", DEMO1, "--weights", f["weights"]],
            "image not found",
        ),
        "estimate folder as image": (
            ["estimate", f["folder"], DEMO1, "--weights", f["weights"]],
            "image path is not a file",
        ),
        "estimate empty image": (["estimate", f["empty_img"], DEMO1, "--weights", f["weights"]], "image file is empty"),
        "estimate truncated JPEG": (
            ["estimate", DEMO0, f["trunc_jpg"], "--weights", f["weights"], "--no-cache"],
            "corrupt or truncated JPEG",
        ),
        "estimate corrupt JPEG": (
            ["estimate", f["corrupt_jpg"], DEMO1, "--weights", f["weights"], "--no-cache"],
            "corrupt or truncated JPEG",
        ),
        "estimate truncated PNG": (
            ["estimate", f["trunc_png"], DEMO1, "--weights", f["weights"], "--no-cache"],
            "corrupt or truncated PNG",
        ),
        "estimate text file as image": (
            ["estimate", f["text_img"], DEMO1, "--weights", f["weights"]],
            "could not decode",
        ),
        # estimate: pairs, weights, intrinsics, outputs, device
        "estimate malformed pairs.txt": (
            est + ["--pairs", f["pairs_bad"]],
            f"{f['pairs_bad']}, line 2: non-numeric value 'x'",
        ),
        "estimate pairs.txt is a folder": (est + ["--pairs", f["folder"]], "pairs file expected, got a folder"),
        "estimate pairs.txt missing": (est + ["--pairs", f["dir"] / "nope.txt"], "pairs file not found"),
        "estimate pairs.txt without the pair": (est + ["--pairs", f["pairs_other"]], "no line lists"),
        "estimate corrupt weights": (est[:3] + ["--weights", f["weights_junk"]], "not a readable nacnet weights file"),
        "estimate truncated weights": (
            est[:3] + ["--weights", f["weights_trunc"]],
            "not a readable nacnet weights file",
        ),
        "estimate empty weights": (est[:3] + ["--weights", f["weights_empty"]], "the file is empty"),
        "estimate weights of another config": (
            est[:3] + ["--weights", f["weights_shape"]],
            "do not fit the model config",
        ),
        "estimate weights with unknown conf key": (est[:3] + ["--weights", f["weights_badkey"]], "invalid model_conf"),
        "estimate weights missing": (est[:3] + ["--weights", f["dir"] / "nope.pt"], "weights file not found"),
        "estimate weights unknown name": (est[:3] + ["--weights", "no-such-weights"], "no shipped weights named"),
        "estimate weights is a folder": (est[:3] + ["--weights", str(f["folder"]) + "/"], "got a directory"),
        "estimate bad --K0": (est[:5] + ["--K0", "1 2 3"], "expected 4 numbers"),
        "estimate singular --K0": (est[:5] + ["--K0", "0 500 10 10"], "singular"),
        "estimate --K0 binary file": (est[:5] + ["--K0", f["weights"]], "is not a text file"),
        "estimate --K1 without --K0": (est[:5] + ["--K1", DEMO_K], "--K1 given without --K0"),
        "estimate --json under a file": (est + ["--json", f["a_file"] / "r.json"], "--json: cannot write"),
        "estimate --viz is a folder": (est + ["--viz", f["folder"]], "--viz: expected a file name, got a directory"),
        "estimate --device bogus": (est + ["--device", "bogus"], "--device"),
        "estimate --max-keypoints 0": (est + ["--max-keypoints", "0"], "max_keypoints: expected a positive integer"),
        "estimate --max-size 0": (est + ["--max-size", "0"], "max_size: expected a positive integer"),
        # demo
        "demo corrupt weights": (
            ["demo", "--weights", f["weights_junk"], "--out", f["dir"] / "demo"],
            "not a readable",
        ),
        "demo --out is a file": (["demo", "--weights", f["weights"], "--out", f["a_file"]], "--out: not a folder"),
        "demo --out under a file": (
            ["demo", "--weights", f["weights"], "--out", f["a_file"] / "d"],
            "--out: cannot write",
        ),
        # benchmark
        "benchmark unknown method": (
            ["benchmark", "--data", f["h5"], "--methods", "bogus"] + bench,
            "unknown method 'bogus'",
        ),
        "benchmark missing data": (h5 + [f["dir"] / "nope"] + bench, "data not found"),
        "benchmark data not a set or HDF5": (h5 + [f["weights"]] + bench, "expected an image-pair folder"),
        "benchmark HDF5 missing keys": (h5 + [f["h5_no_Rs"]] + bench, "missing group(s) ['Rs']"),
        "benchmark HDF5 truncated": (h5 + [f["h5_trunc"]] + bench, "truncated"),
        "benchmark not HDF5": (h5 + [f["h5_text"]] + bench, "cannot open as HDF5"),
        "benchmark HDF5 without ratios": (h5 + [f["h5_no_ratios"]] + bench, "no 'ratios' group"),
        "benchmark malformed pairs.txt": (h5 + [f["set_badpairs"]] + bench, "pairs.txt, line 1: expected 38 columns"),
        "benchmark set with a missing image": (h5 + [f["set_missing"]] + bench, "gone.jpg"),
        "benchmark set with a corrupt image": (h5 + [f["set_corrupt"]] + bench, "corrupt or truncated JPEG"),
        "benchmark weights of another config": (
            ["benchmark", "--data", f["h5"], "--methods", "nacnet", "--weights", f["weights_shape"]] + bench,
            "do not fit",
        ),
        "benchmark --out is a file": (
            h5 + [f["h5"], "--out", f["a_file"], "--no-progress", "--assume-focal", "1000"],
            "--out: not a folder",
        ),
        # train
        "train unknown override key": (
            ["train", "--config", "cpu-stage1", "train.lrr=3", "--print-config"],
            "unknown config key 'train.lrr'; did you mean 'lr'?",
        ),
        "train unknown key in YAML": (
            ["train", "--config", f["yaml_badkey"], "--print-config"],
            "unknown config key 'train.stepz'",
        ),
        "train invalid YAML": (["train", "--config", f["yaml_invalid"], "--print-config"], "not valid YAML"),
        "train missing config": (["train", "--config", f["dir"] / "nope.yaml"], "config file not found"),
        "train bad override value": (
            ["train", "--config", "cpu-stage1", "train.steps=abc", "--print-config"],
            "expected an integer",
        ),
        "train override without =": (
            ["train", "--config", "cpu-stage1", "oops", "--print-config"],
            "expected key=value",
        ),
        "train HDF5 source missing keys": (
            ["train", "--config", f["yaml_h5_no_Rs"], "--out", f["dir"] / "run_h5"],
            "missing group(s) ['Rs']",
        ),
        "train init_from corrupt weights": (
            ["train", "--config", f["yaml_init_junk"], "--out", f["dir"] / "run_init"],
            "not a readable nacnet weights file",
        ),
        # prepare
        "prepare set with a missing image": (
            ["prepare", "--from", "pairs", f["set_missing"], "--out", f["dir"] / "p.hdf5", "--no-progress"],
            "gone.jpg",
        ),
        "prepare malformed pairs.txt": (
            ["prepare", "--from", "pairs", f["set_badpairs"], "--out", f["dir"] / "p.hdf5", "--no-progress"],
            "pairs.txt, line 1",
        ),
        "prepare set with a corrupt image": (
            ["prepare", "--from", "pairs", f["set_corrupt"], "--out", f["dir"] / "p.hdf5", "--no-progress"],
            "corrupt or truncated JPEG",
        ),
        "prepare output folder missing": (
            ["prepare", "--from", "pairs", DEMO_DIR, "--out", f["dir"] / "no" / "p.hdf5", "--no-progress"],
            "output folder does not exist",
        ),
        "prepare output under a file": (
            ["prepare", "--from", "pairs", DEMO_DIR, "--out", f["a_file"] / "x.hdf5", "--no-progress"],
            "is a file, not a folder",
        ),
        "prepare output exists": (
            ["prepare", "--from", "pairs", DEMO_DIR, "--out", f["h5"], "--no-progress"],
            "output exists",
        ),
        "prepare not a COLMAP model": (
            [
                "prepare",
                "--from",
                "colmap",
                f["folder"],
                "--images",
                f["folder"],
                "--out",
                f["dir"] / "c.hdf5",
                "--no-progress",
            ],
            "not a COLMAP model folder",
        ),
        # export
        "export under a file": (["export", f["a_file"] / "x.onnx", "--weights", f["weights"]], "OUT: cannot write"),
        "export wrong suffix": (["export", f["dir"] / "x.txt", "--weights", f["weights"]], "ending in .onnx"),
        "export corrupt weights": (["export", f["dir"] / "x.onnx", "--weights", f["weights_junk"]], "not a readable"),
    }


CLI_CASE_NAMES = list(
    _cli_cases(
        {
            k: Path("/")
            for k in (
                "weights",
                "dir",
                "folder",
                "empty_img",
                "trunc_jpg",
                "corrupt_jpg",
                "trunc_png",
                "text_img",
                "pairs_bad",
                "pairs_other",
                "weights_junk",
                "weights_trunc",
                "weights_empty",
                "weights_shape",
                "weights_badkey",
                "a_file",
                "h5",
                "h5_no_Rs",
                "h5_trunc",
                "h5_text",
                "h5_no_ratios",
                "set_badpairs",
                "set_missing",
                "set_corrupt",
                "yaml_badkey",
                "yaml_invalid",
                "yaml_h5_no_Rs",
                "yaml_init_junk",
            )
        }
    )
)


def assert_one_line_error(rc: int, err: str, command: str, fragment: str) -> None:
    lines = err.strip().splitlines()
    assert rc == 2, (rc, err)
    assert "Traceback" not in err
    assert len(lines) == 1, lines
    assert lines[0].startswith(f"nacnet {command}: error: "), lines
    assert fragment in lines[0], (fragment, lines[0])


@pytest.mark.parametrize("case", CLI_CASE_NAMES)
def test_cli_user_error(files, capfd, case):
    argv, fragment = _cli_cases(files)[case]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rc = main([str(a) for a in argv])
    out, err = capfd.readouterr()
    assert_one_line_error(rc, err, argv[0], fragment)
    assert "Traceback" not in out


def test_cli_export_to_unwritable_folder(files, capfd):
    if not Path("/proc/self").is_dir():
        pytest.skip("needs /proc (a folder nobody, not even root, can create files in)")
    rc = main(["export", "/proc/nacnet-test/x.onnx", "--weights", str(files["weights"])])
    assert_one_line_error(rc, capfd.readouterr().err, "export", "OUT: cannot write /proc/nacnet-test/x.onnx")


@pytest.mark.parametrize("key", ["gray", "rgba", "16bit"])
def test_cli_estimate_image_formats_run(files, capfd, key, tmp_path):
    rc = main(
        [
            "estimate",
            str(files[key]),
            str(files["small"]),
            "--weights",
            str(files["weights"]),
            "--K0",
            "360 360 199.5 133",
            "--json",
            str(tmp_path / "r.json"),
        ]
    )
    out, err = capfd.readouterr()
    res = json.loads((tmp_path / "r.json").read_text())
    assert res["num_matches"] > 100 and "Traceback" not in err
    assert rc == (0 if res["success"] else 1)
    if not res["success"]:  # ran, no pose: the reason on stdout and as one line on stderr
        assert err.strip().splitlines() == [f"nacnet estimate: no pose: {res['reason']}"]


def test_cli_estimate_tiny_image_exit_1(files, capfd):
    rc = main(
        [
            "estimate",
            str(files["tiny"]),
            str(files["tiny"]),
            "--weights",
            str(files["weights"]),
            "--K0",
            "20 20 7.5 7.5",
            "--no-cache",
        ]
    )
    err = capfd.readouterr().err.strip().splitlines()
    assert rc == 1 and len(err) == 1 and err[0].startswith("nacnet estimate: no pose: only ") and "match(es)" in err[0]


def test_cli_estimate_huge_image_is_resized_with_a_note(files, capfd, tmp_path):
    """8000 x 6000 px (a smooth gradient, cheap to write); --max-size 1024 keeps SIFT fast, the
    code path is the default 4096's."""
    big = tmp_path / "huge.jpg"
    g = np.tile(np.linspace(0, 255, 8000, dtype=np.float32).astype(np.uint8), (6000, 1))
    cv2.imwrite(str(big), g, [cv2.IMWRITE_JPEG_QUALITY, 50])
    rc = main(
        ["estimate", str(big), str(DEMO1), "--weights", str(files["weights"]), "--no-cache", "--max-size", "1024"]
    )
    out, err = capfd.readouterr()
    assert rc in (0, 1) and "Traceback" not in err
    assert "note: image0 is 8000x6000 px: SIFT ran on a copy resized to 1024 px long side" in out


# ----------------------------------------------------------------------------------------------
# 2. the CLI as real processes (a subset: what only a real process shows)

SUBPROCESS_CASES = [
    "estimate corrupt JPEG",
    "estimate truncated PNG",
    "train invalid YAML",
    "benchmark unknown method",
    "export under a file",
]


@pytest.fixture(scope="module")
def subprocess_results(files) -> dict[str, subprocess.CompletedProcess]:
    """The subset run as ``python -m nacnet ...``, two at a time (each pays the imports)."""
    cases = _cli_cases(files)
    env = {
        **os.environ,
        "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""),
        "OMP_NUM_THREADS": "1",
        "OMP_WAIT_POLICY": "PASSIVE",
    }

    def run(name):
        argv = [str(a) for a in cases[name][0]]
        return name, subprocess.run(
            [sys.executable, "-m", "nacnet", *argv],
            capture_output=True,
            text=True,
            timeout=300,
            cwd=files["dir"],
            env=env,
        )

    with concurrent.futures.ThreadPoolExecutor(max_workers=2) as pool:
        return dict(pool.map(run, SUBPROCESS_CASES))


@pytest.mark.parametrize("case", SUBPROCESS_CASES)
def test_cli_user_error_in_a_real_process(files, subprocess_results, case):
    """The acceptance check: e.g. ``nacnet estimate`` on a corrupt image exits 2 with one
    readable line on stderr (no traceback, no codec chatter)."""
    argv, fragment = _cli_cases(files)[case]
    proc = subprocess_results[case]
    assert_one_line_error(proc.returncode, proc.stderr, argv[0], fragment)
    assert proc.stdout == ""


# ----------------------------------------------------------------------------------------------
# 3. files and data sources


@pytest.mark.parametrize(
    "lines, match",
    [
        (["a b c"], "line 1: expected 38 columns"),
        ([_pairs_line(c5="x")], "line 1: non-numeric value 'x' in columns 3-38"),
        ([_pairs_line(c5="nan")], "line 1: non-finite value 'nan' in column 6"),
        ([_pairs_line(c4="0")], "line 1: K0 is singular or invalid: focal lengths must be positive"),
        ([_pairs_line(c13="-919.8")], "line 1: K1 is singular or invalid"),
        ([_pairs_line(c22="5")], "line 1: T_0to1's rotation is not a rotation matrix"),
        ([_pairs_line(c25="0", c29="0", c33="0")], "line 1: T_0to1 has zero translation"),
        ([_pairs_line(c2="1")], "line 1: nonzero EXIF rotation flags"),
        ([_pairs_line(), "# comment", "", _pairs_line(c7="1")], "line 4: K0 must be upper triangular"),
    ],
)
def test_malformed_pairs_file_names_file_and_line(tmp_path, lines, match):
    p = tmp_path / "pairs.txt"
    p.write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError, match=match.replace("(", r"\(").replace(")", r"\)")) as info:
        read_pairs_file(p)
    assert str(p) in str(info.value)


def test_pairs_file_not_text_missing_folder(tmp_path):
    p = tmp_path / "pairs.txt"
    p.write_bytes(b"\xff\xfe\x00binary")
    with pytest.raises(ValueError, match="not a UTF-8 text file"):
        read_pairs_file(p)
    with pytest.raises(FileNotFoundError, match="pairs file not found"):
        read_pairs_file(tmp_path / "nope.txt")
    with pytest.raises(IsADirectoryError, match="got a folder"):
        read_pairs_file(tmp_path)


def test_image_pair_dataset_bad_folders(files, tmp_path):
    with pytest.raises(FileNotFoundError, match=r"1 image\(s\) of .*set_missing not found: .*gone.jpg"):
        ImagePairDataset(files["set_missing"], cache=False)
    ds = ImagePairDataset(files["set_missing"], cache=False, check_files=False)
    with pytest.raises(FileNotFoundError, match="image not found: .*gone.jpg"):
        ds[0]
    ds = ImagePairDataset(files["set_corrupt"], cache=False)
    with pytest.raises(ValueError, match="corrupt or truncated JPEG"):
        ds[0]
    with pytest.raises(ValueError, match="line 1: expected 38 columns"):
        ImagePairDataset(files["set_badpairs"])
    with pytest.raises(FileNotFoundError, match="set folder not found"):
        ImagePairDataset(tmp_path / "nope")
    empty = tmp_path / "empty_set"
    empty.mkdir()
    (empty / "pairs.txt").write_text("# nothing\n")
    with pytest.raises(ValueError, match="no pairs"):
        ImagePairDataset(empty)


@pytest.mark.parametrize(
    "key, kwargs, exc, match",
    [
        ("missing", {}, FileNotFoundError, "HDF5 file not found"),
        ("folder", {}, ValueError, "not a file"),
        ("h5_text", {}, ValueError, "cannot open as HDF5"),
        ("h5_trunc", {}, ValueError, "the file is truncated"),
        ("h5_no_Rs", {}, ValueError, "missing group(s) ['Rs']"),
        ("h5_missing_pair", {}, ValueError, "group 'ts' holds 2 pairs but 'xs' holds 3"),
        ("h5_no_ratios", {"ratio_threshold": 0.8}, ValueError, "needs the 'ratios' group"),
        ("h5", {"ratio_threshold": float("nan")}, ValueError, "ratio_threshold: expected a positive number"),
        ("h5", {"max_matches": 0}, ValueError, "max_matches: expected a positive integer"),
    ],
)
def test_oanet_hdf5_bad_files(files, key, kwargs, exc, match):
    path = files.get(key, files["dir"] / "nope.hdf5")
    with pytest.raises(exc) as info:
        OANetHDF5Dataset(path, cache=False, **kwargs)
    assert match in str(info.value)


def test_oanet_hdf5_bad_dataset_inside(files, tmp_path):
    path = _write_oanet(tmp_path / "bad_xs.hdf5")
    with h5py.File(path, "a") as h:
        del h["xs"]["1"]
        h["xs"].create_dataset("1", data=np.zeros((1, 5, 3), np.float32))
    ds = OANetHDF5Dataset(path, cache=False)
    assert ds[0]["x"].shape == (100, 4)
    with pytest.raises(ValueError, match=r"bad_xs.hdf5: 'xs/1' has shape \(1, 5, 3\)"):
        ds[1]


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(num_matches=(10, 5)), "num_matches: low must not exceed high"),
        (dict(num_matches=(0, 5)), "num_matches: expected values >= 1"),
        (dict(num_matches="many"), "num_matches: expected a (low, high) pair"),
        (dict(inlier_ratio=(float("nan"), 0.5)), "inlier_ratio: expected a finite number"),
        (dict(inlier_ratio=(0.0, 0.5)), "inlier_ratio: expected a range inside (0, 1]"),
        (dict(noise_sigma_px=(-1.0, 1.0)), "noise_sigma_px: expected non-negative values"),
        (dict(max_rotation_deg=float("inf")), "max_rotation_deg: expected a finite number"),
        (dict(focal_range=(0.0, 100.0)), "focal_range: expected positive values"),
        (dict(image_sizes=((0, 480),)), "image_sizes"),
        (dict(outlier_mix={"uniforn": 1.0}), "outlier_mix"),
        (dict(mutual_prob_inlier=2.0), "mutual_prob_inlier: expected a probability"),
    ],
)
def test_synthetic_config_bad_values(kwargs, match):
    with pytest.raises(ValueError) as info:
        SyntheticConfig(**kwargs)
    assert match in str(info.value)


def test_synthetic_config_from_dict_errors():
    with pytest.raises(ValueError, match="unknown keys"):
        SyntheticConfig.from_dict({"inlier_raito": [0.2, 0.4]})
    with pytest.raises(ValueError, match="expected a mapping"):
        SyntheticConfig.from_dict([("num_matches", [1, 2])])


@pytest.mark.parametrize(
    "key, exc, match",
    [
        ("weights_junk", ValueError, "not a file written by torch.save"),
        ("weights_trunc", ValueError, "corrupt or truncated?"),
        ("weights_empty", ValueError, "the file is empty"),
        ("weights_shape", ValueError, "do not fit the model config"),
        ("weights_badkey", ValueError, "invalid model_conf"),
        ("weights_newer", ValueError, "newer than this nacnet supports"),
        ("weights_foreign", ValueError, "not a nacnet weights file"),
        ("missing", FileNotFoundError, "weights file not found"),
        ("folder", IsADirectoryError, "got a directory"),
    ],
)
def test_bad_weights_files(files, key, exc, match):
    path = files.get(key, files["dir"] / "nope.pt")
    with pytest.raises(exc) as info:
        load_pretrained(path, "cpu")
    assert match in str(info.value) and str(path) in str(info.value)


# ----------------------------------------------------------------------------------------------
# 4. training faults


def _tiny_train_raw(steps: int, **train) -> dict:
    """A dim-16 model on 32 small synthetic pairs, one thread, no progress bar or TensorBoard."""
    return {
        "name": "hostile",
        "seed": 3,
        "model": {"dim": 16, "num_res_blocks": 1, "num_nac_blocks": 2, "mute_noise": True},
        "loss": {"blocks": "all", "noise": False},
        "data": {
            "train": {
                "sources": {
                    "syn": {"type": "synthetic", "num_pairs": 32, "seed": 11, "config": {"num_matches": [60, 120]}}
                },
                "max_matches": 100,
                "clean_inliers": True,
            },
            "val": {"sources": {}, "batch_size": 4},
        },
        "train": {
            "steps": steps,
            "batch_size": 4,
            "lr": 1e-3,
            "val_every": 0,
            "checkpoint_every": 5,
            "log_every": 5,
            "threads": 1,
            "progress": False,
            "tensorboard": False,
            "device": "cpu",
            **train,
        },
    }


def test_training_skips_nan_inf_loss_and_nan_gradient(tmp_path, monkeypatch):
    """NaN loss (step 1), inf loss (step 3), finite loss with a NaN gradient (step 4): each step is
    skipped and logged, training goes on, the count is in the summary and the checkpoint."""
    from nacnet.config import resolve_config
    from nacnet.losses import NACNetLoss
    from nacnet.training import checkpoint as ckpt
    from nacnet.training import train

    forward = NACNetLoss.forward
    calls = {"n": 0}

    def patched(self, pred, batch):
        out = forward(self, pred, batch)
        i, calls["n"] = calls["n"], calls["n"] + 1
        s = out["total"]
        if i == 1:
            out["total"] = s * float("nan")
        elif i == 3:
            out["total"] = s * float("inf")
        elif i == 4:
            out["total"] = s + torch.sqrt(s - s)  # value s, gradient inf * 0 = NaN
        return out

    monkeypatch.setattr(NACNetLoss, "forward", patched)
    out = tmp_path / "run"
    summary = train(resolve_config(_tiny_train_raw(7)), out_dir=out)
    assert summary["steps"] == 7 and summary["num_skipped"] == 3 and summary["skipped_steps"] == [1, 3, 4]
    assert "optimizer step skipped" in (out / "train.log").read_text()
    rows = [json.loads(r) for r in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows if r["type"] == "skipped"] == [1, 3, 4]
    assert ckpt.load_checkpoint(out / "last.pt")["num_skipped"] == 3
    final = torch.load(out / "weights.pt", weights_only=True)["state_dict"]
    assert all(torch.isfinite(v).all() for v in final.values())


# (a failed checkpoint write keeping the last good one: tests/training/test_checkpoint.py, one home)


# ----------------------------------------------------------------------------------------------
# 5. properties (hypothesis)

_pix = st.floats(-1e4, 1e4, allow_nan=False, allow_infinity=False, width=64)


@PROPS
@given(
    n=st.integers(0, 60),
    data=st.data(),
    f=st.floats(1.0, 1e5),
    cx=st.floats(-1e3, 1e3),
    skew=st.floats(-5.0, 5.0),
    oracle_model=st.booleans(),
    repeat=st.booleans(),
    exponent=st.sampled_from([0, 0, 0, 3, 20, 300]),
)
def test_property_api_never_crashes_never_nan_pose(n, data, f, cx, skew, oracle_model, repeat, exponent):
    """Any finite input with a valid K: a result dict that never presents NaN as a pose, or (only
    for keypoints far beyond any image, here scaled by 10**exponent) the ValueError on their
    magnitude; never an error from inside torch."""
    k0 = data.draw(arrays(np.float64, (n, 2), elements=_pix)) * 10.0**exponent
    k1 = data.draw(arrays(np.float64, (n, 2), elements=_pix))
    if repeat and n:
        k0[:] = k0[0]
    K = np.array([[f, skew, cx], [0.0, 1.1 * f, -cx], [0.0, 0.0, 1.0]])
    m = _ORACLE if oracle_model else _MODEL
    try:
        res = estimate_relative_pose(k0, k1, K, K, model=m)
    except ValueError as exc:
        assert "in magnitude; expected at most 1e+06" in str(exc) and np.abs(k0).max() / f > 1e5
        return
    assert_no_nan_pose(res)
    assert res["inliers"].shape == (n,)


_MODEL, _ORACLE = tiny_model(), tiny_model(all_inlier=True)


@PROPS
@given(seed=st.integers(0, 2**16), noise=st.floats(0.0, 2.0), outliers=st.integers(0, 100))
def test_property_api_permutation_equivariant(seed, noise, outliers):
    """Permuting the matches permutes the scores and leaves the network's E unchanged (up to
    sign; float32 summation order)."""
    k0, k1, _, _ = scene(100, seed, noise)
    rng = np.random.default_rng(seed)
    k0 = np.r_[k0, rng.uniform(0, 640, (outliers, 2))]
    k1 = np.r_[k1, rng.uniform(0, 480, (outliers, 2))]
    perm = rng.permutation(len(k0))
    a = estimate_relative_pose(k0, k1, K_A, K_B, model=_MODEL)
    b = estimate_relative_pose(k0[perm], k1[perm], K_A, K_B, model=_MODEL)
    assert np.allclose(a["scores"][perm], b["scores"], atol=1e-5)
    d = min(np.abs(a["E_raw"] - b["E_raw"]).max(), np.abs(a["E_raw"] + b["E_raw"]).max())
    assert d < 1e-3
    assert a["success"] == b["success"]


_c32 = st.floats(-2.0, 2.0, allow_nan=False, allow_infinity=False, width=32)
_m32 = st.integers(1, 40).flatmap(lambda n: arrays(np.float32, (n, 4), elements=_c32))
_rot = arrays(np.float64, 3, elements=st.floats(-1.5, 1.5, width=64))
_trans = arrays(np.float64, 3, elements=st.floats(-1, 1, width=64)).filter(lambda t: np.linalg.norm(t) > 1e-3)


def _Rt(aa: np.ndarray, t: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
    R = torch.linalg.matrix_exp(torch.tensor([[0, -aa[2], aa[1]], [aa[2], 0, -aa[0]], [-aa[1], aa[0], 0]]))
    return R, torch.tensor(t / np.linalg.norm(t))


@PROPS
@given(x=_m32, data=st.data(), aa=_rot, t=_trans)
def test_property_geometry_float32_finite(x, data, aa, t):
    """float32 inputs (the network's dtype), as tests/geometry/test_properties.py does in float64:
    the eight-point, OTM, the distances and the pose are finite; OTM output is on the geometry."""
    w = data.draw(arrays(np.float32, len(x), elements=st.floats(0.0, 10.0, width=32)))
    xt = torch.tensor(x)
    E8 = weighted_eight_point(xt, torch.tensor(w))
    assert E8.dtype == torch.float32 and torch.isfinite(E8).all()
    R, tt = _Rt(aa, t)
    E = essential_from_pose(R, tt).float()
    out = optimal_triangulation(E, xt)
    assert torch.isfinite(out).all()
    assert epipolar_residual(E.double(), out.double()).abs().max() < 1e-3
    for fn in (symmetric_epipolar_distance, sampson_distance):
        d = fn(E, xt)
        assert torch.isfinite(d).all() and (d >= 0).all()
    Rp, tp, _, _ = pose_from_essential(E[None], xt[None])
    assert torch.isfinite(Rp).all() and torch.isfinite(tp).all()


@PROPS
@given(
    x=st.integers(1, 40).flatmap(lambda n: arrays(np.float64, (n, 4), elements=st.floats(-2, 2, width=64))),
    pts=st.integers(1, 20).flatmap(lambda n: arrays(np.float64, (n, 3), elements=st.floats(-1, 1, width=64))),
    noise=st.floats(0.0, 3e-3),
    aa=_rot,
    t=_trans,
)
def test_property_inlier_labels_consistent(x, pts, noise, aa, t):
    """SPEC labels on random matches plus noisy projections of 3D points: finite noise-free
    points; every inlier's noise-free point is on the geometry and within the threshold (mean
    displacement over the two views) of its match."""
    R, tt = _Rt(aa, t)
    X0 = np.column_stack([pts[:, :2], 5.0 + 3.0 * pts[:, 2]])
    X1 = X0 @ R.numpy().T + tt.numpy()
    X0, X1 = X0[X1[:, 2] > 0.5], X1[X1[:, 2] > 0.5]
    proj = np.column_stack([X0[:, :2] / X0[:, 2:], X1[:, :2] / X1[:, 2:]])
    proj += noise * np.sin(np.arange(proj.size)).reshape(proj.shape)  # deterministic, bounded by noise
    xt = torch.tensor(np.concatenate([x, proj]))
    labels, x_clean = inlier_labels(essential_from_pose(R, tt), xt, R, tt)
    assert torch.isfinite(x_clean).all() and labels.dtype == torch.bool
    if labels.any():
        E = essential_from_pose(R, tt)
        assert epipolar_residual(E, x_clean[labels]).abs().max() < 1e-8
        d = x_clean - xt
        disp = 0.5 * (d[:, :2].norm(dim=-1) + d[:, 2:].norm(dim=-1))  # SPEC: mean over the views
        assert (disp[labels] <= 3e-3 + 1e-12).all()
