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


def test_model_loss_hand_computed():
    """R = I, t = (1, 0, 0) (E = [t]x): the epipolar lines are horizontal, so the symmetric
    epipolar distance of (p, q) <-> (p', q') is (q - q')^2 in each view: d = 2 (q - q')^2.
    Matches with q - q' = 0, 0.1, 0.5 give d = 0, 0.02, 0.5; clamped at 0.1: mean 0.04. The
    second pair, t = (0, 1, 0), has vertical lines: d = 2 (p - p')^2. E's scale does not matter."""
    E = torch.tensor([[[0.0, 0, 0], [0, 0, -1], [0, 1, 0]], [[0.0, 0, 1], [0, 0, 0], [-1, 0, 0]]], dtype=torch.float64)
    E[1] *= 7.0
    v = torch.tensor(
        [
            [[0.3, 0.2, -0.4, 0.2], [0.0, 0.1, 0.5, 0.0], [0.1, -0.2, 0.2, 0.3]],
            [[0.2, 0.3, 0.2, -0.4], [0.1, 0.0, 0.0, 0.5], [0.0, 0.0, 0.5, 0.5]],
        ],
        dtype=torch.float64,
    )
    np.testing.assert_allclose(model_loss(E, v).numpy(), [0.04, (0.0 + 0.02 + 0.1) / 3], rtol=1e-12)
    np.testing.assert_allclose(model_loss(E, v, clamp=1e9).numpy(), [0.52 / 3, 0.52 / 3], rtol=1e-12)
    np.testing.assert_allclose(model_loss(E, v, clamp=0.01).numpy(), [0.02 / 3, 0.02 / 3], rtol=1e-12)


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
    pred = {"blocks": [{"logits": torch.randn(B, N), "E": E, "confidence": conf, "x_denoised": torch.zeros(B, N, 4)}]}
    batch = {
        "labels": labels,
        "mask": torch.ones(B, N, dtype=torch.bool),
        "E": E.double(),
        "x_clean": torch.zeros(B, N, 4),
    }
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
    batch = {
        "labels": labels,
        "mask": torch.ones(1, 4, dtype=torch.bool),
        "E": E.double(),
        "x_clean": torch.zeros(1, 4, 4),
    }
    plain = NACNetLoss(blocks="last")(pred, batch)["total"]
    out = NACNetLoss(blocks="last", weight_prob_mass=0.5)(pred, batch)
    torch.testing.assert_close(out["prob_mass/0"], expected)
    torch.testing.assert_close(out["total"] - plain, 0.5 * expected)


def _kl_uniform_inliers_float64(logits, weight_logits, labels, mask):
    """Reference: C from SPEC eq. 2 in float64 numpy, then KL(u || C) by its definition."""
    out = []
    for lg, w, lab, m in zip(logits.double().numpy(), weight_logits.double().numpy(), labels.numpy(), mask.numpy()):
        y = 1.0 / (1.0 + np.exp(lg[m]))  # inlier probability sigmoid(-logit)
        c = y * np.exp(w[m])
        c = c / c.sum()
        inl = lab[m]
        if not inl.any():
            out.append(0.0)
            continue
        u = np.where(inl, 1.0 / inl.sum(), 0.0)
        out.append(float(np.sum(u[inl] * np.log(u[inl] / c[inl]))))
    return np.array(out)


def test_inlier_spread_loss_is_kl_from_uniform_on_the_inliers():
    from nacnet.losses import inlier_spread_loss

    torch.manual_seed(3)
    B, N = 4, 25
    logits, w = 3 * torch.randn(B, N), 3 * torch.randn(B, N)
    labels = torch.rand(B, N) < 0.4
    labels[2] = False  # a pair without inliers: 0
    mask = torch.ones(B, N, dtype=torch.bool)
    mask[1, 18:] = False  # padding: ignored, whatever its labels
    labels[1, 20] = True
    got = inlier_spread_loss(logits, w, labels, mask)
    np.testing.assert_allclose(got.numpy(), _kl_uniform_inliers_float64(logits, w, labels, mask), rtol=1e-5, atol=1e-5)
    assert got[2].item() == 0.0
    # zero exactly when C is uniform on the inliers: equal scores there, the outliers' far below
    lab = torch.tensor([[True, True, True, False, False]])
    lg = torch.tensor([[-30.0, -30.0, -30.0, 30.0, 30.0]])  # Yhat ~ 1 / ~ 1e-13
    z = inlier_spread_loss(lg, torch.zeros(1, 5), lab)
    assert abs(z.item()) < 1e-6


def test_inlier_spread_loss_stays_finite_where_the_confidence_underflows_and_its_gradient_is_c_minus_u():
    from nacnet.losses import inlier_spread_loss

    # scores 200 nats apart: exp underflows in float32, the log-space term does not
    lg = torch.zeros(1, 4)
    w = torch.tensor([[200.0, 0.0, 0.0, 0.0]], requires_grad=True)
    labels = torch.tensor([[True, True, False, False]])
    loss = inlier_spread_loss(lg, w, labels)
    assert torch.isfinite(loss).all()
    # KL = -(log C_0 + log C_1) / 2 - log 2 with log C_1 ~ -200 and log C_0 ~ 0: ~ 100 - log 2
    np.testing.assert_allclose(loss.item(), 100.0 - np.log(2.0), rtol=1e-5)
    loss.sum().backward()
    # d KL / d score_j = C_j - u_j (scores = log Yhat + W; W enters with slope 1)
    c = torch.softmax(torch.tensor([200.0, 0.0, 0.0, 0.0], dtype=torch.float64), -1)
    u = torch.tensor([0.5, 0.5, 0.0, 0.0], dtype=torch.float64)
    np.testing.assert_allclose(w.grad[0].double().numpy(), (c - u).numpy(), atol=1e-6)


def test_weight_spread_adds_the_term_per_block():
    from nacnet.losses import NACNetLoss, inlier_spread_loss

    torch.manual_seed(1)
    B, N = 2, 20
    labels = torch.rand(B, N) < 0.5
    E = torch.eye(3).expand(B, 3, 3).clone()
    blocks = []
    for _ in range(3):
        lg, w = torch.randn(B, N), torch.randn(B, N)
        conf = torch.softmax(torch.nn.functional.logsigmoid(-lg) + w, -1)
        blocks.append(
            {"logits": lg, "weight_logits": w, "E": E, "confidence": conf, "x_denoised": torch.zeros(B, N, 4)}
        )
    pred = {"blocks": blocks}
    batch = {
        "labels": labels,
        "mask": torch.ones(B, N, dtype=torch.bool),
        "E": E.double(),
        "x_clean": torch.zeros(B, N, 4),
    }
    for which, used in (("last", blocks[-1:]), ("all", blocks)):
        plain = NACNetLoss(blocks=which)(pred, batch)
        spread = NACNetLoss(blocks=which, weight_spread=0.5)(pred, batch)
        expected = sum(0.5 * inlier_spread_loss(b["logits"], b["weight_logits"], labels).mean() for b in used)
        torch.testing.assert_close(spread["total"] - plain["total"], expected)
        assert f"spread/{len(blocks) - 1}" in spread and "spread/0" not in plain


def test_inlier_concentration_loss_is_log_of_inliers_over_their_effective_number():
    from nacnet.losses import inlier_concentration_loss

    torch.manual_seed(4)
    B, N = 4, 30
    logits, w = 2 * torch.randn(B, N), 2 * torch.randn(B, N)
    labels = torch.rand(B, N) < 0.5
    labels[2] = False
    labels[2, 3] = True  # one inlier: nothing to spread, 0
    mask = torch.ones(B, N, dtype=torch.bool)
    mask[1, 20:] = False
    labels[1, 25] = True  # padding ignored
    got = inlier_concentration_loss(logits, w, labels, mask)
    for b in range(B):  # float64 reference from C (SPEC eq. 2), restricted to the inliers
        m = mask[b].numpy()
        y = 1.0 / (1.0 + np.exp(logits[b].double().numpy()))
        c = y * np.exp(w[b].double().numpy())
        inl = labels[b].numpy() & m
        if inl.sum() < 2:
            assert got[b].item() == 0.0
            continue
        p = c[inl] / c[inl].sum()
        np.testing.assert_allclose(got[b].item(), np.log(inl.sum() * np.sum(p**2)), rtol=1e-5, atol=1e-6)
    # uniform on the inliers: 0, whatever the outliers carry; all on one of n inliers: log n
    lab = torch.tensor([[True, True, True, True, False]])
    assert abs(inlier_concentration_loss(torch.zeros(1, 5), torch.tensor([[0.0, 0, 0, 0, 50]]), lab).item()) < 1e-6
    one = inlier_concentration_loss(torch.zeros(1, 5), torch.tensor([[80.0, 0, 0, 0, 0]]), lab)
    np.testing.assert_allclose(one.item(), np.log(4.0), rtol=1e-5)


def test_inlier_concentration_loss_ignores_the_outliers_scores_and_adds_per_block():
    from nacnet.losses import NACNetLoss, inlier_concentration_loss

    torch.manual_seed(5)
    lg = torch.randn(1, 12, requires_grad=True)
    w = torch.randn(1, 12, requires_grad=True)
    labels = torch.tensor([[True] * 6 + [False] * 6])
    inlier_concentration_loss(lg, w, labels).sum().backward()
    assert torch.all(w.grad[0, 6:] == 0) and torch.all(lg.grad[0, 6:] == 0)
    assert torch.any(w.grad[0, :6] != 0)
    B, N = 2, 16
    labels = torch.rand(B, N) < 0.5
    E = torch.eye(3).expand(B, 3, 3).clone()
    lg, w = torch.randn(B, N), torch.randn(B, N)
    blk = {
        "logits": lg,
        "weight_logits": w,
        "E": E,
        "confidence": torch.softmax(w, -1),
        "x_denoised": torch.zeros(B, N, 4),
    }
    batch = {
        "labels": labels,
        "mask": torch.ones(B, N, dtype=torch.bool),
        "E": E.double(),
        "x_clean": torch.zeros(B, N, 4),
    }
    plain = NACNetLoss(blocks="last")({"blocks": [blk]}, batch)
    ess = NACNetLoss(blocks="last", weight_inlier_ess=2.0)({"blocks": [blk]}, batch)
    torch.testing.assert_close(ess["total"] - plain["total"], 2.0 * inlier_concentration_loss(lg, w, labels).mean())
    assert "inlier_ess/0" in ess
