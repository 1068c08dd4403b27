"""bf16 precision of NACNet (``set_precision("bf16")``): what must stay float32 does, the outputs
agree with the float32 forward within bf16's rounding, padding still does not change a pair's
result, and a bf16 training run is finite and learns like the float32 one from the same seed."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from nacnet import NACNet
from nacnet.config import resolve_config
from nacnet.models.nacnet import check_precision

pytestmark = pytest.mark.filterwarnings("ignore::UserWarning")


def _model(seed: int = 0, dim: int = 32) -> NACNet:
    torch.manual_seed(seed)
    m = NACNet(dim=dim, num_res_blocks=2, num_nac_blocks=2).eval()
    with torch.no_grad():  # noise heads of a realistic size (trained models: |delta| ~ 1e-3)
        for b in m.blocks:
            b.noise_head[2].weight.mul_(3.0)
    return m


def _inputs(seed: int = 1, b: int = 2, n: int = 300):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(b, n, 4, generator=g) * 0.5
    mask = torch.ones(b, n, dtype=torch.bool)
    if b > 1:
        mask[1, 200:] = False
    return x, mask


def _sign_aligned_diff(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Per pair max |a - s b| over the sign s in {1, -1} that fits better (E is up to sign)."""
    d1 = (a - b).flatten(1).abs().amax(1)
    d2 = (a + b).flatten(1).abs().amax(1)
    return torch.minimum(d1, d2)


def test_precision_names_are_checked():
    assert check_precision("BF16") == "bf16"
    with pytest.raises(ValueError, match="expected one of"):
        NACNet(dim=8, num_res_blocks=0, num_nac_blocks=1).set_precision("fp16")


def test_config_key_is_validated():
    with pytest.raises(ValueError, match="train.precision"):
        resolve_config({"train": {"precision": "half"}})
    assert resolve_config({"train": {"precision": "BF16"}})["train"]["precision"] == "bf16"
    assert resolve_config({})["train"]["precision"] == "fp32"


def test_bf16_outputs_float32_and_close_to_fp32():
    m = _model()
    x, mask = _inputs()
    with torch.no_grad():
        ref = m({"x": x, "mask": mask})
        m.set_precision("bf16")
        out = m({"x": x, "mask": mask})
    for k in ("logits", "weight_logits", "confidence", "delta", "x_denoised", "E"):
        assert out[k].dtype == ref[k].dtype == torch.float32, k
    # geometry in float32: x - delta is computed from the float32 input, exactly
    xm = torch.where(mask.unsqueeze(-1), x, torch.zeros_like(x))
    assert torch.equal(out["blocks"][0]["x_denoised"], (xm - out["blocks"][0]["delta"]) * mask.unsqueeze(-1))
    # tolerances: bf16 rounds to 2^-9 relative (~0.2 %) per op; after ~10 layers a few 1e-2
    # on logits of order 1, a few % on the confidences, on delta a few % of its scale
    assert (out["logits"] - ref["logits"]).abs().max() < 0.05
    rel = (out["confidence"] - ref["confidence"]).abs() / ref["confidence"].clamp_min(1e-12)
    assert rel[mask].max() < 0.1
    assert (out["delta"] - ref["delta"]).abs().max() < 0.05 * ref["delta"].abs().max()
    assert _sign_aligned_diff(out["E"], ref["E"]).max() < 0.02
    # padding is still exact zeros and the confidences still sum to one
    assert torch.all(out["confidence"][~mask] == 0)
    assert torch.allclose(out["confidence"].sum(-1), torch.ones(2), atol=1e-5)


def test_bf16_padding_does_not_change_a_pair():
    m = _model(seed=2).set_precision("bf16")
    x, _ = _inputs(seed=3, b=1, n=150)
    padded = torch.cat([x, torch.randn(1, 90, 4) * 100.0], 1)  # garbage padding
    mask = torch.zeros(1, 240, dtype=torch.bool)
    mask[:, :150] = True
    with torch.no_grad():
        alone = m({"x": x})
        pad = m({"x": padded, "mask": mask})
    # the same computation up to the summation order of the per-pair mean (bf16 rounding)
    assert (alone["logits"] - pad["logits"][:, :150]).abs().max() < 0.02
    assert _sign_aligned_diff(alone["E"], pad["E"]).max() < 5e-3


def test_bf16_training_is_finite_learns_and_resumes_across_precisions(tmp_path, tiny_config):
    from nacnet.training import train

    def run(precision: str, steps: int, out: str, resume: bool = False):
        raw = tiny_config(steps=steps, batch_size=8, lr=1e-3, log_every=5, checkpoint_every=10, precision=precision)
        raw["model"] = {"dim": 32, "num_res_blocks": 1, "num_nac_blocks": 2, "mute_noise": True}
        raw["data"]["train"]["sources"]["syn"]["num_pairs"] = 64
        s = train(resolve_config(raw), out_dir=tmp_path / out, resume=resume)
        rows = [json.loads(r) for r in (tmp_path / out / "metrics.jsonl").read_text().splitlines()]
        return s, [r["loss"] for r in rows if r["type"] == "train"]

    s32, l32 = run("fp32", 40, "fp32")
    s16, l16 = run("bf16", 40, "bf16")
    print("loss fp32", np.round(l32, 3), "bf16", np.round(l16, 3))
    assert s16["precision"] == "bf16" and s16["num_skipped"] == 0
    assert all(np.isfinite(l16))
    assert np.mean(l16[-2:]) < 0.85 * np.mean(l16[:2])  # it learns
    # same seed, same data order: the two curves stay within a few % of each other
    assert abs(np.mean(l16[-2:]) - np.mean(l32[-2:])) < 0.1 * np.mean(l32[-2:])
    # a float32 run resumed in bf16 (the checkpoint holds float32 weights and Adam state)
    run("fp32", 20, "switch")
    s, losses = run("bf16", 40, "switch", resume=True)
    assert s["start_step"] == 20 and s["num_skipped"] == 0 and all(np.isfinite(losses))
    assert abs(np.mean(losses[-2:]) - np.mean(l32[-2:])) < 0.1 * np.mean(l32[-2:])


def test_compiled_bf16_training_matches_eager(tmp_path, tiny_config, monkeypatch):
    """train.compile: the trainer runs the compiled blocks (graph capture and autograd through
    torch.compile; the aot_eager backend keeps it fast: inductor's C++ build is exercised by
    tests/models/test_compile.py) and the losses equal the eager run's."""
    import nacnet.models.nacnet as nm
    from nacnet.training import train

    def run(compile_: bool, out: str):
        raw = tiny_config(
            steps=10, batch_size=4, lr=1e-3, log_every=5, checkpoint_every=10, precision="bf16", compile=compile_
        )
        s = train(resolve_config(raw), out_dir=tmp_path / out)
        rows = [json.loads(r) for r in (tmp_path / out / "metrics.jsonl").read_text().splitlines()]
        return s, [r["loss"] for r in rows if r["type"] == "train"]

    s_e, l_e = run(False, "eager")
    monkeypatch.setenv("NACNET_COMPILE_BACKEND", "aot_eager")
    monkeypatch.setattr(nm, "_COMPILED_FN", None)
    s_c, l_c = run(True, "compiled")
    assert s_c["compiled"] and not s_e["compiled"] and s_c["num_skipped"] == 0
    assert np.allclose(l_c, l_e, rtol=2e-2), (l_c, l_e)
    assert "includes the one-time torch.compile" in (tmp_path / "compiled" / "train.log").read_text()
