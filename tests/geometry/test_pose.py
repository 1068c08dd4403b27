import cv2
import numpy as np
import torch
from helpers import essential_np, rotation_np, scene_np

from nacnet.geometry import (
    decompose_essential,
    pose_errors,
    pose_from_essential,
    rotation_angle,
    triangulate_dlt_depths,
    weighted_eight_point,
)


def test_agrees_with_cv2_recoverPose():
    rng = np.random.default_rng(0)
    B, N = 6, 300
    xs, Rs, ts = [], [], []
    for _ in range(B):
        x, R, t, _ = scene_np(rng, N, noise=1e-3)
        x[:60, 2:] = rng.uniform(-0.4, 0.4, (60, 2))  # outliers
        xs.append(x)
        Rs.append(R)
        ts.append(t)
    x = torch.tensor(np.stack(xs))
    mask = torch.rand(B, N) > 0.2
    E = weighted_eight_point(x, mask.double())  # an imperfect, non-rank-2 E (as in use)
    R, t, good, num_good = pose_from_essential(E, x, mask)
    for b in range(B):
        m = mask[b].numpy().astype(np.uint8)[:, None] * 255
        n, Rc, tc, mc = cv2.recoverPose(
            E[b].numpy(), x[b, :, :2].numpy().copy(), x[b, :, 2:].numpy().copy(), np.eye(3), mask=m.copy()
        )
        np.testing.assert_allclose(R[b].numpy(), Rc, atol=1e-9)
        np.testing.assert_allclose(t[b].numpy(), tc[:, 0], atol=1e-9)
        assert int(num_good[b]) == n
        np.testing.assert_array_equal(good[b].numpy(), mc[:, 0] > 0)
    # with the outliers weighted out, the pose is close to the ground truth
    w = mask.double()
    w[:, :60] = 0
    R, t, _, _ = pose_from_essential(weighted_eight_point(x, w), x, mask)
    eR, et = pose_errors(R, t, torch.tensor(np.stack(Rs)), torch.tensor(np.stack(ts)))
    assert eR.max() < 2 and et.max() < 5


def test_cheirality_counts_of_all_four_candidates_agree_with_cv2_triangulatePoints():
    # pose_from_essential triangulates only (R1, t) and (R2, t) and negates the depths for -t:
    # check the four candidates' counts against OpenCV's DLT triangulation of each candidate
    rng = np.random.default_rng(3)
    x, _, _, _ = scene_np(rng, 200, noise=2e-3)
    x[:80, 2:] = rng.uniform(-0.5, 0.5, (80, 2))  # outliers: depths of both signs
    xt = torch.tensor(x)[None]
    E = weighted_eight_point(xt, torch.ones(1, 200, dtype=torch.float64))
    R1, R2, t = decompose_essential(E[0])
    counts = []
    for R, tt in ((R1, t), (R2, t), (R1, -t), (R2, -t)):
        P1 = np.hstack([R.numpy(), tt.numpy()[:, None]])
        X = cv2.triangulatePoints(np.eye(3, 4), P1, x[:, :2].T.copy(), x[:, 2:].T.copy())
        z0 = X[2] / X[3]
        z1 = (P1[2] @ X) / X[3]
        counts.append(int(((z0 > 0) & (z0 < 50) & (z1 > 0) & (z1 < 50)).sum()))
        d0, d1 = triangulate_dlt_depths(xt[0], R, tt)  # the helper itself on the -t candidates
        np.testing.assert_allclose(d0.numpy(), z0, rtol=1e-6, atol=1e-9)
        np.testing.assert_allclose(d1.numpy(), z1, rtol=1e-6, atol=1e-9)
    _, _, good, num_good = pose_from_essential(E, xt)
    assert 0 < min(counts) < max(counts)  # the candidates are told apart
    assert int(num_good[0]) == max(counts)


def test_pose_errors_hand_computed():
    c, s = np.cos(np.deg2rad(10)), np.sin(np.deg2rad(10))
    Rz = torch.tensor([[c, -s, 0], [s, c, 0], [0, 0, 1.0]], dtype=torch.float64)
    I = torch.eye(3, dtype=torch.float64)
    t = torch.tensor([1.0, 0, 0], dtype=torch.float64)
    eR, et = pose_errors(
        torch.stack([Rz, I, I]),
        torch.stack([t, -3 * t, torch.tensor([0, 1.0, 0], dtype=torch.float64)]),
        torch.stack([I, I, I]),
        torch.stack([t, t, t]),
    )
    np.testing.assert_allclose(eR.numpy(), [10, 0, 0], atol=1e-9)
    np.testing.assert_allclose(et.numpy(), [0, 0, 90], atol=1e-9)  # sign folded: -t is 0 deg
    eR, et = pose_errors(
        torch.full((3, 3), float("nan"), dtype=torch.float64), torch.zeros(3, dtype=torch.float64), I, t
    )
    assert float(eR) == 180 and float(et) == 90


def test_rotation_angle_precise_near_zero_and_180():
    rng = np.random.default_rng(1)
    for deg in [1e-4, 0.01, 30, 179.99]:
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        R, _ = cv2.Rodrigues(axis * np.deg2rad(deg))
        np.testing.assert_allclose(float(rotation_angle(torch.tensor(R))), deg, rtol=1e-6)


def test_exact_pose_from_exact_E():
    rng = np.random.default_rng(2)
    x, R, t, _ = scene_np(rng, 100)
    Rp, tp, good, n = pose_from_essential(torch.tensor(essential_np(R, t))[None], torch.tensor(x)[None])
    np.testing.assert_allclose(Rp[0].numpy(), R, atol=1e-10)
    np.testing.assert_allclose(tp[0].numpy(), t, atol=1e-10)
    assert int(n[0]) == 100
    _ = rotation_np
