"""Rendered pairs (nacnet.data.rendered) against independent references: the plane homography
(cv2.warpPerspective), a brute-force float64 reprojection and z-buffer, PoseLib, a hand-built
occlusion scene, and bit-exact seeds."""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np
import pytest
import torch

from nacnet.data import rendered as rd


def _texture(h: int, w: int, seed: int = 0) -> np.ndarray:
    """A colour texture with detail at several scales (SIFT finds keypoints everywhere)."""
    rng = np.random.default_rng(seed)
    img = np.zeros((h, w, 3), np.float32)
    for cells, amp in ((4, 90.0), (12, 60.0), (40, 40.0)):
        img += amp * cv2.resize(
            rng.standard_normal((cells, cells * w // h, 3)).astype(np.float32), (w, h), interpolation=cv2.INTER_CUBIC
        )
    return np.clip(img + 128, 0, 255).astype(np.uint8)


# no photometric change (for exact comparisons)
IDENTITY = {
    "exposure": (1.0, 1.0),
    "gamma": (1.0, 1.0),
    "color_gain": (1.0, 1.0),
    "blur_prob": 0.0,
    "noise_sigma": (0.0, 0.0),
    "jpeg_prob": 0.0,
}


def _plane_scene():
    w0, h0, w1, h1 = 160, 120, 176, 132
    K0, K1 = rd.intrinsics(w0, h0, 60.0, (0.01, -0.01)), rd.intrinsics(w1, h1, 75.0)
    n = np.array([0.25, -0.15, -1.0])
    n /= np.linalg.norm(n)
    P = np.array([0.0, 0.0, 1.0])
    depth = rd.plane_depth(rd.pixel_rays(K0, w0, h0), n, P)
    R = rd._rotation(np.array([0.2, 1.0, 0.1]), math.radians(12.0))
    t = np.array([-0.25, 0.03, 0.05])
    return w0, h0, w1, h1, K0, K1, n, P, depth, R, t


def test_one_plane_view_equals_warp_perspective():
    w0, h0, w1, h1, K0, K1, n, P, depth, R, t = _plane_scene()
    tex = _texture(h0, w0)
    out = rd.render_view(tex, depth, K0, K1, R, t, (w1, h1))
    # plane n.X = c in camera 0: X1 = (R + t n^T / c) X0, the homography from view 0 to view 1
    c = float(n @ P)
    H = K1 @ (R + np.outer(t, n) / c) @ np.linalg.inv(K0)
    u, v = np.meshgrid(np.arange(w1, dtype=np.float64), np.arange(h1, dtype=np.float64))
    q = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(H).T
    qx, qy = q[..., 0] / q[..., 2], q[..., 1] / q[..., 2]
    in0 = (qx >= 0) & (qx <= w0 - 1) & (qy >= 0) & (qy <= h0 - 1)
    vis = out["visible"]
    assert vis[in0].mean() > 0.97  # what is inside view 0 is rendered, not filler
    assert not vis[~in0 & ((qx < -1) | (qx > w0) | (qy < -1) | (qy > h0))].any()
    err = np.hypot(out["map_x"] - qx, out["map_y"] - qy)[vis & in0]
    assert err.max() < 0.5  # pixel error of the geometry (the acceptance bound)
    assert err.max() < 1e-2  # in fact the fixed-point steps converge far below it
    ref = cv2.warpPerspective(tex, H, (w1, h1), flags=cv2.INTER_LINEAR)
    m = vis & in0
    m[:2], m[-2:], m[:, :2], m[:, -2:] = False, False, False, False
    diff = np.abs(out["image"].astype(np.int32) - ref.astype(np.int32))[m]
    assert diff.mean() < 0.5 and np.percentile(diff, 99) <= 2
    # outside view 0: filler texture, never flat black
    hole = ~vis
    assert hole.any() and out["image"][hole].std() > 10


def _scene_pair(seed: int = 3, **conf):
    cfg = rd.RenderedConfig(
        **{
            "size0": (200, 200),
            "max_keypoints": 400,
            "num_foreground": (2, 3),
            "baseline_range": (0.2, 1.0),
            "min_true_inliers": 0,
            **conf,
        }
    )
    photo = _texture(240, 320, seed=11)
    for k in range(20):
        s = rd.render_pair(np.random.default_rng([seed, k]), photo, cfg, return_scene=True)
        if s is not None and s["true_inliers"] >= 40:
            return s
    raise AssertionError("no rendered pair with 40 true inliers in 20 draws")


def test_labels_equal_brute_force_reprojection():
    s = _scene_pair()
    sc = s["scene"]
    K0, K1, R, t = sc["K0"], sc["K1"], sc["R"], sc["t"]
    d0 = sc["depth0"]
    h0, w0 = d0.shape
    w1, h1 = sc["size1"]
    k0, k1 = s["kpts0"].double().numpy(), s["kpts1"].double().numpy()
    # every scene point of view 0 (pixel centres), in camera 1: the brute-force z-buffer's input
    u, v = np.meshgrid(np.arange(w0, dtype=np.float64), np.arange(h0, dtype=np.float64))
    f0, c0 = (K0[0, 0], K0[1, 1]), (K0[0, 2], K0[1, 2])
    Xs = np.stack([(u - c0[0]) / f0[0] * d0, (v - c0[1]) / f0[1] * d0, d0], -1).reshape(-1, 3)
    Xs1 = Xs @ R.T + t
    ps = Xs1[:, :2] / Xs1[:, 2:] * (K1[0, 0], K1[1, 1]) + (K1[0, 2], K1[1, 2])
    checked = agree = 0
    for i in range(len(k0)):
        x, y = k0[i]
        ix, iy = math.floor(x), math.floor(y)
        if not (0 <= ix < w0 - 1 and 0 <= iy < h0 - 1):
            continue
        q = d0[iy : iy + 2, ix : ix + 2]
        if q.max() > q.min() * 1.02:
            continue  # at a depth discontinuity the keypoint's depth is ambiguous
        fx, fy = x - ix, y - iy
        z = q[0, 0] * (1 - fx) * (1 - fy) + q[0, 1] * fx * (1 - fy) + q[1, 0] * (1 - fx) * fy + q[1, 1] * fx * fy
        X = np.array([(x - c0[0]) / f0[0] * z, (y - c0[1]) / f0[1] * z, z])
        X1 = R @ X + t
        p = np.array([K1[0, 0] * X1[0] / X1[2] + K1[0, 2], K1[1, 1] * X1[1] / X1[2] + K1[1, 2]])
        inside = X1[2] > 0 and -0.5 <= p[0] <= w1 - 0.5 and -0.5 <= p[1] <= h1 - 0.5
        # hidden when a scene point lands within a pixel of it, more than 3 % nearer
        near = np.abs(ps - p).max(axis=1) < 1.0
        hidden = bool((Xs1[near, 2] < X1[2] * 0.97).any())
        visible = inside and not hidden
        true_match = visible and np.hypot(*(k1[i] - p)) <= 3.0
        checked += 1
        agree += true_match == bool(s["true_match"][i])
        if visible and bool(s["visible"][i]):
            assert np.hypot(*(k1[i] - p)) == pytest.approx(float(s["reproj_px"][i]), abs=1e-3)
    assert checked > 200
    assert agree / checked > 0.98  # pixel-edge cases of the occlusion test aside
    # the epipolar labels are the SPEC's (make_sample on the same matches)
    from nacnet.data.sample import make_sample

    ref = make_sample(R, t, kpts0=k0, kpts1=k1, K0=K0, K1=K1)
    assert torch.equal(ref["labels"], s["labels"])


def test_poselib_on_true_inliers_recovers_the_drawn_pose():
    poselib = pytest.importorskip("poselib")
    s = _scene_pair(
        seed=5,
        **IDENTITY,
        size0=(480, 480),
        max_keypoints=1500,
        fov_deg=(40.0, 45.0),
        baseline_range=(0.5, 1.0),
        true_match_px=1.0,
    )
    good = (s["labels"] & s["true_match"]).numpy()
    k0 = s["kpts0"].double().numpy()[good]
    k1 = s["kpts1"].double().numpy()[good]

    def cam(K, size):
        return {
            "model": "PINHOLE",
            "width": int(size[0]),
            "height": int(size[1]),
            "params": [K[0, 0], K[1, 1], K[0, 2], K[1, 2]],
        }

    pose, _info = poselib.estimate_relative_pose(
        k0,
        k1,
        cam(s["K0"].numpy(), s["image_size0"]),
        cam(s["K1"].numpy(), s["image_size1"]),
        {"max_epipolar_error": 1.0, "seed": 0},
        {},
    )
    R_est, t_est = np.asarray(pose.R), np.asarray(pose.t)
    R, t = s["R"].numpy(), s["t"].numpy()
    rot_err = rd.rotation_angle_deg(R_est @ R.T)
    cos = abs(float(t_est @ t)) / np.linalg.norm(t_est) / np.linalg.norm(t)
    t_err = math.degrees(math.acos(min(1.0, cos)))
    assert rot_err < 0.1 and t_err < 0.1, (rot_err, t_err, good.sum())


def test_foreground_patch_hides_the_background():
    w, h = 120, 90
    K = rd.intrinsics(w, h, 60.0)
    depth = np.full((h, w), 2.0)
    depth[30:60, 45:75] = 1.0  # a fronto-parallel square, twice as near
    tex = np.full((h, w, 3), 60, np.uint8)
    tex[::2, ::2] = 90  # a textured background
    tex[30:60, 45:75] = 220
    R, t = np.eye(3), np.array([-0.3, 0.0, 0.0])  # camera 1 moves 0.3 to the right
    out = rd.render_view(tex, depth, K, K, R, t, (w, h))
    f = K[0, 0]
    # the square moves by f t / z = 0.15 f px to the left, the background by half that
    s_fg, s_bg = f * 0.3 / 1.0, f * 0.3 / 2.0
    fg1 = np.zeros((h, w), bool)
    fg1[31:58, math.ceil(45 - s_fg) + 1 : math.floor(74 - s_fg)] = True
    assert (out["image"][fg1] == 220).all()  # the square is in front where it moved
    assert np.allclose(out["depth1"][fg1], 1.0, atol=1e-6)
    # background points behind the square in view 1 (between its new and old places) are hidden
    kp0 = np.array(
        [[x, 45.0] for x in range(int(45 - s_fg + s_bg) + 2, int(74 - s_fg + s_bg) - 1) if not 44 <= x <= 75],
        np.float64,
    )
    assert len(kp0) >= 3
    tc = rd.true_correspondences(kp0, kp0, depth, out["depth1"], K, K, R, t, (w, h))
    assert not tc["visible"].any()
    # the same points with the square removed are visible
    flat = np.full((h, w), 2.0)
    out_flat = rd.render_view(tex, flat, K, K, R, t, (w, h))
    assert rd.true_correspondences(kp0, kp0, flat, out_flat["depth1"], K, K, R, t, (w, h))["visible"].all()
    # disoccluded background (seen in view 1, hidden behind the square in view 0) is filler
    dis = np.zeros((h, w), bool)
    dis[35:55, int(75 - s_fg) + 2 : int(75 - s_bg) - 2] = True
    assert dis.any() and not out["visible"][dis].any()


def test_random_depth_has_structure_never_one_plane():
    cfg = rd.RenderedConfig()
    K = rd.intrinsics(80, 60, 60.0)
    for seed in range(5):
        d, info = rd.random_depth(np.random.default_rng(seed), K, 80, 60, cfg)
        assert np.isfinite(d).all() and (d > 0).all()
        # a single plane has affine inverse depth: the least-squares residual would be ~0
        u, v = np.meshgrid(np.arange(80.0), np.arange(60.0))
        A = np.stack([u.ravel(), v.ravel(), np.ones(u.size)], 1)
        res = np.linalg.lstsq(A, 1 / d.ravel(), rcond=None)[1]
        assert info["num_planes"] >= 2 and float(res[0]) / u.size > 1e-6


def test_seeds_reproduce_a_pair_bit_exactly(tmp_path):
    photo = tmp_path / "p.png"
    cv2.imwrite(str(photo), _texture(150, 200, seed=2))
    conf = {"size0": (120, 140), "max_keypoints": 200, "min_true_inliers": 0}
    a = rd.RenderedPairs([photo], conf, num_pairs=2, seed=7, cache=False)[1]
    b = rd.RenderedPairs([photo], conf, num_pairs=2, seed=7, cache=False)[1]
    c = rd.RenderedPairs([photo], conf, num_pairs=2, seed=8, cache=False)[1]
    for k, v in a.items():
        if torch.is_tensor(v):
            assert torch.equal(v, b[k]), k
    assert not torch.equal(a["R"], c["R"])  # another seed, another pair
    a0 = rd.RenderedPairs([photo], conf, num_pairs=2, seed=7, cache=False)[0]
    assert not torch.equal(a["R"], a0["R"])  # another item, another pair
    # the disk cache returns the same sample
    ds = rd.RenderedPairs([photo], conf, num_pairs=2, seed=7, cache_dir=tmp_path / "cache")
    assert ds.fill(progress=False) == 2 and ds.fill(progress=False) == 0  # resumable
    hit = ds[1]
    for k in ("x", "labels", "ratios", "mutual", "R", "t", "E", "virtual", "x_clean", "true_match"):
        assert torch.equal(hit[k], a[k]), k


def test_config_errors():
    with pytest.raises(ValueError, match="unknown keys"):
        rd.RenderedConfig.from_dict({"sise0": 3})
    with pytest.raises(ValueError, match="num_planes"):
        rd.RenderedConfig(num_planes=(1, 2))
    with pytest.raises(ValueError, match="label_rule"):
        dataclasses.replace(rd.RenderedConfig(), label_rule="x")
