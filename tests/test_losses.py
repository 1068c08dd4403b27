import math

import numpy as np
import pytest
import torch
from helpers import essential_np, rotation_np

from nacnet import NACNet
from nacnet.geometry import virtual_points
from nacnet.losses import NACNetLoss, classification_loss, model_loss, noise_loss


def test_classification_loss_hand_computed():
    logits = torch.tensor([[2.0, -1.0, 0.5, 0.0]])  # outlier logits
    labels = torch.tensor([[False, True, True, False]])  # inliers: 1, 2
    mask = torch.tensor([[True, True, True, False]])  # last is padding
    bce = lambda z, y: -(y * math.log(1 / (1 + math.exp(-z))) + (1 - y) * math.log(1 - 1 / (1 + math.exp(-z))))  # noqa: E731
    out_term = bce(2.0, 1)  # the only real outlier
    in_term = (bce(-1.0, 0) + bce(0.5, 0)) / 2
    got = classification_loss(logits, labels, mask, beta_in=1.0, beta_out=10.0)
    np.testing.assert_allclose(got.item(), 10 * out_term + in_term, rtol=1e-6)


def test_model_loss_zero_at_gt_and_clamped():
    rng = np.random.default_rng(0)
    E = torch.tensor(essential_np(rotation_np(rng), rng.normal(size=3)))[None]
    v = virtual_points(E)
    assert model_loss(E, v).item() < 1e-20
    E_bad = torch.tensor(essential_np(rotation_np(rng), rng.normal(size=3)))[None]
    assert 0 < model_loss(E_bad, v).item() <= 0.1
    assert model_loss(E_bad, v, clamp=1e9).item() >= model_loss(E_bad, v).item()


def test_noise_loss_hand_computed():
    x_clean = torch.zeros(1, 3, 4)
    x_den = torch.tensor([[[3.0, 4.0, 0.0, 1.0], [0.0, 0.0, 6.0, 8.0], [100.0, 100, 100, 100]]])
    labels = torch.tensor([[True, True, False]])
    # view 0: mean(5, 0) = 2.5; view 1: mean(1, 10) = 5.5
    np.testing.assert_allclose(noise_loss(x_den, x_clean, labels).item(), 8.0, rtol=1e-6)


def _batch():
    rng = np.random.default_rng(1)
    E = torch.tensor(np.stack([essential_np(rotation_np(rng), rng.normal(size=3)) for _ in range(2)]))
    labels = torch.rand(2, 40) > 0.5
    x = torch.rand(2, 40, 4) - 0.5
    return {"x": x, "x_clean": x + 1e-3, "labels": labels, "mask": torch.ones(2, 40, dtype=torch.bool), "E": E}


def test_total_loss_all_blocks_vs_last_and_noise_term():
    batch = _batch()
    model = NACNet(dim=16, num_res_blocks=1, num_nac_blocks=3)
    pred = model(batch)
    l_all = NACNetLoss(blocks="all")(pred, batch)
    l_last = NACNetLoss(blocks="last", noise=True)(pred, batch)
    assert {"cls/0", "cls/1", "cls/2"} <= set(l_all) and set(k for k in l_last if k.startswith("cls/")) == {"cls/2"}
    np.testing.assert_allclose(l_all["cls"].item(), sum(l_all[f"cls/{k}"].item() for k in range(3)), rtol=1e-6)
    manual = l_last["cls/2"] + l_last["model/2"] + 100.0 * l_last["noise"]
    np.testing.assert_allclose(l_last["total"].item(), manual.item(), rtol=1e-5)
    assert l_all["noise"].item() == 0.0
    # the virtual points are computed from E when not precomputed, and equal the precomputed ones
    batch2 = {**batch, "virtual": virtual_points(batch["E"]).float()}
    np.testing.assert_allclose(NACNetLoss()(pred, batch2)["total"].item(), l_all["total"].item(), rtol=1e-5)
    l_all["total"].backward()


def test_unknown_loss_key():
    with pytest.raises(ValueError):
        NACNetLoss(blocks="first")
    with pytest.raises(ValueError):
        NACNetLoss(bta_in=1)


def test_outlier_mass_loss_hand_computed():
    import math

    from nacnet.losses import outlier_mass_loss

    conf = torch.tensor([[0.5, 0.25, 0.25, 0.0], [0.1, 0.2, 0.3, 0.4], [0.5, 0.5, 0.0, 0.0]])
    labels = torch.tensor([[True, True, False, False], [False, False, False, False], [True, False, True, True]])
    mask = torch.tensor([[True] * 4, [True] * 4, [True, True, False, False]])
    got = outlier_mass_loss(conf, labels, mask, eps=0.0)
    # pair 0: inlier mass 0.75; pair 1: no inliers -> 0; pair 2: padding labels ignored, mass 0.5
    torch.testing.assert_close(got, torch.tensor([-math.log(0.75), 0.0, -math.log(0.5)]))


def test_weight_mass_adds_the_term_and_zero_is_the_papers_loss():
    from nacnet.losses import NACNetLoss, outlier_mass_loss

    torch.manual_seed(0)
    B, N = 2, 30
    conf = torch.softmax(torch.randn(B, N), -1)
    labels = torch.rand(B, N) < 0.5
    E = torch.eye(3).expand(B, 3, 3).clone()
    pred = {"blocks": [{"logits": torch.randn(B, N), "E": E, "confidence": conf,
                        "x_denoised": torch.zeros(B, N, 4)}]}
    batch = {"labels": labels, "mask": torch.ones(B, N, dtype=torch.bool), "E": E.double(),
             "x_clean": torch.zeros(B, N, 4)}
    plain = NACNetLoss(blocks="last")(pred, batch)["total"]
    with_mass = NACNetLoss(blocks="last", weight_mass=2.0)(pred, batch)["total"]
    torch.testing.assert_close(with_mass - plain, 2.0 * outlier_mass_loss(conf, labels).mean())


def test_weight_prob_mass_is_the_mass_of_the_inlier_probabilities():
    from nacnet.losses import NACNetLoss

    logits = torch.tensor([[-2.0, 0.0, 3.0, 1.0]])  # outlier logits; Yhat = sigmoid(-logits)
    labels = torch.tensor([[True, True, False, False]])
    y = torch.sigmoid(-logits[0])
    expected = -torch.log((y[0] + y[1]) / y.sum())  # hand formula
    conf = torch.full((1, 4), 0.25)
    E = torch.eye(3)[None]
    pred = {"blocks": [{"logits": logits, "E": E, "confidence": conf, "x_denoised": torch.zeros(1, 4, 4)}]}
    batch = {"labels": labels, "mask": torch.ones(1, 4, dtype=torch.bool), "E": E.double(),
             "x_clean": torch.zeros(1, 4, 4)}
    plain = NACNetLoss(blocks="last")(pred, batch)["total"]
    out = NACNetLoss(blocks="last", weight_prob_mass=0.5)(pred, batch)
    torch.testing.assert_close(out["prob_mass/0"], expected)
    torch.testing.assert_close(out["total"] - plain, 0.5 * expected)
