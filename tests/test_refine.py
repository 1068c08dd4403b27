"""nacnet.refine (issue 28): the RANSAC-free refinement after the network.

References are independent of the code under test: the synthetic ground truth (numpy), PoseLib
called directly here on *pixel* coordinates with the real pinhole cameras and a pixel loss
scale (the module calls it on normalized coordinates with unit-focal cameras), numpy sorting for
the selection, and the degeneracy reasons of the api's documented checks.
"""

from __future__ import annotations

import numpy as np
import poselib
import pytest
import torch
from helpers import K_A, K_B, pixel_scene, rotation_np, tiny_model

from nacnet.api import estimate_relative_pose, estimate_relative_pose_batch
from nacnet.geometry import pose_errors
from nacnet.refine import REFINE_LOSS, REFINE_SCALE_PX, refine_poses, select_trusted


def noisy_pair(seed: int = 0, n: int = 300, noise_px: float = 1.0, outliers: float = 0.3):
    """Pixel matches of a general scene with Gaussian noise and a share of uniform outliers."""
    rng = np.random.default_rng(seed)
    k0, k1, R, t = pixel_scene(rng, n, noise_px)
    out = rng.random(n) < outliers
    k1[out] = rng.uniform([0, 0], [640, 480], size=(int(out.sum()), 2))
    return k0, k1, R, t, ~out


def normalized(k: np.ndarray, K: np.ndarray) -> np.ndarray:
    return (k - K[:2, 2]) / [K[0, 0], K[1, 1]]


def perturb(R: np.ndarray, t: np.ndarray, rng: np.random.Generator, deg: float = 3.0):
    Rp = rotation_np(rng, deg) @ R
    tp = t + np.deg2rad(deg) * rng.normal(size=3)
    return Rp, tp / np.linalg.norm(tp)


def err(R, t, R_gt, t_gt) -> float:
    eR, et = pose_errors(torch.as_tensor(R), torch.as_tensor(t), torch.as_tensor(R_gt), torch.as_tensor(t_gt))
    return max(float(eR), float(et))


def test_refinement_from_a_perturbed_start_approaches_the_truth_and_equals_poselib():
    rng = np.random.default_rng(1)
    k0, k1, R, t, inl = noisy_pair(seed=1)
    R0, t0 = perturb(R, t, rng, 4.0)
    x = np.column_stack([normalized(k0, K_A), normalized(k1, K_B)])
    n = len(x)
    focal = 0.25 * (K_A[0, 0] + K_A[1, 1] + K_B[0, 0] + K_B[1, 1])
    sel = torch.from_numpy(inl)[None]  # refine on the true inliers
    out = refine_poses(
        torch.from_numpy(x)[None],
        torch.from_numpy(R0)[None],
        torch.from_numpy(t0)[None],
        sel,
        torch.tensor([True]),
        torch.ones(1, n, dtype=torch.bool),
        torch.tensor([focal]),
    )
    Rr, tr = out["R"][0].numpy(), out["t"][0].numpy()
    assert bool(out["refined"][0]) and out["fallback"] == [""]
    assert err(Rr, tr, R, t) < 0.5 * err(R0, t0, R, t)
    assert err(Rr, tr, R, t) < 1.0
    # independent reference: PoseLib on pixels with the real cameras; it divides the pixel loss
    # scale by the mean of the two focal lengths, as the module does with the pair's mean focal
    cams = [
        {"model": "PINHOLE", "width": 640, "height": 480, "params": [K[0, 0], K[1, 1], K[0, 2], K[1, 2]]}
        for K in (K_A, K_B)
    ]
    pose = poselib.CameraPose()
    pose.R, pose.t = R0, t0
    f_pl = 2.0 / (1.0 / (0.5 * (K_A[0, 0] + K_A[1, 1])) + 1.0 / (0.5 * (K_B[0, 0] + K_B[1, 1])))
    ref, _ = poselib.refine_relative_pose(
        k0[inl],
        k1[inl],
        pose,
        cams[0],
        cams[1],
        {"loss_type": REFINE_LOSS, "loss_scale": REFINE_SCALE_PX * f_pl / focal},
    )
    t_ref = np.asarray(ref.t) / np.linalg.norm(ref.t)
    assert np.abs(Rr - np.asarray(ref.R)).max() < 1e-7
    assert np.abs(tr - t_ref).max() < 1e-7


def test_select_trusted_top_fraction_matches_a_numpy_argsort():
    rng = np.random.default_rng(2)
    B, N = 3, 50
    conf = rng.random((B, N)).astype(np.float32)
    mask = np.ones((B, N), bool)
    mask[1, 40:] = False  # a shorter pair (padding)
    sel = select_trusted(
        torch.from_numpy(conf), torch.zeros(B, N, dtype=torch.bool), torch.from_numpy(mask), "top", 0.3
    ).numpy()
    for b in range(B):
        n = int(mask[b].sum())
        k = int(np.ceil(0.3 * n))
        expect = np.zeros(N, bool)
        expect[np.argsort(-conf[b, :n], kind="stable")[:k]] = True
        assert (sel[b] == expect).all()
    inl = torch.from_numpy(rng.random((B, N)) < 0.5)
    assert (
        select_trusted(torch.from_numpy(conf), inl, torch.from_numpy(mask), "inliers").numpy() == (inl.numpy() & mask)
    ).all()
    with pytest.raises(ValueError, match="top_fraction"):
        select_trusted(torch.from_numpy(conf), inl, torch.from_numpy(mask), "top", 0.0)


@pytest.fixture(scope="module")
def oracle():
    return tiny_model(all_inlier=True)


def test_api_keeps_the_linear_pose_and_the_switch_gives_the_papers_output(oracle):
    k0, k1, R, t, _ = noisy_pair(seed=3, n=1000, outliers=0.0, noise_px=1.0)  # 100 matches refined
    res = estimate_relative_pose(k0, k1, K_A, K_B, model=oracle, min_quality=0)
    raw = estimate_relative_pose(k0, k1, K_A, K_B, model=oracle, refine=False, min_quality=0)
    assert res["success"] and raw["success"] and res["refined"] and not raw["refined"]
    # the raw output's pose is the linear one, and the refined call keeps it unchanged
    for a, b in (("R", "R_linear"), ("t", "t_linear"), ("E", "E_linear")):
        assert np.allclose(raw[a], raw[b]) and np.allclose(res[b], raw[a], atol=1e-12)
    # the refinement improves the noisy linear pose (Gaussian 1 px noise, every match an inlier)
    assert err(res["R"], res["t"], R, t) < err(raw["R"], raw["t"], R, t)
    # E of the result is [t]x R of the refined pose (independent: numpy cross-product matrix)
    tx = np.array([[0, -res["t"][2], res["t"][1]], [res["t"][2], 0, -res["t"][0]], [-res["t"][1], res["t"][0], 0]])
    E = tx @ res["R"]
    E /= np.linalg.norm(E)
    assert min(np.abs(E - res["E"]).max(), np.abs(E + res["E"]).max()) < 1e-9


def test_batched_equals_single(oracle):
    pairs = [noisy_pair(seed=s, n=n, outliers=0.0) for s, n in ((4, 120), (5, 300), (6, 200))]
    batch = estimate_relative_pose_batch(
        [p[0] for p in pairs], [p[1] for p in pairs], K_A, K_B, model=oracle, min_quality=0
    )
    for p, b in zip(pairs, batch):
        s = estimate_relative_pose(p[0], p[1], K_A, K_B, model=oracle, min_quality=0)
        assert s["success"] == b["success"] and s["refined"] == b["refined"]
        for k in ("R", "t", "R_linear", "t_linear"):
            assert np.abs(s[k] - b[k]).max() < 1e-6, k
        assert abs(s["quality"] - b["quality"]) < 1e-5 and s["support"] == b["support"]


@pytest.mark.parametrize("kind, reason", [("plane", "planar"), ("rotation", "pure rotation"), ("line", "collinear")])
def test_degenerate_inputs_keep_their_errors(oracle, kind, reason):
    from helpers import scene

    k0, k1, _, _ = scene(200, seed=7, kind=kind)
    for refine in (True, False):
        res = estimate_relative_pose(k0, k1, K_A, K_B, model=oracle, refine=refine)
        assert not res["success"] and reason in res["reason"]
        assert res["R"] is None and res["R_linear"] is None and not res["refined"]


def test_too_few_matches_and_bad_options(oracle):
    k0, k1, _, _, _ = noisy_pair(seed=8, n=7)
    res = estimate_relative_pose(k0, k1, K_A, K_B, model=oracle)
    assert not res["success"] and "at least 8" in res["reason"] and res["quality"] == 0.0
    with pytest.raises(ValueError, match="refine"):
        estimate_relative_pose(k0, k1, K_A, K_B, model=oracle, refine="yes")
    with pytest.raises(ValueError, match="min_quality"):
        estimate_relative_pose(k0, k1, K_A, K_B, model=oracle, min_quality=2.0)


def test_a_diverging_or_unsupported_refinement_falls_back_with_a_warning(oracle, monkeypatch):
    import nacnet.refine as nr

    k0, k1, _, _, _ = noisy_pair(seed=9, outliers=0.0)
    base = estimate_relative_pose(k0, k1, K_A, K_B, model=oracle, refine=False, min_quality=0)
    monkeypatch.setattr(nr, "_poselib_refine", lambda x, R, t, *a: (np.full((3, 3), np.nan), t, {}))
    res = estimate_relative_pose(k0, k1, K_A, K_B, model=oracle, min_quality=0)
    assert res["success"] and not res["refined"] and "diverged" in res["warning"]
    assert np.allclose(res["R"], base["R"]) and np.allclose(res["t"], base["t"])
    # a "refined" pose far from every match (90 deg off) has no support: rejected
    wrong = rotation_np(np.random.default_rng(0), 1.0) @ np.diag([1.0, -1.0, -1.0])
    monkeypatch.setattr(nr, "_poselib_refine", lambda x, R, t, *a: (wrong @ R, t, {}))
    res = estimate_relative_pose(k0, k1, K_A, K_B, model=oracle, min_quality=0)
    assert res["success"] and not res["refined"] and "rejected" in res["warning"]
    assert np.allclose(res["R"], base["R"])


# ----------------------------------------------------------------------------------------------
# independent float64 reference: a plain numpy Levenberg-Marquardt on the robust Sampson cost


def _skew_np(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _expm_so3(w: np.ndarray) -> np.ndarray:
    th = np.linalg.norm(w)
    if th < 1e-300:
        return np.eye(3)
    k = _skew_np(w / th)
    return np.eye(3) + np.sin(th) * k + (1 - np.cos(th)) * k @ k


def _sampson_residuals(R: np.ndarray, t: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Signed Sampson residuals ``x1^T E x0 / sqrt(|(E x0)_12|^2 + |(E^T x1)_12|^2)`` (numpy float64)."""
    E = _skew_np(t) @ R
    a = np.column_stack([x[:, :2], np.ones(len(x))])
    b = np.column_stack([x[:, 2:], np.ones(len(x))])
    Ea, Etb = a @ E.T, b @ E
    return np.sum(b * Ea, 1) / np.sqrt(Ea[:, 0] ** 2 + Ea[:, 1] ** 2 + Etb[:, 0] ** 2 + Etb[:, 1] ** 2)


def _cauchy_cost(r: np.ndarray, s: float) -> float:
    return float(np.sum(s * s * np.log1p((r / s) ** 2)))


def _tangent(t: np.ndarray) -> np.ndarray:
    a = np.eye(3)[np.argmin(np.abs(t))]
    b1 = np.cross(t, a)
    b1 /= np.linalg.norm(b1)
    return np.column_stack([b1, np.cross(t, b1)])


def _reference_refine(x: np.ndarray, R: np.ndarray, t: np.ndarray, s: float, iters: int = 200):
    """LM with IRLS weights 1 / (1 + r^2 / s^2) on a numeric (central difference) Jacobian: a
    stationary point of sum s^2 log(1 + r^2 / s^2) over R in SO(3), t on the unit sphere."""

    def params(R0, t0, d):
        t1 = t0 + _tangent(t0) @ d[3:]
        return _expm_so3(d[:3]) @ R0, t1 / np.linalg.norm(t1)

    lam = 1e-3
    cost = _cauchy_cost(_sampson_residuals(R, t, x), s)
    for _ in range(iters):
        r = _sampson_residuals(R, t, x)
        J = np.empty((len(x), 5))
        for k in range(5):
            d = np.zeros(5)
            d[k] = 1e-7
            J[:, k] = (_sampson_residuals(*params(R, t, d), x) - _sampson_residuals(*params(R, t, -d), x)) / 2e-7
        w = 1.0 / (1.0 + (r / s) ** 2)
        H, g = J.T @ (J * w[:, None]), J.T @ (w * r)
        step = np.linalg.solve(H + lam * np.diag(np.diag(H)), -g)
        Rn, tn = params(R, t, step)
        cn = _cauchy_cost(_sampson_residuals(Rn, tn, x), s)
        if cn < cost:
            R, t, cost, lam = Rn, tn, cn, lam * 0.3
            if np.abs(step).max() < 1e-13:
                break
        else:
            lam *= 10.0
            if lam > 1e12:
                break
    return R, t, cost


@pytest.mark.parametrize("seed", [11, 12])
def test_refinement_on_true_inliers_reaches_the_float64_optimum(seed):
    """From a perturbed start, refine_poses on the true inliers lands on the minimum of the robust
    Sampson cost found by an independent numpy float64 optimizer, whose cost is below the truth's."""
    rng = np.random.default_rng(seed)
    k0, k1, R, t, inl = noisy_pair(seed=seed, n=400, noise_px=0.5, outliers=0.3)
    R0, t0 = perturb(R, t, rng, 8.0)
    x = np.column_stack([normalized(k0, K_A), normalized(k1, K_B)])
    focal = 0.25 * (K_A[0, 0] + K_A[1, 1] + K_B[0, 0] + K_B[1, 1])
    out = refine_poses(
        torch.from_numpy(x)[None],
        torch.from_numpy(R0)[None],
        torch.from_numpy(t0)[None],
        torch.from_numpy(inl)[None],
        torch.tensor([True]),
        torch.ones(1, len(x), dtype=torch.bool),
        torch.tensor([focal], dtype=torch.float64),
    )
    assert bool(out["refined"][0])
    Rr, tr = out["R"][0].numpy(), out["t"][0].numpy()
    s = REFINE_SCALE_PX / focal
    Rq, tq, cost_ref = _reference_refine(x[inl], R0, t0, s)
    cost = _cauchy_cost(_sampson_residuals(Rr, tr, x[inl]), s)
    assert err(Rr, tr, Rq, tq) < 1e-4  # degrees
    assert abs(cost - cost_ref) <= 1e-9 * cost_ref + 1e-18
    assert cost <= _cauchy_cost(_sampson_residuals(R, t, x[inl]), s)  # the optimum, below the truth
    assert cost < _cauchy_cost(_sampson_residuals(R0, t0, x[inl]), s)
    assert err(Rr, tr, R, t) < 0.5 * err(R0, t0, R, t)


def test_cuda_equals_cpu(cuda_device, oracle):
    """The device follows the model: the refinement (PoseLib on the host) and the quality on CUDA
    give the CPU's result."""
    k0, k1, R, t, _ = noisy_pair(seed=13, n=1000, outliers=0.0)
    cpu = estimate_relative_pose(k0, k1, K_A, K_B, model=oracle, min_quality=0)
    m = tiny_model(all_inlier=True).to(cuda_device)
    gpu = estimate_relative_pose(torch.tensor(k0, device=cuda_device), k1, K_A, K_B, model=m, min_quality=0)
    assert gpu["success"] and gpu["refined"] == cpu["refined"]
    for k in ("R", "t", "R_linear", "t_linear"):
        assert np.abs(gpu[k] - cpu[k]).max() < 1e-5, k
    assert abs(gpu["quality"] - cpu["quality"]) < 1e-4
