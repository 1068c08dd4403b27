import pytest
import torch

from nacnet import NACNet
from nacnet.geometry import weighted_eight_point

SMALL = dict(dim=32, num_res_blocks=1, num_nac_blocks=2)


def _x(B, N, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(B, N, 4, generator=g) - 0.5


def test_default_size_is_the_papers():
    n = NACNet().num_parameters()
    assert 20_000_000 <= n <= 23_000_000
    # closed form: per block 13 set layers (2 linears + LN each) and two 2-layer heads
    d = 512
    set_layer = lambda i, o: 2 * (i * o + o) + 2 * o  # noqa: E731
    block = set_layer(4, d) + 12 * set_layer(d, d) + (d * d + d + 2 * d + 2) + (d * d + d + 4 * d + 4)
    assert n == 3 * block


def test_outputs_keys_shapes(device):
    model = NACNet(**SMALL).to(device)
    out = model({"x": _x(2, 50).to(device)})
    keys = {"logits", "prob_outlier", "prob_inlier", "weight_logits", "confidence", "delta", "x_denoised", "E"}
    assert keys <= set(out) and len(out["blocks"]) == 2
    for o in [out, *out["blocks"]]:
        assert o["logits"].shape == (2, 50) and o["x_denoised"].shape == (2, 50, 4) and o["E"].shape == (2, 3, 3)
        torch.testing.assert_close(o["confidence"].sum(-1), torch.ones(2, device=device))
        torch.testing.assert_close(o["prob_inlier"] + o["prob_outlier"], torch.ones(2, 50, device=device))
    # E is the weighted DLT of the last block's denoised matches and confidences
    torch.testing.assert_close(out["E"], weighted_eight_point(out["x_denoised"], out["confidence"]))
    # cumulative denoising: block 2 refines block 1's output
    b1, b2 = out["blocks"]
    torch.testing.assert_close(b2["x_denoised"], b1["x_denoised"] - b2["delta"])
    assert torch.isfinite(out["E"]).all()


def test_batch_with_padding_equals_single_pairs():
    torch.manual_seed(0)
    model = NACNet(**SMALL).eval()
    sizes = [30, 75, 8, 1]
    xs = [_x(1, n, seed=i)[0] for i, n in enumerate(sizes)]
    x = torch.full((4, 75, 4), 123.0)  # garbage in the padding
    mask = torch.zeros(4, 75, dtype=torch.bool)
    for i, xi in enumerate(xs):
        x[i, : len(xi)] = xi
        mask[i, : len(xi)] = True
    with torch.no_grad():
        batched = model({"x": x, "mask": mask})
        for i, xi in enumerate(xs):
            single = model({"x": xi[None]})
            n = len(xi)
            for k in ("logits", "weight_logits", "confidence", "x_denoised"):
                torch.testing.assert_close(batched[k][i, :n], single[k][0], atol=2e-5, rtol=1e-4)
            assert (batched["confidence"][i, n:] == 0).all()
            assert torch.isfinite(batched["E"][i]).all() and torch.isfinite(single["E"][0]).all()
            if n < 8:  # fewer than 8 matches: the DLT's null space has dimension > 1, so E is not
                continue  # unique and which null vector the SVD returns depends on the CPU's kernels
            s = torch.sign((batched["E"][i] * single["E"][0]).sum())
            torch.testing.assert_close(batched["E"][i] * s, single["E"][0], atol=1e-4, rtol=1e-3)


def test_permutation_equivariance_and_invariance():
    model = NACNet(**SMALL).eval()
    x = _x(2, 40)
    perm = torch.randperm(40)
    with torch.no_grad():
        a = model({"x": x})
        b = model({"x": x[:, perm]})
    for k in ("logits", "confidence", "delta"):
        torch.testing.assert_close(b[k], a[k][:, perm], atol=1e-5, rtol=1e-4)
    s = torch.sign((a["E"] * b["E"]).sum((-1, -2)))[:, None, None]
    torch.testing.assert_close(b["E"] * s, a["E"], atol=1e-4, rtol=1e-3)


def test_mute_noise_stage_switch():
    model = NACNet(**SMALL)
    x = _x(1, 20)
    model.set_mute_noise(True)
    out = model({"x": x})
    assert all((o["delta"] == 0).all() for o in out["blocks"])
    torch.testing.assert_close(out["x_denoised"], x)
    model.set_mute_noise(False)
    assert not (model({"x": x})["delta"] == 0).all()
    assert (model({"x": x, "mute_noise": True})["delta"] == 0).all()


def test_gradients_flow_and_are_finite():
    model = NACNet(**SMALL)
    out = model({"x": _x(2, 30), "mask": torch.ones(2, 30, dtype=torch.bool)})
    W = torch.randn(3, 3)
    sum(((o["E"] * W).sum() + o["logits"].sum() + o["delta"].sum()) for o in out["blocks"]).backward()
    grads = [p.grad for p in model.parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)


def test_bad_config_and_inputs():
    with pytest.raises(ValueError, match="unknown config"):
        NACNet(dimm=3)
    with pytest.raises(ValueError, match="dim"):
        NACNet(dim=0)
    model = NACNet(**SMALL)
    with pytest.raises(ValueError, match=r"\(B, N, 4\)"):
        model({"x": torch.zeros(10, 4)})
    with pytest.raises(ValueError, match="mask"):
        model({"x": torch.zeros(1, 10, 4), "mask": torch.ones(1, 9, dtype=torch.bool)})
