"""Inference precision (``precision=`` of :func:`nacnet.load_pretrained` and
:func:`nacnet.estimate_relative_pose(_batch)`, ``--precision`` of the CLI), issue 10.

References are independent of the code under test: the ground-truth pose of a noise-free
synthetic scene (the all-inlier oracle's weighted eight-point is exact on it whatever its
confidences, so bf16 must still give the exact pose), and the float32 forward of the same
weights within bf16's rounding."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from helpers import rotation_np, tiny_model

from nacnet import NACNet, estimate_relative_pose, estimate_relative_pose_batch, load_pretrained
from nacnet.cli import main
from nacnet.commands.demo import DEMO_DIR
from nacnet.geometry import pose_errors
from nacnet.models.nacnet import bf16_supported, resolve_precision
from nacnet.pretrained import save_weights

K = np.array([[800.0, 0.0, 319.5], [0.0, 780.0, 239.5], [0.0, 0.0, 1.0]])


def _scene(n=300, seed=0):
    rng = np.random.default_rng(seed)
    R = rotation_np(rng, 20.0)
    t = rng.normal(size=3)
    t /= np.linalg.norm(t)
    X = np.column_stack([rng.uniform(-2, 2, n), rng.uniform(-1.5, 1.5, n), rng.uniform(4, 8, n)])
    X1 = X @ R.T + t
    proj = lambda P: (P[:, :2] / P[:, 2:]) * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]  # noqa: E731
    return proj(X), proj(X1), R, t


def test_resolve_precision():
    assert resolve_precision("fp32", "cpu") == "fp32"
    assert resolve_precision("BF16", "cpu") == "bf16"
    assert (
        resolve_precision(None, "cpu")
        == resolve_precision("auto", "cpu")
        == ("bf16" if bf16_supported("cpu") else "fp32")
    )
    amx = bf16_supported("cpu")
    # auto: bf16 only where it was measured faster: compiled, or an eager model >= 256 wide
    assert resolve_precision("auto", "cpu", dim=128) == "fp32"
    assert resolve_precision("auto", "cpu", dim=128, compiled=True) == ("bf16" if amx else "fp32")
    assert resolve_precision("auto", "cpu", dim=512) == ("bf16" if amx else "fp32")
    assert resolve_precision("fp32", "cpu", dim=512, compiled=True) == "fp32"
    with pytest.raises(ValueError, match="fp32, bf16 or auto"):
        resolve_precision("fp16", "cpu")


def test_load_pretrained_precision(tmp_path):
    torch.manual_seed(0)
    path = save_weights(NACNet(dim=16, num_res_blocks=1, num_nac_blocks=2), tmp_path / "w.pt")
    assert load_pretrained(path, "cpu", precision="fp32").precision == "fp32"
    assert load_pretrained(path, "cpu", precision="bf16").precision == "bf16"
    assert load_pretrained(path, "cpu").precision == "fp32"  # auto: a narrow eager model stays fp32
    with pytest.raises(ValueError, match="precision"):
        load_pretrained(path, "cpu", precision="half")


def test_bf16_call_gives_the_exact_pose_and_leaves_the_model_alone():
    oracle = tiny_model(all_inlier=True)
    k0, k1, R, t = _scene()
    res = estimate_relative_pose(k0, k1, K, K, model=oracle, precision="bf16")
    assert oracle.precision == "fp32"  # the caller's model is not changed
    eR, et = pose_errors(torch.tensor(res["R"]), torch.tensor(res["t"]), torch.tensor(R), torch.tensor(t))
    assert res["success"] and float(eR) < 1e-3 and float(et) < 1e-3  # degrees
    batch = estimate_relative_pose_batch([k0, k0[:200]], [k1, k1[:200]], K, K, model=oracle, precision="bf16")
    for r in batch:
        eR, et = pose_errors(torch.tensor(r["R"]), torch.tensor(r["t"]), torch.tensor(R), torch.tensor(t))
        assert r["success"] and float(eR) < 1e-3 and float(et) < 1e-3
    with pytest.raises(ValueError, match="precision"):
        estimate_relative_pose(k0, k1, K, K, model=oracle, precision="int8")


def test_bf16_scores_close_to_fp32():
    model = tiny_model(seed=1)
    k0, k1, _, _ = _scene(seed=2)
    k0 = k0 + np.random.default_rng(3).normal(scale=1.0, size=k0.shape)  # noisy: scores in (0, 1)
    a = estimate_relative_pose(k0, k1, K, K, model=model, precision="fp32", checks=False)
    b = estimate_relative_pose(k0, k1, K, K, model=model, precision="bf16", checks=False)
    # bf16 keeps ~3 significant digits: confidences within a few %, denoised pixels within 0.05 px
    assert np.allclose(a["confidence"], b["confidence"], rtol=0.1, atol=1e-6)
    assert np.abs(a["kpts0_denoised"] - b["kpts0_denoised"]).max() < 0.05


def test_cli_precision(tmp_path, capsys):
    torch.manual_seed(0)
    w = save_weights(NACNet(dim=16, num_res_blocks=1, num_nac_blocks=2), tmp_path / "tiny.pt")
    img0, img1 = DEMO_DIR / "castle_0003.jpg", DEMO_DIR / "castle_0006.jpg"
    kk = "919.8266667 921.8365625 506.5633333 335.4339502"
    out = {}
    for p in ("fp32", "bf16"):
        rc = main(
            [
                "estimate",
                str(img0),
                str(img1),
                "--weights",
                str(w),
                "--K0",
                kk,
                "--precision",
                p,
                "--json",
                str(tmp_path / f"{p}.json"),
            ]
        )
        assert rc in (0, 1)
        out[p] = json.loads((tmp_path / f"{p}.json").read_text())
    capsys.readouterr()
    assert out["fp32"]["num_matches"] == out["bf16"]["num_matches"]
    s32 = np.array(out["fp32"]["matches"]["scores"])
    s16 = np.array(out["bf16"]["matches"]["scores"])
    assert np.abs(s32 - s16).max() < 0.05
    with pytest.raises(SystemExit) as exc:
        main(["estimate", str(img0), str(img1), "--precision", "fp16"])
    assert exc.value.code == 2
    assert "invalid choice: 'fp16'" in capsys.readouterr().err
