import cv2
import numpy as np
import pytest
import torch
from helpers import essential_np, scene_np

from nacnet.geometry import (
    epipolar_residual,
    essential_from_pose,
    sampson_distance,
    skew,
    symmetric_epipolar_distance,
    to_normalized,
    to_pixels,
)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("B,N", [(1, 1), (3, 50)])
def test_to_normalized_matches_opencv(B, N, dtype, device):
    rng = np.random.default_rng(1)
    K = np.stack(
        [
            np.array([[f, 0, cx], [0, f * 1.1, cy], [0, 0, 1]])
            for f, cx, cy in zip(rng.uniform(300, 1500, B), rng.uniform(200, 800, B), rng.uniform(200, 600, B))
        ]
    )
    kpts = rng.uniform(0, 1000, (B, N, 2))
    x = to_normalized(torch.tensor(kpts, dtype=dtype, device=device), torch.tensor(K, device=device))
    assert x.shape == (B, N, 2) and x.dtype == dtype and x.device.type == device.type
    for b in range(B):
        ref = cv2.undistortPoints(kpts[b][:, None], K[b], None)[:, 0]
        tol = 1e-5 if dtype == torch.float32 else 1e-12
        np.testing.assert_allclose(x[b].cpu().double().numpy(), ref, atol=tol)
    back = to_pixels(x, torch.tensor(K, device=device))
    np.testing.assert_allclose(back.cpu().double().numpy(), kpts, atol=1e-3 if dtype == torch.float32 else 1e-9)


def test_to_normalized_with_skew_is_inverse_K():
    K = np.array([[800.0, 3.0, 300.0], [0.0, 780.0, 250.0], [0.0, 0.0, 1.0]])
    kpts = np.random.default_rng(0).uniform(0, 600, (40, 2))
    ref = (np.linalg.inv(K) @ np.column_stack([kpts, np.ones(40)]).T).T
    x = to_normalized(torch.tensor(kpts), torch.tensor(K)).numpy()
    np.testing.assert_allclose(x, ref[:, :2] / ref[:, 2:], atol=1e-12)


def test_unbatched_and_bad_shapes():
    K = torch.tensor([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    assert to_normalized(torch.zeros(7, 2), K).shape == (7, 2)
    with pytest.raises(ValueError, match="kpts"):
        to_normalized(torch.zeros(7, 3), K)
    with pytest.raises(ValueError, match="K"):
        to_normalized(torch.zeros(7, 2), torch.eye(4))
    with pytest.raises(ValueError, match="floating"):
        to_normalized(torch.zeros(7, 2, dtype=torch.int64), K)
    with pytest.raises(ValueError, match="batch"):
        to_normalized(torch.zeros(3, 7, 2), K.expand(2, 3, 3))


def test_essential_from_pose_closed_form(device):
    rng = np.random.default_rng(2)
    xs, Rs, ts = zip(*[scene_np(rng, 30)[:3] for _ in range(4)])
    R = torch.tensor(np.stack(Rs), device=device)
    t = torch.tensor(np.stack(ts), device=device) * 3.0  # any length
    E = essential_from_pose(R, t)
    for b in range(4):
        np.testing.assert_allclose(E[b].cpu().numpy(), essential_np(Rs[b], ts[b]), atol=1e-12)
    r = epipolar_residual(E, torch.tensor(np.stack(xs), device=device))
    assert r.abs().max() < 1e-12
    np.testing.assert_allclose(torch.linalg.matrix_norm(E).cpu().numpy(), 1.0, atol=1e-12)
    v = torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64)
    w = torch.tensor([-2.0, 0.5, 4.0], dtype=torch.float64)
    np.testing.assert_allclose((skew(v) @ w).numpy(), np.cross(v.numpy(), w.numpy()))


def _point_line_dist(pt, line):
    return abs(line[0] * pt[0] + line[1] * pt[1] + line[2]) / np.hypot(line[0], line[1])


def test_symmetric_epipolar_and_sampson_hand_computed():
    rng = np.random.default_rng(3)
    x, R, t, _ = scene_np(rng, 20, noise=2e-3)
    E = essential_np(R, t)
    sym = symmetric_epipolar_distance(torch.tensor(E), torch.tensor(x)).numpy()
    samp = sampson_distance(torch.tensor(E), torch.tensor(x)).numpy()
    for i in range(len(x)):
        x0 = np.array([x[i, 0], x[i, 1], 1.0])
        x1 = np.array([x[i, 2], x[i, 3], 1.0])
        d1 = _point_line_dist(x1, E @ x0)  # view-1 point to its epipolar line
        d0 = _point_line_dist(x0, E.T @ x1)
        np.testing.assert_allclose(sym[i], d0**2 + d1**2, rtol=1e-9)
        r = x1 @ E @ x0
        ref = r**2 / ((E @ x0)[0] ** 2 + (E @ x0)[1] ** 2 + (E.T @ x1)[0] ** 2 + (E.T @ x1)[1] ** 2)
        np.testing.assert_allclose(samp[i], ref, rtol=1e-9)
    # Sampson approximates the squared OTM correction (first order)
    c0, c1 = cv2.correctMatches(E, x[None, :, :2].copy(), x[None, :, 2:].copy())
    otm = ((c0[0] - x[:, :2]) ** 2).sum(-1) + ((c1[0] - x[:, 2:]) ** 2).sum(-1)
    np.testing.assert_allclose(samp, otm, rtol=2e-2)
