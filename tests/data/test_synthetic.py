"""Tests of nacnet.data.synthetic against independent references (NumPy float64 geometry,
OpenCV five-point + recoverPose, OpenCV triangulation)."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from nacnet.data.synthetic import (
    GEN_KINDS,
    OUTLIER_KINDS,
    SyntheticConfig,
    SyntheticPairs,
    generate_arrays,
    generate_pair,
)

SMALL = dict(num_matches=(300, 600))
KIND = {k: i for i, k in enumerate(GEN_KINDS)}


def _skew(v):
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]], dtype=float)


def _homog_norm(kpts, K):
    return np.c_[kpts, np.ones(len(kpts))] @ np.linalg.inv(K).T


def _project(X, K):
    x = X @ K.T
    return x[:, :2] / x[:, 2:]


def _rot_angle_deg(R):
    return math.degrees(math.acos(np.clip((np.trace(R) - 1) / 2, -1, 1)))


def _arrays(seed, **conf):
    return generate_arrays(np.random.default_rng(seed), SyntheticConfig(**conf))


# ----------------------------------------------------------------------------- config


@pytest.mark.parametrize(
    "bad, field",
    [
        (dict(inlier_ratio=(0.0, 0.5)), "inlier_ratio"),
        (dict(inlier_ratio=(0.5, 1.2)), "inlier_ratio"),
        (dict(inlier_ratio=(0.8, 0.5)), "inlier_ratio"),
        (dict(focal_range=(0.0, 1000.0)), "focal_range"),
        (dict(focal_range=(-5.0, 1000.0)), "focal_range"),
        (dict(num_matches=(0, 10)), "num_matches"),
        (dict(num_matches=(10.5, 20)), "num_matches"),
        (dict(max_rotation_deg=-1.0), "max_rotation_deg"),
        (dict(noise_sigma_px=(-1.0, 1.0)), "noise_sigma_px"),
        (dict(noise_dof=0.0), "noise_dof"),
        (dict(image_sizes=()), "image_sizes"),
        (dict(image_sizes=((640,),)), "image_sizes"),
        (dict(outlier_mix={"uniforn": 1.0}), "outlier_mix"),
        (dict(outlier_mix={"uniform": 0.0}), "outlier_mix"),
        (dict(outlier_mix={"uniform": -1.0}), "outlier_mix"),
        (dict(portrait_prob=1.5), "portrait_prob"),
        (dict(depth_range=(2.0, 5.0)), "depth_range"),
        (dict(baseline_range=(0.0, 1.0)), "baseline_range"),
        (dict(near_epipolar_side="front"), "near_epipolar_side"),
        (dict(focal_range=(3000.0, 4000.0), fov_range_deg=(60.0, 90.0)), "focal"),
        (dict(inlier_ratio="high"), "inlier_ratio"),
    ],
)
def test_config_rejects_bad_values(bad, field):
    with pytest.raises(ValueError, match=field):
        SyntheticConfig(**bad)


def test_config_from_dict_and_unknown_keys():
    cfg = SyntheticConfig.from_dict({"inlier_ratio": [0.2, 0.4], "max_rotation_deg": 10})
    assert cfg.inlier_ratio == (0.2, 0.4) and cfg.max_rotation_deg == 10.0
    assert SyntheticConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="unknown keys"):
        SyntheticConfig.from_dict({"inlier_raito": [0.2, 0.4]})
    with pytest.raises(ValueError, match="num_pairs"):
        SyntheticPairs(cfg, num_pairs=-1)
    with pytest.raises(ValueError, match="seed"):
        SyntheticPairs(cfg, num_pairs=3, seed=-2)
    with pytest.raises(ValueError, match="rng"):
        generate_arrays(123, cfg)


# ----------------------------------------------------------------------------- geometry


@pytest.mark.parametrize("seed", range(6))
def test_clean_inliers_are_exact_projections_and_epipolar(seed):
    a = _arrays(seed, noise_sigma_px=(0.0, 0.0), **SMALL)
    R, t, K0, K1 = a["R"], a["t"], a["K0"], a["K1"]
    assert abs(np.linalg.norm(t) - 1) < 1e-12
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-12) and np.linalg.det(R) > 0
    inl = a["gen_inlier"]
    X0 = a["points3d"][inl]
    X1 = X0 @ R.T + t
    assert (X0[:, 2] > 0).all() and (X1[:, 2] > 0).all()
    assert np.allclose(a["kpts0"][inl], _project(X0, K0), atol=1e-9, rtol=0)
    assert np.allclose(a["kpts1"][inl], _project(X1, K1), atol=1e-9, rtol=0)
    # all outlier kpts0 are projections of scene points in front of camera 0 too
    assert (a["points3d"][:, 2] > 0).all()
    assert np.allclose(a["kpts0"][~inl], _project(a["points3d"][~inl], K0), atol=1e-9, rtol=0)
    E = _skew(t) @ R
    E /= np.linalg.norm(E)
    x0, x1 = _homog_norm(a["kpts0"][inl], K0), _homog_norm(a["kpts1"][inl], K1)
    assert np.abs(np.einsum("ni,ij,nj->n", x1, E, x0)).max() < 1e-9
    for k, size in (("kpts0", a["image_size0"]), ("kpts1", a["image_size1"])):
        w, h = size
        assert (a[k] >= 0).all() and (a[k][:, 0] <= w - 1).all() and (a[k][:, 1] <= h - 1).all()


def test_noise_sigma_matches_config():
    res = []
    for seed in range(4):
        a = _arrays(seed, noise_sigma_px=(1.5, 1.5), num_matches=(1500, 1500), inlier_ratio=(0.8, 0.8))
        inl = a["gen_inlier"]
        X0 = a["points3d"][inl]
        # keypoints clipped at the image border are not pure noise: skip those near the border
        for k, X, K, (w, h) in (
            ("kpts0", X0, a["K0"], a["image_size0"]),
            ("kpts1", X0 @ a["R"].T + a["t"], a["K1"], a["image_size1"]),
        ):
            p = _project(X, K)
            far = (p[:, 0] > 10) & (p[:, 0] < w - 11) & (p[:, 1] > 10) & (p[:, 1] < h - 11)
            res.append((a[k][inl] - p)[far])
        assert a["noise_sigma_px"] == 1.5
    res = np.concatenate(res)
    assert abs(res.mean()) < 0.05
    assert abs(res.std() - 1.5) < 0.05


@pytest.mark.parametrize("seed", range(5))
def test_opencv_recovers_pose_from_clean_inliers(seed):
    a = _arrays(seed, noise_sigma_px=(0.0, 0.0), **SMALL)
    inl = a["gen_inlier"]
    x0 = _homog_norm(a["kpts0"][inl], a["K0"])[:, :2]
    x1 = _homog_norm(a["kpts1"][inl], a["K1"])[:, :2]
    E, mask = cv2.findEssentialMat(x0, x1, np.eye(3), method=cv2.RANSAC, prob=0.999, threshold=1e-4)
    assert E is not None
    _, R, t, _ = cv2.recoverPose(E[:3], x0, x1, np.eye(3), mask=mask)
    err_R = _rot_angle_deg(R @ a["R"].T)
    err_t = math.degrees(math.acos(min(1.0, abs(float(t.ravel() @ a["t"])))))
    assert err_R < 1.0 and err_t < 1.0, (err_R, err_t)


def test_rotation_and_intrinsics_within_ranges():
    cfg = dict(max_rotation_deg=12.0, focal_range=(400.0, 1200.0), **SMALL)
    sizes = SyntheticConfig().image_sizes
    allowed = set(sizes) | {(h, w) for w, h in sizes}
    seen_portrait = False
    for seed in range(30):
        a = _arrays(seed, **cfg)
        assert _rot_angle_deg(a["R"]) <= 12.0 + 1e-9
        for K, (w, h) in ((a["K0"], a["image_size0"]), (a["K1"], a["image_size1"])):
            assert (w, h) in allowed
            seen_portrait |= h > w
            assert 400.0 <= K[0, 0] <= 1200.0 and K[0, 0] == K[1, 1]
            assert K[0, 1] == 0 and np.array_equal(K[2], [0, 0, 1])
            assert abs(K[0, 2] - (w - 1) / 2) <= 0.02 * w + 1e-9
            assert abs(K[1, 2] - (h - 1) / 2) <= 0.02 * h + 1e-9
            fov = 2 * math.degrees(math.atan(0.5 * max(w, h) / K[0, 0]))
            assert 30.0 - 1e-6 <= fov <= 100.0 + 1e-6
    assert seen_portrait
    a = _arrays(0, same_camera_prob=1.0, **SMALL)
    assert np.array_equal(a["K0"], a["K1"]) and a["image_size0"] == a["image_size1"]


# ----------------------------------------------------------------------------- outliers


def test_outlier_share_and_kind_mix():
    mix = {"uniform": 0.3, "near_epipolar": 0.2, "clustered": 0.2, "repeated": 0.2, "near_miss": 0.1}
    counts = np.zeros(len(GEN_KINDS))
    for seed in range(12):
        a = _arrays(seed, inlier_ratio=(0.25, 0.25), outlier_mix=mix, num_matches=(800, 1200))
        n = len(a["gen_inlier"])
        assert a["gen_inlier"].sum() == round(0.25 * n)
        assert np.array_equal(a["gen_inlier"], a["gen_kind"] == 0)
        assert not a["gen_inlier"][: a["gen_inlier"].sum()].all()  # shuffled
        counts += np.bincount(a["gen_kind"], minlength=len(GEN_KINDS))
    share = counts[1:] / counts[1:].sum()
    for k, want in mix.items():
        # a few near-epipolar / repeated / near-miss ones fall back to uniform at image borders
        assert abs(share[OUTLIER_KINDS.index(k)] - want) < 0.04, (k, share)
    a = _arrays(0, inlier_ratio=(1.0, 1.0), **SMALL)
    assert a["gen_inlier"].all()
    a = _arrays(0, inlier_ratio=(0.05, 0.05), num_matches=(1000, 1000))
    assert a["gen_inlier"].sum() == 50


def _epipolar_setup(a):
    F = np.linalg.inv(a["K1"]).T @ _skew(a["t"]) @ a["R"] @ np.linalg.inv(a["K0"])
    l = np.c_[a["kpts0"], np.ones(len(a["kpts0"]))] @ F.T
    l /= np.linalg.norm(l[:, :2], axis=1, keepdims=True)
    dist = np.abs(np.einsum("ni,ni->n", np.c_[a["kpts1"], np.ones(len(a["kpts1"]))], l))
    return l, dist


def _cheirality_cv2(a, sel):
    """Depth signs of the matches triangulated by OpenCV (normalized coordinates)."""
    x0 = _homog_norm(a["kpts0"][sel], a["K0"])[:, :2].T
    x1 = _homog_norm(a["kpts1"][sel], a["K1"])[:, :2].T
    P0 = np.c_[np.eye(3), np.zeros(3)]
    P1 = np.c_[a["R"], a["t"]]
    Xh = cv2.triangulatePoints(P0, P1, x0, x1)
    X = (Xh[:3] / Xh[3]).T
    return (X[:, 2] > 0) & ((X @ a["R"].T + a["t"])[:, 2] > 0)


def test_near_epipolar_outliers_on_the_line_but_displaced():
    cfg = SyntheticConfig(
        noise_sigma_px=(0.0, 0.0), outlier_mix={"near_epipolar": 1.0}, inlier_ratio=(0.3, 0.3), num_matches=(600, 600)
    )
    agree = total = 0
    for seed in range(6):
        s = generate_pair(np.random.default_rng(seed), cfg)
        a = generate_arrays(np.random.default_rng(seed), cfg)
        sel = a["gen_kind"] == KIND["near_epipolar"]
        assert sel.sum() > 0.8 * (~a["gen_inlier"]).sum()
        _, dist = _epipolar_setup(a)
        assert dist[sel].max() <= 0.5 + 1e-6
        assert not a["gen_inlier"][sel].any() and not s["gen_inlier"][torch.from_numpy(sel)].any()
        X1 = a["points3d"][sel] @ a["R"].T + a["t"]
        vis = X1[:, 2] > 0
        true1 = _project(X1[vis], a["K1"])
        assert np.linalg.norm(a["kpts1"][sel][vis] - true1, axis=1).min() >= 10.0 - 0.5
        # SPEC labels cannot see the position along the line: they follow cheirality alone
        lab = s["labels"].numpy()[sel]
        agree += (lab == _cheirality_cv2(a, sel)).sum()
        total += sel.sum()
    assert agree / total > 0.97


def test_near_epipolar_behind_is_labelled_outlier():
    cfg = SyntheticConfig(
        noise_sigma_px=(0.0, 0.0),
        outlier_mix={"near_epipolar": 1.0},
        near_epipolar_side="behind",
        inlier_ratio=(0.3, 0.3),
        num_matches=(600, 600),
    )
    n_ne = n_lab = 0
    for seed in range(5):
        s = generate_pair(np.random.default_rng(seed), cfg)
        a = generate_arrays(np.random.default_rng(seed), cfg)
        sel = a["gen_kind"] == KIND["near_epipolar"]
        _, dist = _epipolar_setup(a)
        assert dist[sel].max() <= 0.5 + 1e-6
        assert not _cheirality_cv2(a, sel).any()
        n_ne += sel.sum()
        n_lab += s["labels"].numpy()[sel].sum()
    assert n_ne > 500 and n_lab == 0


def test_near_miss_repeated_clustered():
    cfg = SyntheticConfig(
        noise_sigma_px=(0.0, 0.0),
        inlier_ratio=(0.2, 0.2),
        num_matches=(1000, 1000),
        outlier_mix={"near_miss": 1.0, "repeated": 1.0, "clustered": 1.0},
    )
    for seed in range(4):
        s = generate_pair(np.random.default_rng(seed), cfg)
        a = generate_arrays(np.random.default_rng(seed), cfg)
        kind, labels = a["gen_kind"], s["labels"].numpy()
        # near-miss: first-order mean OTM displacement in the configured band, labelled outlier
        nm = kind == KIND["near_miss"]
        E = _skew(a["t"]) @ a["R"]
        x0, x1 = _homog_norm(a["kpts0"][nm], a["K0"]), _homog_norm(a["kpts1"][nm], a["K1"])
        r = np.abs(np.einsum("ni,ij,nj->n", x1, E, x0))
        g1 = np.linalg.norm((x0 @ E.T)[:, :2], axis=1)
        g0 = np.linalg.norm((x1 @ E)[:, :2], axis=1)
        mean_disp = r * (g0 + g1) / (2 * (g0**2 + g1**2)) / 3e-3
        assert nm.sum() > 0 and mean_disp.min() > 1.3 and mean_disp.max() < 5.5
        assert not labels[nm].any()
        # repeated: kpts1 = true projection + a shift of the configured length
        rep = kind == KIND["repeated"]
        true1 = _project(a["points3d"][rep] @ a["R"].T + a["t"], a["K1"])
        shift = np.linalg.norm(a["kpts1"][rep] - true1, axis=1)
        assert rep.sum() > 0 and shift.min() >= 15 - 1e-6 and shift.max() <= 150 + 1e-6
        # a group shares its shift vector: few distinct shifts for many matches
        uniq = np.unique(np.round(np.abs(a["kpts1"][rep] - true1), 6), axis=0)
        assert len(uniq) <= rep.sum() / 3
        # clustered: kpts1 in tight blobs
        cl = a["kpts1"][kind == KIND["clustered"]]
        d = np.linalg.norm(cl[:, None] - cl[None], axis=-1)
        assert ((d < 40).sum(1) >= 3).mean() > 0.9
        assert not a["gen_inlier"][nm | rep | (kind == KIND["clustered"])].any()


# ----------------------------------------------------------------------------- labels, ratios


def test_sample_dict_and_spec_labels_at_zero_noise():
    cfg = SyntheticConfig(noise_sigma_px=(0.0, 0.0), **SMALL)
    for seed in range(3):
        s = generate_pair(np.random.default_rng(seed), cfg, name="x")
        a = generate_arrays(np.random.default_rng(seed), cfg)
        n = len(a["gen_inlier"])
        for k in (
            "name",
            "x",
            "kpts0",
            "kpts1",
            "K0",
            "K1",
            "R",
            "t",
            "E",
            "labels",
            "x_clean",
            "ratios",
            "mutual",
            "image_size0",
            "image_size1",
            "gen_inlier",
            "gen_kind",
            "points3d",
        ):
            assert k in s
        assert s["x"].shape == (n, 4) and s["labels"].shape == (n,) and s["labels"].dtype == torch.bool
        assert np.allclose(s["kpts0"].numpy(), a["kpts0"].astype(np.float32))
        assert np.array_equal(s["gen_inlier"].numpy(), a["gen_inlier"])
        assert s["image_size0"].tolist() == list(a["image_size0"])
        assert s["labels"][s["gen_inlier"]].all()
        # x is K^-1 [u, v, 1] of the keypoints
        x0 = _homog_norm(a["kpts0"], a["K0"])[:, :2]
        assert np.allclose(s["x"][:, :2].numpy(), x0, atol=1e-5)


def test_ratios_and_mutual_informative_but_imperfect():
    a = _arrays(0, num_matches=(2000, 2000), inlier_ratio=(0.5, 0.5))
    r, inl = a["ratios"], a["gen_inlier"]
    assert (r > 0).all() and (r <= 1).all()
    keep = r < 0.8
    assert keep[inl].mean() > 0.8 and keep[~inl].mean() < 0.5
    assert (r[inl] > 0.8).any() and (r[~inl] < 0.6).any()  # overlap
    assert a["mutual"][inl].mean() > a["mutual"][~inl].mean() + 0.3


# ----------------------------------------------------------------------------- reproducibility


def _same(s, t):
    assert s.keys() == t.keys()
    for k in s:
        if torch.is_tensor(s[k]):
            assert torch.equal(s[k], t[k]), k
        else:
            assert s[k] == t[k], k


def test_determinism_and_no_global_rng():
    cfg = SyntheticConfig(**SMALL)
    np_state, torch_state = np.random.get_state()[1].copy(), torch.random.get_rng_state().clone()
    ds = SyntheticPairs(cfg, num_pairs=5, seed=3)
    later = ds[4]
    first = [ds[i] for i in range(5)]
    _same(later, first[4])
    _same(first[2], SyntheticPairs(cfg, num_pairs=5, seed=3)[2])
    _same(ds[-1], first[4])
    assert first[0]["name"] == "synthetic/3-0"
    other = SyntheticPairs(cfg, num_pairs=5, seed=4)[0]
    assert not torch.equal(other["R"], first[0]["R"])
    assert not torch.equal(first[0]["R"], first[1]["R"])
    assert np.array_equal(np_state, np.random.get_state()[1])
    assert torch.equal(torch_state, torch.random.get_rng_state())
    with pytest.raises(IndexError):
        ds[5]


def test_dataloader_workers_match_direct_indexing():
    ds = SyntheticPairs(SyntheticConfig(num_matches=(200, 300)), num_pairs=6, seed=11)
    loader = DataLoader(ds, batch_size=None, shuffle=False, num_workers=2)
    items = list(loader)
    assert len(items) == 6
    for i, s in enumerate(items):
        _same(s, ds[i])


def test_student_t_noise_has_heavier_tails():
    def residuals(dof):
        a = _arrays(5, noise_sigma_px=(1.0, 1.0), noise_dof=dof, num_matches=(2000, 2000), inlier_ratio=(0.9, 0.9))
        inl = a["gen_inlier"]
        p = _project(a["points3d"][inl], a["K0"])
        w, h = a["image_size0"]
        far = (p[:, 0] > 30) & (p[:, 0] < w - 31) & (p[:, 1] > 30) & (p[:, 1] < h - 31)
        return (a["kpts0"][inl] - p)[far].ravel()

    gauss, heavy = residuals(None), residuals(3.0)
    # share beyond 4 sigma: ~6e-5 for a Gaussian, ~2.8% for Student-t(3)
    assert (np.abs(gauss) > 4).mean() < 0.003
    assert (np.abs(heavy) > 4).mean() > 0.01


def test_config_is_frozen_and_replace_revalidates():
    import dataclasses

    cfg = SyntheticConfig()
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.inlier_ratio = (0.0, 0.5)
    assert dataclasses.replace(cfg, max_rotation_deg=5).max_rotation_deg == 5.0
    with pytest.raises(ValueError, match="inlier_ratio"):
        dataclasses.replace(cfg, inlier_ratio=(0.0, 0.5))
