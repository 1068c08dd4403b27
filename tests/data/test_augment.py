"""Geometry-exact augmentations: checked against numpy references and against make_sample's
ground truth recomputed from the augmented (x, R, t)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from helpers import essential_np, scene_np

from nacnet.data.augment import (
    PER_MATCH_KEYS,
    Augment,
    random_subset,
    rotate_views,
    rotation_z,
    subset_matches,
    swap_views,
)
from nacnet.data.sample import make_sample
from nacnet.geometry import to_normalized, virtual_points

K0 = np.array([[510.0, 0.0, 330.5], [0.0, 540.0, 238.0], [0.0, 0.0, 1.0]])
K1 = np.array([[620.0, 0.0, 300.0], [0.0, 600.0, 251.5], [0.0, 0.0, 1.0]])


def _to_pixels_np(xy: np.ndarray, K: np.ndarray) -> np.ndarray:
    h = np.column_stack([xy, np.ones(len(xy))]) @ K.T
    return h[:, :2] / h[:, 2:]


def _scene(seed: int = 0, n_exact: int = 60, n_noisy: int = 60, n_out: int = 60, n_behind: int = 10):
    """float64 matches: exact inliers first, then noisy inliers, uniform outliers and matches on
    the epipolar geometry but behind camera 0 (SPEC outliers by cheirality). Returns x, R, t, X0
    (3D points of the exact inliers, camera 0)."""
    rng = np.random.default_rng(seed)
    x, R, t, X0 = scene_np(rng, n_exact + n_noisy + n_behind, noise=0.0, max_deg=25)
    x[n_exact : n_exact + n_noisy] += 4e-4 * rng.normal(size=(n_noisy, 4))
    Xb = -X0[n_exact + n_noisy :]  # behind camera 0: same view-0 ray direction, negative depth
    Xb1 = Xb @ R.T + t
    behind = np.column_stack([Xb[:, :2] / Xb[:, 2:], Xb1[:, :2] / Xb1[:, 2:]])
    out = rng.uniform(-0.6, 0.6, (n_out, 4))
    xx = np.concatenate([x[: n_exact + n_noisy], out, behind])
    return xx, R, t, X0[:n_exact]


def _sample(seed: int = 0, float64: bool = False):
    x, R, t, X0 = _scene(seed)
    s = make_sample(
        R,
        t,
        kpts0=_to_pixels_np(x[:, :2], K0),
        kpts1=_to_pixels_np(x[:, 2:], K1),
        K0=K0,
        K1=K1,
        ratios=np.linspace(0.1, 1.0, len(x)),
        mutual=np.arange(len(x)) % 3 == 0,
        image_size0=(640, 480),
        image_size1=(600, 500),
        name="scene",
    )
    n_exact = len(X0)
    s["points3d"] = torch.from_numpy(np.concatenate([X0, np.full((len(x) - n_exact, 3), np.nan)]))
    if float64:
        s["x"] = torch.from_numpy(x)
        s["x_clean"] = s["x_clean"].double()
        s["x_clean"][:n_exact] = s["x"][:n_exact]  # exact inliers are their own noise-free points
        s["kpts0"] = torch.from_numpy(_to_pixels_np(x[:, :2], K0))
        s["kpts1"] = torch.from_numpy(_to_pixels_np(x[:, 2:], K1))
    return s, n_exact


def _residual(E: np.ndarray, x: np.ndarray) -> np.ndarray:
    x0 = np.column_stack([x[:, :2], np.ones(len(x))])
    x1 = np.column_stack([x[:, 2:], np.ones(len(x))])
    return np.einsum("ni,ij,nj->n", x1, E, x0)


def _copy(s):
    return {k: (v.clone() if torch.is_tensor(v) else v) for k, v in s.items()}


def _assert_same(a, b):
    assert set(a) == set(b)
    for k in a:
        if torch.is_tensor(a[k]):
            assert a[k].dtype == b[k].dtype, k
            assert torch.equal(a[k].nan_to_num(123.0), b[k].nan_to_num(123.0)), k
        else:
            assert a[k] == b[k], k


def test_rotation_z_hand_case():
    np.testing.assert_allclose(rotation_z(90) @ [1.0, 0.0, 1.0], [0.0, 1.0, 1.0], atol=1e-15)
    np.testing.assert_allclose(rotation_z(-90) @ [1.0, 0.0, 1.0], [0.0, -1.0, 1.0], atol=1e-15)
    np.testing.assert_allclose(rotation_z(30) @ rotation_z(30).T, np.eye(3), atol=1e-15)


def test_swap_views_exact():
    s, n_exact = _sample(float64=True)
    before = _copy(s)
    w = swap_views(s)
    _assert_same(s, before)  # input untouched
    R, t = s["R"].numpy(), s["t"].numpy()
    np.testing.assert_allclose(w["R"].numpy(), R.T, atol=1e-15)
    np.testing.assert_allclose(w["t"].numpy(), -R.T @ t, atol=1e-15)
    np.testing.assert_allclose(w["E"].numpy(), s["E"].numpy().T, atol=0)
    np.testing.assert_allclose(essential_np(w["R"].numpy(), w["t"].numpy()), w["E"].numpy(), atol=1e-12)
    x = s["x"].numpy()
    np.testing.assert_array_equal(w["x"].numpy(), x[:, [2, 3, 0, 1]])
    # the exact inliers satisfy the new epipolar constraint
    assert np.abs(_residual(w["E"].numpy(), w["x"].numpy()[:n_exact])).max() < 1e-9
    assert torch.equal(w["labels"], s["labels"])
    assert torch.equal(w["ratios"], s["ratios"]) and torch.equal(w["mutual"], s["mutual"])
    for a, b in (("K0", "K1"), ("kpts0", "kpts1"), ("image_size0", "image_size1")):
        assert torch.equal(w[a], s[b]) and torch.equal(w[b], s[a])
    np.testing.assert_allclose(to_normalized(w["kpts0"], w["K0"]).numpy(), w["x"].numpy()[:, :2], atol=1e-12)
    # virtual: swapped columns are the SPEC grid corrected onto E^T
    np.testing.assert_allclose(w["virtual"].numpy(), virtual_points(w["E"]).float().numpy(), atol=2e-6)
    # 3D points in the new camera 0 (old camera 1) project onto the new view-0 points
    X = w["points3d"].numpy()[:n_exact]
    np.testing.assert_allclose(X[:, :2] / X[:, 2:], w["x"].numpy()[:n_exact, :2], atol=1e-12)
    ww = swap_views(w)  # an involution (up to rounding in R R^T t)
    assert set(ww) == set(s)
    for k in s:
        if torch.is_tensor(s[k]):
            torch.testing.assert_close(ww[k], s[k], atol=1e-12, rtol=0, equal_nan=True)


@pytest.mark.parametrize("angles", [(30.0, -50.0), (0.0, 70.0), (-120.0, 0.0), (179.0, 179.0)])
def test_rotate_views_exact(angles):
    s, n_exact = _sample(float64=True)
    before = _copy(s)
    a0, a1 = angles
    w = rotate_views(s, a0, a1)
    _assert_same(s, before)
    Rz0, Rz1 = rotation_z(a0), rotation_z(a1)
    R, t = s["R"].numpy(), s["t"].numpy()
    R_ref = Rz1 @ R @ Rz0.T
    np.testing.assert_allclose(w["R"].numpy(), R_ref, atol=1e-14)
    np.testing.assert_allclose(w["t"].numpy(), Rz1 @ t, atol=1e-15)
    assert abs(np.linalg.det(w["R"].numpy()) - 1) < 1e-12 and abs(np.linalg.norm(w["t"].numpy()) - 1) < 1e-12
    E_ref = essential_np(R_ref, Rz1 @ t)
    np.testing.assert_allclose(w["E"].numpy(), E_ref, atol=1e-12)
    np.testing.assert_allclose(w["E"].numpy(), Rz1 @ s["E"].numpy() @ Rz0.T, atol=1e-12)
    # coordinates: x_v' = Rz_v x_v (homogeneous, z = 1)
    x = s["x"].numpy()
    h0 = np.column_stack([x[:, :2], np.ones(len(x))]) @ Rz0.T
    h1 = np.column_stack([x[:, 2:], np.ones(len(x))]) @ Rz1.T
    np.testing.assert_allclose(w["x"].numpy(), np.column_stack([h0[:, :2], h1[:, :2]]), atol=1e-15)
    assert np.abs(_residual(E_ref, w["x"].numpy()[:n_exact])).max() < 1e-9
    assert np.abs(_residual(w["E"].numpy(), w["x_clean"].numpy()[s["labels"].numpy()])).max() < 1e-7
    assert torch.equal(w["labels"], s["labels"])
    # pixels stay consistent with the (unchanged) intrinsics
    assert torch.equal(w["K0"], s["K0"]) and torch.equal(w["K1"], s["K1"])
    np.testing.assert_allclose(to_normalized(w["kpts0"], w["K0"]).numpy(), w["x"].numpy()[:, :2], atol=1e-12)
    np.testing.assert_allclose(to_normalized(w["kpts1"], w["K1"]).numpy(), w["x"].numpy()[:, 2:], atol=1e-12)
    # virtual: the SPEC grid corrected onto the new E, on it
    np.testing.assert_allclose(w["virtual"].numpy(), virtual_points(w["E"].double()).float().numpy(), atol=0)
    assert np.abs(_residual(w["E"].numpy(), w["virtual"].double().numpy())).max() < 1e-6
    X = w["points3d"].numpy()[:n_exact]
    np.testing.assert_allclose(X[:, :2] / X[:, 2:], w["x"].numpy()[:n_exact, :2], atol=1e-12)
    back = rotate_views(w, 0.0, 0.0)
    np.testing.assert_allclose(back["x"].numpy(), w["x"].numpy(), atol=0)
    inv = swap_views(swap_views(rotate_views(rotate_views(s, a0, a1), -a0, -a1)))
    np.testing.assert_allclose(inv["x"].numpy(), x, atol=1e-14)
    np.testing.assert_allclose(inv["R"].numpy(), R, atol=1e-14)


def _ground_truth_check(w):
    """make_sample on the augmented (x, R, t) gives the augmented labels and x_clean."""
    ref = make_sample(w["R"], w["t"], x=w["x"])
    assert torch.equal(ref["labels"], w["labels"])
    torch.testing.assert_close(ref["x_clean"], w["x_clean"], atol=2e-6, rtol=0)
    torch.testing.assert_close(ref["E"], w["E"], atol=1e-12, rtol=0)
    torch.testing.assert_close(ref["virtual"], w["virtual"], atol=2e-6, rtol=0)
    lab = w["labels"].numpy()
    assert np.abs(_residual(w["E"].numpy(), w["x_clean"].double().numpy()[lab])).max() < 1e-6


@pytest.mark.parametrize("op", ["swap", "rotate", "rotate_one", "swap_rotate", "augment"])
def test_labels_agree_with_make_sample(op):
    s, _ = _sample(seed=3)
    lab = s["labels"].numpy()
    assert 50 < lab.sum() < len(lab) - 50  # both classes present, incl. cheirality outliers
    if op == "swap":
        w = swap_views(s)
    elif op == "rotate":
        w = rotate_views(s, 37.0, -81.0)
    elif op == "rotate_one":
        w = rotate_views(s, 0.0, 140.0)
    elif op == "swap_rotate":
        w = rotate_views(swap_views(s), -10.0, 25.0)
    else:
        aug = Augment(subset=(100, 150), swap_prob=1.0, rotate_prob=1.0, max_rotation_deg=90.0)
        w = aug(s, np.random.default_rng(7))
        assert 100 <= len(w["x"]) <= 150
    assert w["x"].dtype == torch.float32 and w["x_clean"].dtype == torch.float32
    _ground_truth_check(w)


def test_subsets():
    s, _ = _sample()
    n = len(s["x"])
    idx = np.array([0, 5, 7, n - 1])
    w = subset_matches(s, idx)
    for k in PER_MATCH_KEYS:
        if k in s:
            assert torch.equal(w[k].nan_to_num(9.0), s[k][idx].nan_to_num(9.0)), k
    for k in ("R", "t", "E", "K0", "virtual", "image_size0"):
        assert w[k] is s[k]
    mask = torch.zeros(n, dtype=torch.bool)
    mask[idx] = True
    assert torch.equal(subset_matches(s, mask)["x"], w["x"])
    assert len(subset_matches(s, [])["x"]) == 0
    rng = np.random.default_rng(0)
    for _ in range(5):
        r = random_subset(s, rng, 10, 40)
        assert 10 <= len(r["x"]) <= 40
        # kept in order, taken from the original rows
        rows = [int(np.flatnonzero((s["x"] == v).all(1))[0]) for v in r["x"]]
        assert rows == sorted(rows)
    assert len(random_subset(s, rng, n + 5, n + 10)["x"]) == n
    _ground_truth_check(random_subset(s, rng, 50, 50))
    with pytest.raises(ValueError, match="indices"):
        subset_matches(s, [n])
    with pytest.raises(ValueError, match="mask"):
        subset_matches(s, np.ones(n + 1, bool))
    with pytest.raises(ValueError, match="min_matches"):
        random_subset(s, rng, 10, 5)


def test_augment_reproducible_and_noop():
    s, _ = _sample()
    _assert_same(Augment()(s, np.random.default_rng(0)), s)
    aug = Augment(subset=(50, 120), swap_prob=0.5, rotate_prob=0.5, max_rotation_deg=45.0)
    a = aug(s, np.random.default_rng(11))
    b = aug(s, np.random.default_rng(11))
    _assert_same(a, b)
    outs = {len(aug(s, np.random.default_rng(k))["x"]) for k in range(8)}
    assert len(outs) > 1
    # "one": exactly one view is rotated (the other keeps its coordinates)
    one = Augment(rotate_prob=1.0, max_rotation_deg=60.0, rotation_mode="one")
    for k in range(6):
        w = one(s, np.random.default_rng(k))
        same0 = torch.equal(w["x"][:, :2], s["x"][:, :2])
        same1 = torch.equal(w["x"][:, 2:], s["x"][:, 2:])
        assert same0 != same1
    shared = Augment(rotate_prob=1.0, max_rotation_deg=60.0, rotation_mode="shared")(s, np.random.default_rng(1))
    Rz = shared["R"].numpy() @ np.linalg.inv(s["R"].numpy())  # Rz1 R Rz0^T R^-1 with Rz0 = Rz1
    assert np.isfinite(Rz).all()
    ang0 = np.degrees(
        np.arctan2(*(shared["x"][0, :2].double().numpy()[::-1])) - np.arctan2(*(s["x"][0, :2].double().numpy()[::-1]))
    )
    ang1 = np.degrees(
        np.arctan2(*(shared["x"][0, 2:].double().numpy()[::-1])) - np.arctan2(*(s["x"][0, 2:].double().numpy()[::-1]))
    )
    assert abs((ang0 - ang1 + 180) % 360 - 180) < 1e-3


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(subset=(5, 2)),
        dict(subset=-1),
        dict(subset=(1, 2, 3)),
        dict(swap_prob=1.5),
        dict(rotate_prob=-0.1),
        dict(max_rotation_deg=200.0),
        dict(max_rotation_deg=float("nan")),
        dict(rotation_mode="both"),
    ],
)
def test_augment_rejects_bad_parameters(kwargs):
    with pytest.raises(ValueError):
        Augment(**kwargs)


def test_bad_inputs():
    s, _ = _sample()
    with pytest.raises(ValueError, match="Generator"):
        Augment()(s, 0)
    with pytest.raises(ValueError, match="lacks"):
        swap_views({"x": s["x"]})
    with pytest.raises(ValueError, match="one pair"):
        rotate_views({**s, "x": s["x"][None]}, 1.0, 2.0)
    with pytest.raises(ValueError, match="first"):
        swap_views({**s, "labels": s["labels"][:-1]})
    with pytest.raises(ValueError, match="angle0"):
        rotate_views(s, float("inf"), 0.0)
    no_k = {k: v for k, v in s.items() if k != "K1"}
    with pytest.raises(ValueError, match="K1"):
        rotate_views(no_k, 1.0, 2.0)


def test_rotation_tilt_hand_cases():
    from nacnet.data.augment import rotation_tilt

    c, s_ = np.cos(np.radians(30)), np.sin(np.radians(30))
    np.testing.assert_allclose(rotation_tilt(0.0, 30.0), [[1, 0, 0], [0, c, -s_], [0, s_, c]], atol=1e-15)  # about x
    np.testing.assert_allclose(rotation_tilt(90.0, 30.0), [[c, 0, s_], [0, 1, 0], [-s_, 0, c]], atol=1e-15)  # about y
    R = rotation_tilt(33.0, 17.0)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-15)
    axis = np.array([np.cos(np.radians(33.0)), np.sin(np.radians(33.0)), 0.0])
    np.testing.assert_allclose(R @ axis, axis, atol=1e-15)  # the axis lies in the image plane, fixed


def _project(X):
    return X[:, :2] / X[:, 2:]


@pytest.mark.parametrize(
    "tilts", [((0.0, 20.0), (90.0, -15.0)), ((45.0, 35.0), (200.0, 25.0)), ((10.0, 0.0), (0.0, 0.0))]
)
def test_rotate_cameras_is_the_same_scene_seen_by_turned_cameras(tilts):
    """Independent reference: project the exact inliers' 3D points into the turned cameras."""
    from nacnet.data.augment import rotate_cameras, rotation_tilt

    s, n_exact = _sample(float64=True)
    before = _copy(s)
    A0, A1 = rotation_tilt(*tilts[0]), rotation_tilt(*tilts[1])
    w = rotate_cameras(s, A0, A1, relabel=True)
    _assert_same(s, before)  # input untouched
    R, t = s["R"].numpy(), s["t"].numpy()
    R_ref, t_ref = A1 @ R @ A0.T, A1 @ t
    np.testing.assert_allclose(w["R"].numpy(), R_ref, atol=1e-14)
    np.testing.assert_allclose(w["t"].numpy(), t_ref, atol=1e-15)
    np.testing.assert_allclose(w["E"].numpy(), essential_np(R_ref, t_ref), atol=1e-12)
    # the scene's 3D points in the turned camera frames (X0' = A0 X0, X1' = R' X0' + t')
    X0 = s["points3d"].numpy()[:n_exact] @ A0.T
    X1 = X0 @ R_ref.T + t_ref
    kept = len(w["x"])
    assert kept == len(s["x"])  # small tilts of a narrow view: nothing leaves the view
    np.testing.assert_allclose(w["x"].numpy()[:n_exact, :2], _project(X0), atol=1e-12)
    np.testing.assert_allclose(w["x"].numpy()[:n_exact, 2:], _project(X1), atol=1e-12)
    # labels per SPEC from an independent construction: make_sample on the projections
    ref = make_sample(R_ref, t_ref, x=w["x"].double())
    assert torch.equal(w["labels"], ref["labels"])
    torch.testing.assert_close(w["x_clean"].double(), ref["x_clean"].double(), atol=1e-7, rtol=0)  # ref: float32
    assert w["labels"][:n_exact].all()  # exact inliers stay inliers
    assert not w["labels"][-10:].any()  # behind camera 0 stays behind (cheirality)
    np.testing.assert_allclose(w["virtual"].numpy(), virtual_points(w["E"].double()).float().numpy(), atol=0)
    np.testing.assert_allclose(to_normalized(w["kpts0"], w["K0"]).numpy(), w["x"].numpy()[:, :2], atol=1e-9)
    np.testing.assert_allclose(to_normalized(w["kpts1"], w["K1"]).numpy(), w["x"].numpy()[:, 2:], atol=1e-9)
    np.testing.assert_allclose(_project(w["points3d"].numpy()[:n_exact]), w["x"].numpy()[:n_exact, :2], atol=1e-12)
    torch.testing.assert_close(w["ratios"], s["ratios"])
    # the fast default: labels kept, x_clean mapped by the homographies, exactly on the new E
    f = rotate_cameras(s, A0, A1)
    assert torch.equal(f["labels"], s["labels"])
    torch.testing.assert_close(f["x"], w["x"], atol=0, rtol=0)
    lab = f["labels"].numpy()
    assert np.abs(_residual(f["E"].numpy(), f["x_clean"].double().numpy()[lab])).max() < 1e-7  # float32 source
    # both are corrections of the same match onto the same epipolar geometry: they differ by less
    # than the match's own displacement (noisy inliers here: 4e-4 per coordinate)
    d_fast = np.abs(f["x_clean"].double().numpy()[lab] - w["x_clean"].double().numpy()[lab]).max(axis=1)
    d_self = np.abs(w["x"].double().numpy()[lab] - w["x_clean"].double().numpy()[lab]).max(axis=1)
    assert np.all(d_fast <= 1.5 * d_self + 1e-9)
    # virtual matches: turned with the cameras, exact matches of the new E (float32 storage)
    assert np.abs(_residual(f["E"].numpy(), f["virtual"].double().numpy())).max() < 1e-6
    v = s["virtual"].double().numpy()
    h0 = np.column_stack([v[:, :2], np.ones(len(v))]) @ A0.T
    np.testing.assert_allclose(f["virtual"].double().numpy()[:, :2], h0[:, :2] / h0[:, 2:], atol=1e-6)


def test_rotate_cameras_drops_matches_that_leave_the_view_and_keeps_per_match_keys_aligned():
    from nacnet.data.augment import rotate_cameras, rotation_tilt

    s, _ = _sample(float64=True)
    x = s["x"].numpy()
    A0 = rotation_tilt(90.0, 60.0)  # a 60 deg yaw: rays far on one side pass behind the new plane
    w = rotate_cameras(s, A0, np.eye(3), min_z=0.5)
    h = np.column_stack([x[:, :2], np.ones(len(x))]) @ A0.T
    keep = h[:, 2] / np.linalg.norm(h, axis=1) > 0.5
    h1 = np.column_stack([x[:, 2:], np.ones(len(x))])
    keep &= h1[:, 2] / np.linalg.norm(h1, axis=1) > 0.5
    assert 0 < keep.sum() < len(x)
    assert len(w["x"]) == keep.sum()
    for k in ("ratios", "mutual", "kpts1"):
        torch.testing.assert_close(w[k], s[k][torch.from_numpy(keep)])
    np.testing.assert_allclose(w["x"].numpy()[:, 2:], x[keep, 2:], atol=1e-15)  # camera 1 untouched
    with pytest.raises(ValueError, match="not a rotation"):
        rotate_cameras(s, 2 * np.eye(3), np.eye(3))
    with pytest.raises(ValueError, match="min_z"):
        rotate_cameras(s, np.eye(3), np.eye(3), min_z=0.0)


def test_augment_tilt_is_reproducible_and_bounded():
    s, _ = _sample(seed=3)
    aug = Augment(tilt_prob=1.0, max_tilt_deg=20.0)
    a, b = aug(s, np.random.default_rng(5)), aug(s, np.random.default_rng(5))
    _assert_same(a, b)
    agree = []
    for k in range(5):
        w = aug(s, np.random.default_rng(k))
        assert torch.equal(w["labels"], s["labels"])  # a narrow view, tilts <= 20 deg: nothing dropped, labels kept
        ref = make_sample(w["R"], w["t"], x=w["x"].double())  # SPEC labels of the turned matches
        agree.append((ref["labels"] == w["labels"]).double().mean().item())
        # the relative rotation changes by at most the two tilts
        dR = w["R"].numpy() @ s["R"].numpy().T
        assert np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1))) <= 2 * 20.0 + 1e-6
    assert min(agree) > 0.95, agree  # the kept labels are the SPEC labels for >95 % of the matches
    for bad in (dict(tilt_prob=1.5), dict(max_tilt_deg=90.0), dict(max_tilt_deg=-1.0)):
        with pytest.raises(ValueError):
            Augment(**bad)
