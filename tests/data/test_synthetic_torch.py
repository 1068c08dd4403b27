"""The batched torch synthetic generator against independent references: the SPEC labelling
of nacnet.data.sample (NumPy path, float64), the pose it reports, and the config's statistics."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from nacnet.data.sample import collate, make_sample
from nacnet.data.synthetic import GEN_KINDS, SyntheticConfig, generate_pair
from nacnet.data.synthetic_torch import TorchSyntheticPairs, _Rand, batch_generator, generate_batch

SMALL = {"num_matches": [150, 250]}


@pytest.fixture(scope="module")
def batch():
    return generate_batch(6, SMALL, seed=5, index=3)


def test_keys_shapes_and_dtypes_match_the_collate(batch):
    ref = collate(
        [generate_pair(np.random.default_rng([0, i]), SyntheticConfig(num_matches=(200, 200))) for i in range(2)]
    )  # one N: every per-match key is a tensor
    B, N = batch["x"].shape[:2]
    assert B == 6 and 150 <= N <= 250
    for k in (
        "x",
        "x_clean",
        "labels",
        "ratios",
        "mutual",
        "E",
        "R",
        "t",
        "virtual",
        "mask",
        "num_matches",
        "kpts0",
        "kpts1",
        "K0",
        "K1",
        "image_size0",
        "image_size1",
        "gen_inlier",
        "gen_kind",
        "points3d",
        "noise_sigma_px",
    ):
        assert batch[k].dtype == ref[k].dtype, k
        assert batch[k].shape[0] == B and batch[k].dim() == ref[k].dim(), k
    assert batch["mask"].all() and (batch["num_matches"] == N).all()
    assert batch["virtual"].shape == (B, 400, 4) and len(batch["name"]) == B


def test_labels_equal_the_spec_labelling_of_make_sample(batch):
    for b in range(batch["x"].shape[0]):
        s = make_sample(
            batch["R"][b],
            batch["t"][b],
            kpts0=batch["kpts0"][b],
            kpts1=batch["kpts1"][b],
            K0=batch["K0"][b],
            K1=batch["K1"][b],
        )
        assert torch.equal(s["labels"], batch["labels"][b])
        assert torch.equal(s["x"], batch["x"][b])
        torch.testing.assert_close(s["x_clean"], batch["x_clean"][b], atol=1e-6, rtol=0)
        torch.testing.assert_close(s["E"], batch["E"][b], atol=1e-12, rtol=0)
        torch.testing.assert_close(s["virtual"], batch["virtual"][b], atol=1e-6, rtol=0)
    assert 0 < batch["labels"].float().mean() < 1


def test_pose_and_essential_matrix_agree_with_the_noise_free_inliers():
    b = generate_batch(4, dict(SMALL, noise_sigma_px=[0.0, 0.0]), seed=1, index=0)
    R, t, E = b["R"], b["t"], b["E"]
    eye = torch.eye(3, dtype=torch.float64).expand_as(R)
    torch.testing.assert_close(R @ R.transpose(-1, -2), eye, atol=1e-12, rtol=0)
    torch.testing.assert_close(torch.linalg.det(R), torch.ones(4, dtype=torch.float64), atol=1e-12, rtol=0)
    torch.testing.assert_close(t.norm(dim=-1), torch.ones(4, dtype=torch.float64), atol=1e-12, rtol=0)
    tx = torch.zeros(4, 3, 3, dtype=torch.float64)
    tx[:, 0, 1], tx[:, 0, 2], tx[:, 1, 2] = -t[:, 2], t[:, 1], -t[:, 0]
    tx = tx - tx.transpose(-1, -2)
    E_ref = tx @ R
    E_ref = E_ref / E_ref.norm(dim=(-1, -2), keepdim=True)
    torch.testing.assert_close(E, E_ref, atol=1e-12, rtol=0)
    gin = b["gen_inlier"]
    X0 = b["points3d"]  # camera 0, T_0to1 maps it to camera 1
    X1 = X0 @ R.transpose(-1, -2) + t[:, None]
    assert (X0[..., 2] > 0).all() and (X1[..., 2][gin] > 0).all()
    x0, x1 = X0 / X0[..., 2:], X1 / X1[..., 2:]
    res = torch.einsum("bni,bij,bnj->bn", x1, E, x0)
    assert res[gin].abs().max() < 1e-12  # float64, exact geometry
    # the stored keypoints are those projections (float32 rounding)
    uv0 = x0[..., :2] * b["K0"][:, None, 0, 0, None] + b["K0"][:, None, :2, 2]
    uv1 = x1[..., :2] * b["K1"][:, None, 0, 0, None] + b["K1"][:, None, :2, 2]
    assert (uv0 - b["kpts0"].double()).abs().max() < 1e-3
    assert (uv1 - b["kpts1"].double())[gin].abs().max() < 1e-3
    xx = b["x"].double()
    ones = torch.ones_like(xx[..., :1])
    res_x = torch.einsum("bni,bij,bnj->bn", torch.cat([xx[..., 2:], ones], -1), E, torch.cat([xx[..., :2], ones], -1))
    assert res_x[gin].abs().max() < 1e-5


def test_keypoints_inside_the_images(batch):
    other = generate_batch(
        4,
        dict(
            SMALL, num_planes=[0, 0], portrait_prob=1.0, same_camera_prob=1.0, noise_dof=3.0, noise_sigma_px=[3.0, 3.0]
        ),
        seed=4,
    )
    for b in (batch, other):
        for v in (0, 1):
            k, wh = b[f"kpts{v}"], b[f"image_size{v}"][:, None]
            assert (k >= 0).all() and (k <= wh - 1).all()
    assert (other["image_size0"][:, 0] < other["image_size0"][:, 1]).all()  # portrait
    assert torch.equal(other["K0"], other["K1"]) and torch.equal(other["image_size0"], other["image_size1"])


def test_inlier_ratio_outlier_kinds_and_side_information_follow_the_config():
    mix = {"uniform": 0.4, "near_epipolar": 0.2, "clustered": 0.2, "repeated": 0.1, "near_miss": 0.1}
    conf = {"num_matches": [500, 500], "inlier_ratio": [0.3, 0.3], "outlier_mix": mix, "noise_sigma_px": [0, 0]}
    b = generate_batch(16, conf, seed=0, index=0)
    kind = b["gen_kind"].long()
    assert (b["gen_inlier"].sum(1) == 150).all()  # round(500 * 0.3) per pair
    share = torch.bincount(kind.flatten(), minlength=6).double() / (16 * 350)
    code = {k: GEN_KINDS.index(k) for k in GEN_KINDS}
    assert abs(share[code["clustered"]] - 0.2) < 0.03  # never falls back
    for k in ("near_epipolar", "repeated", "near_miss"):  # fall back to uniform where impossible
        assert 0.5 * mix[k] < share[code[k]] < mix[k] + 0.03, k
    assert share[code["uniform"]] > 0.4 - 0.03
    lab = b["labels"]
    assert lab[kind == 0].float().mean() > 0.99  # noise-free inliers
    assert not lab[kind == code["near_miss"]].any()  # just beyond the threshold
    assert lab[kind == code["uniform"]].float().mean() < 0.05
    gin = b["gen_inlier"]
    a_in, b_in = SyntheticConfig().ratio_beta_inlier
    assert abs(b["ratios"][gin].mean() - a_in / (a_in + b_in)) < 0.03
    assert abs(b["mutual"][gin].float().mean() - 0.8) < 0.04 and abs(b["mutual"][~gin].float().mean() - 0.3) < 0.04
    behind = generate_batch(8, dict(conf, outlier_mix={"near_epipolar": 1.0}, near_epipolar_side="behind"), seed=0)
    ne = behind["gen_kind"] == code["near_epipolar"]
    assert ne.float().mean() > 0.3 and not behind["labels"][ne].any()  # SPEC outliers by cheirality


def test_gamma_beta_and_student_t_samplers():
    r = _Rand(batch_generator(0, 0), torch.device("cpu"))
    for alpha in (0.5, 3.0):
        g = r.gamma(alpha, 200000)
        assert abs(g.mean() - alpha) < 0.02 * alpha and abs(g.var() - alpha) < 0.05 * alpha
    assert abs(r.beta(6.0, 1.2, 100000).mean() - 6.0 / 7.2) < 0.005
    t = r.student_t(5.0, 200000)
    assert abs(t.var() - 5.0 / 3.0) < 0.1 and abs(t.mean()) < 0.02


def test_same_seed_and_index_give_the_same_batch_others_differ():
    a = generate_batch(3, SMALL, seed=2, index=7)
    torch.manual_seed(123)  # global state must not matter
    b = generate_batch(3, SMALL, seed=2, index=7)
    for k, v in a.items():
        assert torch.equal(v, b[k]) if torch.is_tensor(v) else v == b[k], k
    c = generate_batch(3, SMALL, seed=2, index=8)
    d = generate_batch(3, SMALL, seed=3, index=7)
    for other in (c, d):
        assert a["x"].shape != other["x"].shape or not torch.equal(a["x"], other["x"])
    s = TorchSyntheticPairs(SMALL, seed=2)
    e = s.batch(3, 7, max_matches=100)
    assert torch.equal(e["kpts0"], a["kpts0"][:, :100]) and e["x"].shape[1] == 100
    torch.testing.assert_close(e["x_clean"], a["x_clean"][:, :100], atol=1e-6, rtol=0)


def test_the_batch_lives_on_the_requested_device():
    b = generate_batch(2, SMALL, device=torch.device("cpu"))
    assert all(v.device.type == "cpu" for v in b.values() if torch.is_tensor(v))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_generation_and_labels():
    b = generate_batch(4, SMALL, seed=1, index=2, device="cuda")
    assert all(v.device.type == "cuda" for v in b.values() if torch.is_tensor(v))
    again = generate_batch(4, SMALL, seed=1, index=2, device="cuda")
    assert torch.equal(b["x"], again["x"])
    for i in range(4):
        s = make_sample(
            b["R"][i].cpu(),
            b["t"][i].cpu(),
            kpts0=b["kpts0"][i].cpu(),
            kpts1=b["kpts1"][i].cpu(),
            K0=b["K0"][i].cpu(),
            K1=b["K1"][i].cpu(),
        )
        assert (s["labels"] != b["labels"][i].cpu()).sum() <= 1  # CUDA eigvals may round differently


def test_bad_arguments_are_value_errors():
    with pytest.raises(ValueError, match="batch_size"):
        generate_batch(0)
    with pytest.raises(ValueError, match="unknown keys"):
        generate_batch(2, {"num_match": [10, 20]})
    with pytest.raises(ValueError, match="inlier_ratio"):
        generate_batch(2, {"inlier_ratio": [0.0, 0.5]})
    with pytest.raises(ValueError, match="config"):
        generate_batch(2, "synthetic")
    with pytest.raises(ValueError, match="seed"):
        generate_batch(2, SMALL, seed=-1)
    with pytest.raises(ValueError, match="num_matches"):
        generate_batch(2, SMALL, num_matches=0)
    with pytest.raises(ValueError, match="generator"):
        generate_batch(2, SMALL, generator="gen")
    with pytest.raises(ValueError, match="baseline"):
        generate_batch(2, {"baseline_range": [5.0, 6.0], "max_rotation_deg": 0.0})
