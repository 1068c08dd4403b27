import cv2
import numpy as np
import pytest
import torch
from helpers import essential_np, rotation_np, scene_np

from nacnet.geometry import (
    epipolar_residual,
    inlier_labels,
    optimal_triangulation,
    triangulate_depths,
    virtual_points,
)


def _cv_correct(F, x):
    c0, c1 = cv2.correctMatches(F, x[None, :, :2].copy(), x[None, :, 2:].copy())
    return np.concatenate([c0[0], c1[0]], -1)


def _random_rank2(rng):
    F = rng.normal(size=(3, 3))
    U, S, Vt = np.linalg.svd(F)
    S[2] = 0
    return U @ np.diag(S) @ Vt


@pytest.mark.parametrize("kind", ["essential", "fundamental"])
def test_agrees_with_cv2_correctMatches(kind, device):
    rng = np.random.default_rng(0)
    B, N = 4, 300
    if kind == "essential":  # normalized coordinates, far-off matches included
        Fs = np.stack([essential_np(rotation_np(rng, 40), rng.normal(size=3)) for _ in range(B)])
        x = rng.uniform(-1, 1, (B, N, 4))
    else:  # random rank-2 matrices on pixel-like coordinates
        Fs = np.stack([_random_rank2(rng) for _ in range(B)])
        x = rng.uniform(-500, 500, (B, N, 4))
        Fs = Fs / np.array([1.0, 1.0, 500.0])[None, :, None] / np.array([1.0, 1.0, 500.0])[None, None, :]
    out = optimal_triangulation(torch.tensor(Fs, device=device), torch.tensor(x, device=device))
    assert out.shape == (B, N, 4) and out.device.type == device.type
    scale = 1.0 if kind == "essential" else 500.0
    for b in range(B):
        ref = _cv_correct(Fs[b], x[b])
        np.testing.assert_allclose(out[b].cpu().numpy() / scale, ref / scale, atol=1e-6)
    res = epipolar_residual(torch.tensor(Fs), out.cpu())
    assert res.abs().max() < 1e-9 * (1 if kind == "essential" else 1e3)


def test_float32_and_unbatched():
    rng = np.random.default_rng(1)
    x, R, t, _ = scene_np(rng, 50, noise=1e-3)
    E = essential_np(R, t)
    out = optimal_triangulation(torch.tensor(E, dtype=torch.float32), torch.tensor(x, dtype=torch.float32))
    assert out.shape == (50, 4) and out.dtype == torch.float32
    np.testing.assert_allclose(out.double().numpy(), _cv_correct(E, x), atol=1e-6)


def test_fixed_points_stay():
    rng = np.random.default_rng(2)
    x, R, t, _ = scene_np(rng, 100)
    out = optimal_triangulation(torch.tensor(essential_np(R, t)), torch.tensor(x))
    np.testing.assert_allclose(out.numpy(), x, atol=1e-10)


def test_triangulated_depths_closed_form():
    rng = np.random.default_rng(3)
    x, R, t, X0 = scene_np(rng, 100)
    z0, z1 = triangulate_depths(torch.tensor(x), torch.tensor(R), torch.tensor(t))
    np.testing.assert_allclose(z0.numpy(), X0[:, 2], rtol=1e-9)
    np.testing.assert_allclose(z1.numpy(), (X0 @ R.T + t)[:, 2], rtol=1e-9)


def test_inlier_labels_per_spec():
    rng = np.random.default_rng(4)
    x, R, t, X0 = scene_np(rng, 300)
    E = essential_np(R, t)
    x_noisy = x.copy()
    x_noisy[:100] += rng.normal(scale=5e-4, size=(100, 4))  # small noise: inliers
    x_noisy[100:200, 2:] += rng.normal(scale=0.05, size=(100, 2))  # large: outliers
    # points behind camera 0 that still satisfy the epipolar constraint exactly: -X projects
    # to the same view-0 point, and X1' = -R X0 + t
    Xb = -X0[200:]
    X1b = Xb @ R.T + t
    x_noisy[200:, 2:] = X1b[:, :2] / X1b[:, 2:]
    labels, x_clean = inlier_labels(
        torch.tensor(E)[None], torch.tensor(x_noisy)[None], torch.tensor(R)[None], torch.tensor(t)[None]
    )
    labels, x_clean = labels[0].numpy(), x_clean[0].numpy()
    ref = _cv_correct(E, x_noisy)
    disp = 0.5 * (
        np.linalg.norm(ref[:, :2] - x_noisy[:, :2], axis=1) + np.linalg.norm(ref[:, 2:] - x_noisy[:, 2:], axis=1)
    )
    # independent depth check of the corrected points with OpenCV's triangulation
    Xh = cv2.triangulatePoints(np.eye(3, 4), np.hstack([R, t[:, None]]), ref[:, :2].T.copy(), ref[:, 2:].T.copy())
    X = (Xh[:3] / Xh[3]).T
    expected = (disp <= 3e-3) & (X[:, 2] > 0) & ((X @ R.T + t)[:, 2] > 0)
    np.testing.assert_array_equal(labels, expected)
    assert labels[:100].mean() > 0.95 and labels[100:200].mean() < 0.2 and not labels[200:].any()
    np.testing.assert_allclose(x_clean[labels], ref[labels], atol=1e-9)
    np.testing.assert_array_equal(x_clean[~labels], x_noisy[~labels])


def test_virtual_points():
    rng = np.random.default_rng(5)
    E = essential_np(rotation_np(rng), rng.normal(size=3))
    v = virtual_points(torch.tensor(E)[None].expand(2, 3, 3))
    assert v.shape == (2, 400, 4)
    g = np.arange(20) * 0.1 - 1.0
    gy, gx = np.meshgrid(g, g, indexing="ij")
    grid = np.column_stack([gx.ravel(), gy.ravel()])
    ref = _cv_correct(E, np.concatenate([grid, grid], 1))
    np.testing.assert_allclose(v[1].numpy(), ref, atol=1e-6)
    assert epipolar_residual(torch.tensor(E), v[0]).abs().max() < 1e-12


def test_degenerate_points_at_the_epipoles():
    R = np.eye(3)
    t = np.array([0.1, 0.2, 1.0])
    E = essential_np(R, t)
    e = t / t[2]  # both epipoles (pure translation)
    x = np.array([[e[0], e[1], 0.3, 0.1], [e[0], e[1], e[0], e[1]], [0.3, 0.1, e[0], e[1]]])
    out = optimal_triangulation(torch.tensor(E), torch.tensor(x)).numpy()
    assert np.isfinite(out).all()
    np.testing.assert_allclose(out, x, atol=1e-12)  # each of these matches already satisfies E
