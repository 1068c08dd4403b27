"""torch.compile of the NAC blocks (``NACNet.set_compile``), issue 10: one small compiled test
(compiling is slow on 2 cores): compiled and eager outputs agree, a pair's result does not depend
on its batch or padding, a new number of matches does not recompile, and back to eager."""

from __future__ import annotations

import pytest
import torch

from nacnet import NACNet
from nacnet.models.nacnet import compile_available


def _pair(n: int, seed: int) -> torch.Tensor:
    return torch.randn(n, 4, generator=torch.Generator().manual_seed(seed)) * 0.5


def _batch(pairs: list[torch.Tensor], n_pad: int) -> tuple[torch.Tensor, torch.Tensor]:
    x = torch.randn(len(pairs), n_pad, 4) * 50.0  # garbage padding
    mask = torch.zeros(len(pairs), n_pad, dtype=torch.bool)
    for i, p in enumerate(pairs):
        x[i, : len(p)] = p
        mask[i, : len(p)] = True
    return x, mask


@pytest.mark.slow
def test_compiled_blocks_match_eager_for_any_n_and_padding():
    ok, why = compile_available()
    if not ok:
        pytest.skip(f"torch.compile unavailable here: {why}")
    from torch._dynamo.utils import counters

    torch.manual_seed(0)
    model = NACNet(dim=16, num_res_blocks=1, num_nac_blocks=2).eval()
    a, b, c = _pair(120, 1), _pair(75, 2), _pair(201, 3)
    with torch.inference_mode():
        xa, ma = _batch([a, b], 130)
        ref = model({"x": xa, "mask": ma})  # eager
        model.set_compile(True)
        assert model.compiled
        out = model({"x": xa, "mask": ma})
        frames = counters["frames"]["ok"]
        # pair a again, in another batch with another padded length (a new N: no recompile)
        xb, mb = _batch([c, a], 260)
        out2 = model({"x": xb, "mask": mb})
        assert counters["frames"]["ok"] == frames, "a new number of matches recompiled"
        model.set_compile(False)
        assert not model.compiled
        ref2 = model({"x": xb, "mask": mb})
    # compiled == eager up to float32 rounding (fused kernels sum in another order)
    for k in ("logits", "confidence", "x_denoised"):
        assert torch.allclose(out[k], ref[k], atol=1e-5, rtol=1e-4), k
        assert torch.allclose(out2[k], ref2[k], atol=1e-5, rtol=1e-4), k
    err = min(float((out["E"][0] - sign * ref["E"][0]).abs().max()) for sign in (1, -1))
    assert err < 1e-5
    # pair a: the same result in both batches (padding / batch mates never enter it)
    assert torch.allclose(out["logits"][0, :120], out2["logits"][1, :120], atol=1e-5)
    assert torch.allclose(out["confidence"][0, :120], out2["confidence"][1, :120], atol=1e-6, rtol=1e-4)
    assert torch.all(out2["confidence"][1, 120:] == 0)


def test_no_compiler_stays_eager_with_one_warning(monkeypatch, caplog):
    import shutil

    monkeypatch.setattr(shutil, "which", lambda name: None)
    torch.manual_seed(0)
    model = NACNet(dim=8, num_res_blocks=0, num_nac_blocks=1)
    with caplog.at_level("WARNING", logger="nacnet"):
        model.set_compile(True)
    assert not model.compiled
    msgs = [r.getMessage() for r in caplog.records if r.name == "nacnet"]
    assert len(msgs) == 1 and "torch.compile unavailable, running eager" in msgs[0] and "C++ compiler" in msgs[0]


def test_compile_failure_at_first_call_falls_back_to_eager(monkeypatch, caplog):
    import nacnet.models.nacnet as nm

    def broken(*args):
        raise RuntimeError("inductor exploded")

    monkeypatch.setattr(nm, "_COMPILED_FN", broken)
    monkeypatch.setattr(nm, "_COMPILE_FAILED", None)
    torch.manual_seed(0)
    model = NACNet(dim=8, num_res_blocks=1, num_nac_blocks=2).eval()
    x = _pair(40, 4)[None]
    with torch.inference_mode():
        ref = model({"x": x})
        model.set_compile(True)
        with caplog.at_level("WARNING", logger="nacnet"):
            out = model({"x": x})
            out = model({"x": x})  # the second call: eager without a new warning
    msgs = [r.getMessage() for r in caplog.records if r.name == "nacnet"]
    assert len(msgs) == 1 and "failed, running eager" in msgs[0] and "inductor exploded" in msgs[0]
    assert torch.allclose(out["logits"], ref["logits"], atol=1e-6)
    ok, why = nm.compile_available()
    assert not ok and "inductor exploded" in why
