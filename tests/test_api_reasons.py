"""Every failure reason and warning of :mod:`nacnet.api`, pinned by its exact text (issue 27).

Each test builds the input that must trigger one branch of ``estimate_from_normalized``'s reason
chain (module docstring of :mod:`nacnet.api`, "Degeneracy checks") and compares the whole string.
Where a reason quotes a number, the test recomputes it independently with numpy (the spread of
the points across their best-fit line, the median Sampson distance to the returned ``E_raw``) and
checks the pixel equivalent at the mean focal length of K0 and K1 (870 px here).

Triggers: too few matches; a monkeypatched solver that returns NaN; a model that calls every
match an outlier and ``min_inliers`` above the inlier count; all points at one pixel of view 1;
uniform noise; a plane; a pure rotation; 7 distinct matches repeated; points behind camera 0
(exactly on the epipolar geometry, so every other check passes) with ``min_inliers`` above the
number in front; a pure rotation with ``checks=False`` (no inlier in front); 40 of 100 inliers in
front (weak cheirality); 12 or 25 inliers (few inliers); subsampling (the note and the
``UserWarning``). The hostile-input checklist (``test_hostile_inputs.py``) holds the bad inputs;
this file holds the contract of the reasons.
"""

from __future__ import annotations

import re
import warnings

import numpy as np
import pytest
import torch
from helpers import K_A, K_B, project, rotation_np, scene, tiny_model

import nacnet.models.nacnet as nacnet_model
from nacnet.api import estimate_relative_pose, estimate_relative_pose_batch

FOCAL = 0.25 * (800.0 + 780.0 + 950.0 + 950.0)  # the mean focal length the reasons quote pixels at
NUM = r"(\d\.\d\de[+-]\d\d) normalized \((\d+\.\d\d) px\)"  # api._fmt with a focal length


def behind_scene(n_front: int, n_behind: int, seed: int = 0):
    """``n_front`` points in front of both cameras, then ``n_behind`` points behind camera 0 (on
    the backward ray, so the matches satisfy the true epipolar constraint exactly) but in front
    of camera 1. Each match is in front of both cameras under exactly one of the four poses of
    E, so the true pose keeps ``n_front`` and another candidate may keep more."""
    rng = np.random.default_rng(seed)
    R = rotation_np(rng, 20.0)
    t = rng.normal(size=3)
    t /= np.linalg.norm(t)
    X = np.column_stack([rng.uniform(-2, 2, n_front), rng.uniform(-1.5, 1.5, n_front), rng.uniform(4, 8, n_front)])
    back: list[np.ndarray] = []
    while len(back) < n_behind:
        d = -rng.uniform(0.3, 3.0) * np.array([rng.uniform(-0.4, 0.4), rng.uniform(-0.3, 0.3), 1.0])
        if (R @ d + t)[2] > 0.2:
            back.append(d)
    Xb = np.array(back).reshape(-1, 3)
    assert (Xb[:, 2] < 0).all() and ((Xb @ R.T + t)[:, 2] > 0).all()
    k0 = np.r_[project(X, K_A), project(Xb, K_A)]
    k1 = np.r_[project(X @ R.T + t, K_B), project(Xb @ R.T + t, K_B)]
    return k0, k1, R, t


def in_front_np(R: np.ndarray, t: np.ndarray, k0: np.ndarray, k1: np.ndarray) -> int:
    """Matches whose two depths (least squares ``d1 h1 = d0 R h0 + t``) are both positive."""
    h0, h1 = normalized(k0, K_A), normalized(k1, K_B)
    n = 0
    for a, b in zip(h0, h1):
        d0, d1 = np.linalg.lstsq(np.column_stack([R @ a, -b]), -t, rcond=None)[0]
        n += int(d0 > 0 and d1 > 0)
    return n


def normalized(k: np.ndarray, K: np.ndarray) -> np.ndarray:
    return np.linalg.solve(K, np.column_stack([k, np.ones(len(k))]).T).T


def median_sampson_np(E: np.ndarray, k0: np.ndarray, k1: np.ndarray, inliers: np.ndarray) -> float:
    """Lower median (torch.nanmedian's) over the inliers of the Sampson distance (not squared)."""
    h0, h1 = normalized(k0, K_A), normalized(k1, K_B)
    l1, l0 = h0 @ E.T, h1 @ E
    r = np.einsum("ij,ij->i", h1, l1)
    d = np.abs(r) / np.sqrt(l1[:, 0] ** 2 + l1[:, 1] ** 2 + l0[:, 0] ** 2 + l0[:, 1] ** 2)
    v = np.sort(d[inliers])
    return float(v[(len(v) - 1) // 2])


def spread_np(k: np.ndarray, K: np.ndarray) -> float:
    """Standard deviation of normalized points across their best-fit line (smallest principal axis)."""
    p = normalized(k, K)[:, :2]
    return float(np.sqrt(max(np.linalg.eigvalsh(np.cov(p.T, bias=True))[0], 0.0)))


def check_number(text: str, value: float, rel: float = 6e-3) -> None:
    """``text`` is ``"<v> normalized (<px> px)"`` with v ~ ``value`` (3 digits) and px = v x FOCAL."""
    m = re.fullmatch(NUM, text)
    assert m, text
    v, px = float(m[1]), float(m[2])
    assert v == pytest.approx(value, rel=rel, abs=1e-12), (text, value)
    assert px == pytest.approx(value * FOCAL, rel=rel, abs=6e-3), (text, value * FOCAL)


def assert_failure(res: dict) -> None:
    assert res["success"] is False and res["warning"] == ""
    assert res["E"] is None and res["R"] is None and res["t"] is None and res["num_cheirality"] == 0


def all_outlier_model():
    """A dim-16 NACNet whose outlier logit is forced high: every match an outlier."""
    m = tiny_model(all_inlier=True)
    with torch.no_grad():
        m.blocks[-1].cls_head[2].bias[0] = 30.0
    return m


# ----------------------------------------------------------------------------------------------
# failure reasons, in the order of the chain


@pytest.mark.parametrize("n", [0, 1, 7])
def test_reason_too_few_matches(oracle, n):
    k0, k1, _, _ = scene(10, seed=1)
    res = estimate_relative_pose(k0[:n], k1[:n], K_A, K_B, model=oracle)
    assert_failure(res)
    assert res["reason"] == f"only {n} match(es); the eight-point solver needs at least 8"
    assert res["num_matches"] == n and res["num_inliers"] == 0 and res["inliers"].shape == (n,)


def test_reason_non_finite_solver(oracle, monkeypatch):
    """The network's weighted eight-point returns NaN: the first check after the match count."""
    solver = nacnet_model.weighted_eight_point
    monkeypatch.setattr(nacnet_model, "weighted_eight_point", lambda x, w: solver(x, w) * float("nan"))
    k0, k1, _, _ = scene(100, seed=1)
    res = estimate_relative_pose(k0, k1, K_A, K_B, model=oracle)
    assert_failure(res)
    assert res["reason"] == "the solver returned a non-finite E" and res["E_raw"] is None
    # also when min_inliers could not be met: the non-finite E is the reason quoted
    res = estimate_relative_pose(k0, k1, K_A, K_B, model=oracle, min_inliers=1000)
    assert res["reason"] == "the solver returned a non-finite E"


def test_reason_too_few_predicted_inliers(oracle):
    k0, k1, _, _ = scene(100, seed=1)
    res = estimate_relative_pose(k0, k1, K_A, K_B, model=all_outlier_model())
    assert_failure(res)
    assert res["num_inliers"] == 0 and not res["inliers"].any()
    assert res["reason"] == "only 0 predicted inlier(s) (outlier probability < 0.5); need at least 5"
    # min_inliers above the count of the all-inlier model: the same branch with the numbers
    res = estimate_relative_pose(k0, k1, K_A, K_B, model=oracle, min_inliers=101)
    assert_failure(res)
    assert res["reason"] == "only 100 predicted inlier(s) (outlier probability < 0.5); need at least 101"
    ok = estimate_relative_pose(k0, k1, K_A, K_B, model=oracle, min_inliers=100)
    assert ok["success"] and ok["reason"] == "" and ok["num_inliers"] == 100


@pytest.mark.parametrize("view", [0, 1])
def test_reason_coincident_points_name_the_view(oracle, view):
    k0, k1, _, _ = scene(60, seed=2)
    one = np.tile([[130.0, 90.0]], (60, 1))
    res = estimate_relative_pose(one if view == 0 else k0, k1 if view == 0 else one, K_A, K_B, model=oracle)
    assert_failure(res)
    assert res["reason"] == (
        f"degenerate: the 60 inliers are collinear or coincide in view {view} "
        "(spread across their best-fit line 0.00e+00 normalized (0.00 px))"
    )


def test_reason_collinear_quotes_the_spread(oracle):
    k0, k1, _, _ = scene(100, seed=10, kind="line", noise_px=0.5)
    res = estimate_relative_pose(k0, k1, K_A, K_B, model=oracle)
    assert_failure(res)
    view = 0 if spread_np(k0, K_A) <= spread_np(k1, K_B) else 1
    m = re.fullmatch(
        rf"degenerate: the 100 inliers are collinear or coincide in view {view} "
        rf"\(spread across their best-fit line ({NUM})\)",
        res["reason"],
    )
    assert m, res["reason"]
    check_number(m[1], min(spread_np(k0, K_A), spread_np(k1, K_B)))


@pytest.mark.parametrize("which", ["oracle", "model"])
def test_reason_noise_quotes_the_median_sampson_distance(oracle, model, which):
    rng = np.random.default_rng(14)
    k0, k1 = rng.uniform(0, 640, (500, 2)), rng.uniform(0, 480, (500, 2))
    res = estimate_relative_pose(k0, k1, K_A, K_B, model=oracle if which == "oracle" else model)
    assert_failure(res)
    m = re.fullmatch(
        rf"E does not fit its own inliers \(median Sampson distance ({NUM})\); "
        "the matches look like noise",
        res["reason"],
    )
    assert m, res["reason"]
    value = median_sampson_np(res["E_raw"], k0, k1, res["inliers"])
    assert value > 1e-2  # the documented threshold INCONSISTENT_MIN
    check_number(m[1], value)


def _residual_pair(reason: str, pattern: str, res: dict, k0: np.ndarray, k1: np.ndarray) -> None:
    m = re.fullmatch(pattern, reason)
    assert m, reason
    fit = float(m[2])  # the rotation / homography residual the reason quotes
    samp = median_sampson_np(res["E_raw"], k0, k1, res["inliers"])
    assert float(m[5]) == pytest.approx(samp, rel=6e-3, abs=1e-12)
    assert fit <= 3.0 * float(m[5]) + 1e-4  # DEGENERATE_RATIO x Sampson + DEGENERATE_ABS


@pytest.mark.parametrize("noise_px", [0.0, 0.5])
def test_reason_pure_rotation(oracle, noise_px):
    k0, k1, _, _ = scene(300, seed=12, kind="rotation", noise_px=noise_px)
    res = estimate_relative_pose(k0, k1, K_A, K_B, model=oracle)
    assert_failure(res)
    _residual_pair(
        res["reason"],
        rf"degenerate: pure rotation \(zero baseline\): one rotation explains the inliers "
        rf"about as well as E \(median residual ({NUM}) vs ({NUM})\); the translation is not observable",
        res,
        k0,
        k1,
    )


@pytest.mark.parametrize("noise_px", [0.0, 0.5])
def test_reason_planar_scene(oracle, noise_px):
    k0, k1, _, _ = scene(300, seed=11, kind="plane", noise_px=noise_px)
    res = estimate_relative_pose(k0, k1, K_A, K_B, model=oracle)
    assert_failure(res)
    _residual_pair(
        res["reason"],
        rf"degenerate: planar scene: one homography explains the inliers about as well as "
        rf"E \(median transfer error ({NUM}) vs ({NUM})\); the eight-point solver cannot determine E "
        "from a plane",
        res,
        k0,
        k1,
    )


@pytest.mark.parametrize("distinct", [6, 7])
def test_reason_rank_deficient(oracle, distinct):
    """``distinct`` < 8 distinct matches repeated 5 times: E is not determined (the solver's
    null space is 9 - distinct dimensional), whatever E the solver returned."""
    k0, k1, _, _ = scene(distinct, seed=9)
    res = estimate_relative_pose(np.tile(k0, (5, 1)), np.tile(k1, (5, 1)), K_A, K_B, model=oracle)
    assert_failure(res)
    assert res["reason"] == (
        "degenerate: the inliers give fewer than 8 independent epipolar constraints "
        "(duplicated or too few distinct matches); E is not determined"
    )


def test_reason_too_few_in_front_of_both_cameras(oracle):
    """40 of 100 exact matches in front of both cameras under the true pose (60 behind camera 0):
    the pose passes with the default min_inliers, fails with min_inliers = 50 > 40."""
    k0, k1, R, t = behind_scene(40, 60)
    res = estimate_relative_pose(k0, k1, K_A, K_B, model=oracle, min_inliers=50)
    assert_failure(res)
    assert res["num_inliers"] == 100
    assert res["reason"] == "only 40 inlier(s) in front of both cameras; need at least 50"


def test_reason_no_inlier_in_front_without_checks(oracle):
    """checks=False (the lineage's protocol): a pure rotation triangulates nothing in front of
    both cameras, the one failure that is left after the inlier count."""
    k0, k1, _, _ = scene(100, seed=12, kind="rotation")
    res = estimate_relative_pose(k0, k1, K_A, K_B, model=oracle, checks=False)
    assert_failure(res)
    assert res["reason"] == "no inlier in front of both cameras (cheirality test)"
    # with the checks the same input is the pure-rotation degeneracy
    assert estimate_relative_pose(k0, k1, K_A, K_B, model=oracle)["reason"].startswith("degenerate: pure rotation")


# ----------------------------------------------------------------------------------------------
# warnings on a returned pose


def _assert_pose(res: dict, R: np.ndarray, t: np.ndarray, tol_deg: float = 1e-3) -> None:
    assert res["success"] is True and res["reason"] == ""
    cos = (np.trace(res["R"] @ R.T) - 1) / 2
    assert np.degrees(np.arccos(np.clip(cos, -1, 1))) < tol_deg
    assert np.degrees(np.arccos(np.clip(abs(res["t"] @ t), -1, 1))) < tol_deg


def test_warning_weak_cheirality(oracle):
    k0, k1, R, t = behind_scene(40, 60)
    res = estimate_relative_pose(k0, k1, K_A, K_B, model=oracle, min_quality=0)
    _assert_pose(res, R, t)  # the true pose keeps the most points in front (40 vs <= 60 split over three)
    assert res["num_cheirality"] == 40 == in_front_np(res["R"], res["t"], k0, k1) and res["num_inliers"] == 100
    assert res["warning"] == "only 40 of 100 inliers are in front of both cameras; the pose may be unreliable"
    k0, k1, R, t = behind_scene(50, 50)  # exactly half in front: no warning (the rule is "fewer than half")
    res = estimate_relative_pose(k0, k1, K_A, K_B, model=oracle, min_quality=0)
    assert res["success"] and res["num_cheirality"] == 50 and res["warning"] == ""


def test_warning_few_inliers(oracle):
    k0, k1, R, t = scene(12, seed=4)
    res = estimate_relative_pose(k0, k1, K_A, K_B, model=oracle, min_quality=0)
    _assert_pose(res, R, t)
    few = (
        "only 12 inliers: too few to tell a geometry from noise (an E can fit up to ~30 random matches); "
        "verify the pose"
    )
    # the refinement (nacnet.refine) takes the top 10 % of the inliers by confidence: 2 of 12 < 5
    assert res["warning"] == few + "; refinement skipped: only 2 selected match(es), need 5; linear pose kept"
    res = estimate_relative_pose(k0, k1, K_A, K_B, model=oracle, min_quality=0, refine=False)
    _assert_pose(res, R, t)
    assert res["warning"] == few
    k0, k1, _, _ = scene(30, seed=4)  # 30 inliers: none (the rule is "fewer than 30")
    assert estimate_relative_pose(k0, k1, K_A, K_B, model=oracle, min_quality=0, refine=False)["warning"] == ""


def test_warnings_are_joined_in_order(oracle):
    """Both warnings of the paper's pipeline (refine=False; no quality gate), weak cheirality first. The selected candidate is not the true pose here
    (10 true points in front, 15 behind camera 0): its count is recounted with numpy."""
    k0, k1, _, _ = behind_scene(10, 15)
    res = estimate_relative_pose(k0, k1, K_A, K_B, model=oracle, refine=False, min_quality=0)
    g = in_front_np(res["R"], res["t"], k0, k1)
    assert res["success"] and res["reason"] == "" and res["num_cheirality"] == g < 12.5
    assert res["warning"] == (
        f"only {g} of 25 inliers are in front of both cameras; the pose may be unreliable; "
        "only 25 inliers: too few to tell a geometry from noise (an E can fit up to ~30 "
        "random matches); verify the pose"
    )


def test_subsampling_note_and_user_warning(oracle):
    k0, k1, R, t = scene(3000, seed=15)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = estimate_relative_pose(k0, k1, K_A, K_B, model=oracle, max_matches=500, seed=3)
    _assert_pose(res, R, t)
    assert res["warning"] == (
        "the network ran on a random subset of 500 of the 3000 matches (seed 3); the others "
        "are scored by their Sampson distance to its E"
    )
    assert [str(w.message) for w in caught if w.category is UserWarning] == [
        "1 pair(s) have more than max_matches=500 matches (up to 3000): the network runs on a random subset of 500 "
        "per pair (seed 3); the other matches are scored by their Sampson distance to the estimated E"
    ]
    # a batch names how many pairs and the largest; the small pair carries no note
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = estimate_relative_pose_batch(
            [k0[:100], k0[:2000], k0], [k1[:100], k1[:2000], k1], K_A, K_B, model=oracle, max_matches=500, seed=3
        )
    assert [str(w.message).split(":")[0] for w in caught if w.category is UserWarning] == [
        "2 pair(s) have more than max_matches=500 matches (up to 3000)"
    ]
    assert res[0]["warning"] == "" and "random subset of 500 of the 2000 matches (seed 3)" in res[1]["warning"]


def test_a_clean_pose_has_no_reason_and_no_warning(oracle):
    k0, k1, R, t = scene(200, seed=4)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        res = estimate_relative_pose(k0, k1, K_A, K_B, model=oracle)
    _assert_pose(res, R, t)
    assert res["warning"] == "" and res["num_cheirality"] == 200


def test_reason_untrusted_quality(oracle):
    """The quality gate (nacnet.quality): a pose that passes every check but scores below
    ``min_quality`` (default QUALITY_MIN = 0.55) is a failure with its own reason; min_quality=0
    returns the same pose. The weak-cheirality scene scores low (measured 0.32)."""
    from nacnet.quality import QUALITY_MIN

    k0, k1, R, t = behind_scene(40, 60)
    res = estimate_relative_pose(k0, k1, K_A, K_B, model=oracle)
    assert res["success"] is False and res["E"] is None and res["R"] is None and res["t"] is None
    assert 0.0 <= res["quality"] < QUALITY_MIN == 0.55
    assert res["reason"] == (
        f"untrusted: quality {res['quality']:.2f} < 0.55 (support {res['support']} of "
        f"{res['num_inliers']} predicted inliers within 1 px, nacnet.quality); the pose is "
        "likely wrong (min_quality=0 returns it anyway)"
    )
    kept = estimate_relative_pose(k0, k1, K_A, K_B, model=oracle, min_quality=0)
    _assert_pose(kept, R, t)
    assert kept["quality"] == res["quality"]
