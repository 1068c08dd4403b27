"""nacnet.models.nacnet.softplus (issue 25) against torch.nn.functional.softplus: values over the
whole float32 range (with float64 as the arbiter), gradients, dtypes, and the set layer / model
that use it against the same modules run with ``F.softplus``."""

from __future__ import annotations

import pytest
import torch
from torch.nn import functional as F

import nacnet.models.nacnet as nm
from nacnet.models.nacnet import NACNet, SetLayer, softplus


def _grid() -> torch.Tensor:
    """Every scale of float32: a dense grid around the threshold and the transition, powers of
    two up to the largest finite float, both signs, zeros, infinities."""
    dense = torch.linspace(-120.0, 120.0, 1_200_001)
    near = torch.cat([torch.linspace(19.0, 21.0, 20001), torch.linspace(-21.0, -19.0, 20001)])
    powers = torch.tensor([2.0**e for e in range(-149, 128)])
    big = torch.tensor([3.4e38, 1e30, 1e10, 88.7, 89.0, 103.9, 104.0, 1e-45, 0.0])
    special = torch.tensor([float("inf"), -float("inf")])
    return torch.cat([dense, near, powers, -powers, big, -big, special])


def test_values_match_f_softplus_float32() -> None:
    x = _grid()
    y, ref = softplus(x), F.softplus(x)
    assert y.dtype == torch.float32 and y.shape == x.shape
    assert torch.equal(torch.isinf(y), torch.isinf(ref)) and not torch.isnan(y).any()
    fin = torch.isfinite(ref)
    assert float((y[fin] - ref[fin]).abs().max()) < 1e-6
    # and as close to the exact value (float64) as F.softplus itself is
    exact = F.softplus(x.double())
    err, ref_err = (y.double() - exact)[fin].abs().max(), (ref.double() - exact)[fin].abs().max()
    assert float(err) <= float(ref_err) + 1e-7
    assert bool((y[fin] >= 0).all())  # softplus is positive (-0.0 >= 0 too)


def test_nan_propagates() -> None:
    y = softplus(torch.tensor([float("nan"), 1.0]))
    assert torch.isnan(y[0]) and not torch.isnan(y[1])


@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-13), (torch.bfloat16, 0.0), (torch.float16, 0.0)])
def test_other_dtypes(dtype: torch.dtype, tol: float) -> None:
    x = torch.linspace(-30.0, 30.0, 60001).to(dtype)
    if dtype == torch.float16:
        x = torch.linspace(-10.0, 10.0, 20001).to(dtype)
    y, ref = softplus(x), F.softplus(x)
    assert y.dtype == dtype
    # half types: computed in float32 and rounded once, as ATen: at most one unit in the last
    # place of the half type apart (tol 0 means "one ulp of ref")
    diff = (y.double() - ref.double()).abs()
    bound = tol if tol else torch.finfo(dtype).eps * ref.double().abs().clamp_min(2.0**-14) * 1.01
    assert bool((diff <= bound).all()), float(diff.max())


def test_gradient_equals_f_softplus() -> None:
    x = torch.cat([_grid()[:-2], torch.randn(1000) * 5])  # no infinities (their gradient is NaN-free but 0*inf)
    a = x.clone().requires_grad_(True)
    b = x.clone().requires_grad_(True)
    g = torch.randn(x.shape, generator=torch.Generator().manual_seed(0))
    (softplus(a) * g).sum().backward()
    (F.softplus(b) * g).sum().backward()
    assert torch.equal(a.grad, b.grad)


def test_gradcheck_float64() -> None:
    x = (torch.randn(64, dtype=torch.float64, generator=torch.Generator().manual_seed(1)) * 8).requires_grad_(True)
    assert torch.autograd.gradcheck(softplus, (x,))


def test_no_autograd_graph_in_inference() -> None:
    x = torch.randn(10, requires_grad=True)
    with torch.no_grad():
        y = softplus(x)
    assert not y.requires_grad
    assert torch.allclose(y, F.softplus(x.detach()), atol=1e-6)


def _with_f_softplus(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(nm, "softplus", F.softplus)


def test_set_layer_against_f_softplus(monkeypatch: pytest.MonkeyPatch) -> None:
    torch.manual_seed(0)
    layer = SetLayer(16, 32)
    h = torch.randn(2, 300, 16) * 3
    mask = torch.rand(2, 300) < 0.8
    count = mask.sum(1, keepdim=True).float()
    hp = h.clone().requires_grad_(True)
    w = torch.randn(2, 300, 32)  # a random linear loss (sum(y^2) of a LayerNorm output is ~constant)
    y = layer(hp, mask, count)
    (y * w).sum().backward()
    g_fast = [hp.grad.clone()] + [p.grad.clone() for p in layer.parameters()]
    layer.zero_grad()
    _with_f_softplus(monkeypatch)
    hr = h.clone().requires_grad_(True)
    yr = layer(hr, mask, count)
    (yr * w).sum().backward()
    g_ref = [hr.grad] + [p.grad for p in layer.parameters()]
    assert float((y - yr).detach().abs().max()) < 1e-5  # after LayerNorm: a few float32 roundings
    for a, b in zip(g_fast, g_ref):
        assert torch.allclose(a, b, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_model_forward_against_f_softplus(monkeypatch: pytest.MonkeyPatch, precision: str) -> None:
    torch.manual_seed(0)
    model = NACNet(dim=32, num_res_blocks=2, num_nac_blocks=2, side_info=["ratio"]).eval().set_precision(precision)
    g = torch.Generator().manual_seed(3)
    data = {
        "x": torch.randn(2, 200, 4, generator=g) * 0.5,
        "ratios": torch.rand(2, 200, generator=g),
        "mask": torch.rand(2, 200, generator=g) < 0.9,
    }
    with torch.inference_mode():
        fast = model(data)
        _with_f_softplus(monkeypatch)
        ref = model(data)
    tol = 1e-5 if precision == "fp32" else 2e-2
    for k in ("logits", "confidence", "x_denoised"):
        assert float((fast[k] - ref[k]).abs().max()) <= tol * max(1.0, float(ref[k].abs().max())), k
    # E is defined up to sign
    e, r = fast["E"], ref["E"]
    s = torch.sign((e * r).sum((-1, -2), keepdim=True))
    assert float((e * s - r).abs().max()) < (1e-4 if precision == "fp32" else 5e-2)


def _grid64() -> torch.Tensor:
    """float64's whole range: the float32 grid plus powers of two up to the largest double."""
    powers = torch.tensor([2.0**e for e in range(-1074, 1024, 7)], dtype=torch.float64)
    big = torch.tensor([1.7e308, 1e300, 1e20, 745.0, 746.0, 709.0, 710.0], dtype=torch.float64)
    return torch.cat([_grid().double(), powers, -powers, big, -big])


def test_values_and_gradient_float64_whole_range() -> None:
    x = _grid64()
    y, ref = softplus(x), F.softplus(x)
    assert y.dtype == torch.float64
    assert torch.equal(torch.isinf(y), torch.isinf(ref)) and not torch.isnan(y).any()
    fin = torch.isfinite(ref)
    assert float((y[fin] - ref[fin]).abs().max()) < 1e-12
    xf = x[torch.isfinite(x)]
    a, b = xf.clone().requires_grad_(True), xf.clone().requires_grad_(True)
    g = torch.randn(xf.shape, dtype=torch.float64, generator=torch.Generator().manual_seed(2))
    (softplus(a) * g).sum().backward()
    (F.softplus(b) * g).sum().backward()
    assert torch.equal(a.grad, b.grad)


def test_input_untouched_and_layouts() -> None:
    x = torch.randn(64, 48, generator=torch.Generator().manual_seed(4)) * 30
    x0 = x.clone()
    for v in (x, x.t(), x[:, ::3], x[5]):  # contiguous, transposed, strided, a view
        y = softplus(v)
        assert y.shape == v.shape and float((y - F.softplus(v)).abs().max()) < 1e-6
    assert torch.equal(x, x0)  # the in-place steps act on a new tensor, never on the input
    y = softplus(torch.empty(0, 3))
    assert y.shape == (0, 3)


def test_integer_input_goes_to_f_softplus() -> None:
    with pytest.raises((RuntimeError, NotImplementedError)):  # as F.softplus: no integer kernel
        softplus(torch.arange(3))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_is_f_softplus_itself() -> None:
    x = _grid().cuda()
    assert torch.equal(softplus(x), F.softplus(x))
    a = x[torch.isfinite(x)].clone().requires_grad_(True)
    b = a.detach().clone().requires_grad_(True)
    softplus(a).sum().backward()
    F.softplus(b).sum().backward()
    assert torch.equal(a.grad, b.grad)


def test_onnx_export_keeps_one_softplus_op(tmp_path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The ONNX export (TorchScript tracing) sees F.softplus: the exported graph's operators are
    exactly those of the same model exported with ``F.softplus`` patched in (the regression this
    guards: the fast path's ``maximum(..., out=)`` has no ONNX symbolic)."""
    onnx = pytest.importorskip("onnx")
    from nacnet.export import export_onnx

    torch.manual_seed(0)
    model = NACNet(dim=16, num_res_blocks=1, num_nac_blocks=2).eval()
    fast = [n.op_type for n in onnx.load(str(export_onnx(model, tmp_path / "a.onnx"))).graph.node]
    _with_f_softplus(monkeypatch)
    ref = [n.op_type for n in onnx.load(str(export_onnx(model, tmp_path / "b.onnx"))).graph.node]
    assert fast == ref and "Softplus" in fast
