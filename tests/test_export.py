"""nacnet.export: onnxruntime and torch agree (1e-4) on the same input, dynamic N and B; the numpy
solver step for ONNX users against nacnet.geometry and a synthetic ground truth; the CLI."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from helpers import scene_np

from nacnet import NACNet
from nacnet.cli import main
from nacnet.export import (
    OUTPUT_NAMES,
    export_onnx,
    onnx_session,
    pose_numpy,
    run_onnx,
    weighted_eight_point_numpy,
)
from nacnet.geometry import pose_errors, weighted_eight_point
from nacnet.pretrained import save_weights

pytest.importorskip("onnxruntime")


@pytest.fixture(scope="module")
def model() -> NACNet:
    torch.manual_seed(0)
    return NACNet(dim=16, num_res_blocks=1, num_nac_blocks=2).eval()


@pytest.fixture(scope="module")
def onnx_file(model, tmp_path_factory):
    return export_onnx(model, tmp_path_factory.mktemp("onnx") / "tiny.onnx")


@pytest.mark.parametrize("B, N", [(1, 57), (3, 333), (2, 2000)])
def test_onnxruntime_matches_torch(model, onnx_file, B, N):
    g = torch.Generator().manual_seed(N)
    x = (torch.rand(B, N, 4, generator=g) - 0.5) * 0.8
    with torch.inference_mode():
        ref = model({"x": x})
    got = run_onnx(onnx_session(onnx_file), x.numpy())
    assert set(got) == set(OUTPUT_NAMES)
    for k in OUTPUT_NAMES:
        assert got[k].shape == tuple(ref[k].shape)
        assert np.abs(got[k] - ref[k].numpy()).max() < 1e-4, k


def test_muted_noise_model_exports(tmp_path):
    torch.manual_seed(1)
    m = NACNet(dim=8, num_res_blocks=0, num_nac_blocks=1, mute_noise=True).eval()
    p = export_onnx(m, tmp_path / "muted.onnx")
    x = np.random.default_rng(0).uniform(-0.5, 0.5, (40, 4)).astype(np.float32)
    got = run_onnx(onnx_session(p), x)  # (N, 4) input: batch axis added and removed
    assert np.array_equal(got["x_denoised"], x)


def test_numpy_eight_point_matches_torch():
    rng = np.random.default_rng(3)
    x, _, _, _ = scene_np(rng, 100, noise=1e-3)
    w = rng.uniform(0.1, 1.0, 100)
    E_np = weighted_eight_point_numpy(x, w)
    E_t = weighted_eight_point(torch.tensor(x), torch.tensor(w)).numpy()
    assert np.allclose(E_np, E_t, atol=1e-10)


def test_onnx_pipeline_recovers_synthetic_pose(tmp_path):
    """ONNX outputs + numpy eight-point + cv2.recoverPose on a clean scene with an all-inlier
    model (muted noise, positive weights): the exact pose of the numpy ground truth."""
    torch.manual_seed(2)
    m = NACNet(dim=16, num_res_blocks=1, num_nac_blocks=2, mute_noise=True).eval()
    with torch.no_grad():
        m.blocks[-1].cls_head[2].bias[0] = -30.0
    sess = onnx_session(export_onnx(m, tmp_path / "m.onnx"))
    x, R, t, _ = scene_np(np.random.default_rng(4), 200)
    out = run_onnx(sess, x.astype(np.float32))
    inliers = out["logits"] < 0
    assert inliers.all()
    E = weighted_eight_point_numpy(out["x_denoised"], out["confidence"])
    R_est, t_est, n_good = pose_numpy(E, x, inliers)
    eR, et = pose_errors(torch.tensor(R_est), torch.tensor(t_est), torch.tensor(R), torch.tensor(t))
    assert n_good > 150 and float(eR) < 0.01 and float(et) < 0.05


def test_export_errors(model, tmp_path):
    with pytest.raises(ValueError, match="NACNet"):
        export_onnx(torch.nn.Linear(4, 4), tmp_path / "x.onnx")
    with pytest.raises(IsADirectoryError):
        export_onnx(model, tmp_path)
    with pytest.raises(ValueError, match="opset"):
        export_onnx(model, tmp_path / "x.onnx", opset=5)
    with pytest.raises(FileNotFoundError):
        onnx_session(tmp_path / "missing.onnx")
    with pytest.raises(ValueError, match=r"\(B, N, 4\)"):
        run_onnx(None, np.zeros((3, 3), np.float32))


def test_cli_export(model, tmp_path, capsys):
    w = save_weights(model, tmp_path / "tiny.pt")
    out = tmp_path / "cli.onnx"
    assert main(["export", "--format", "onnx", str(out), "--weights", str(w)]) == 0
    text = capsys.readouterr().out
    assert out.is_file() and "check: onnxruntime vs torch" in text and ": ok" in text
    assert main(["export", str(tmp_path / "bad.txt"), "--weights", str(w)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "expected a file name ending in .onnx" in err[0]


def test_side_info_model_exports_with_extra_inputs(tmp_path, capsys):
    """A side-information model's graph has inputs x, ratios (float), mutual (bool) and agrees
    with torch (dynamic B and N); the ratios reach the graph; a missing one is a clear error."""
    from nacnet.export import input_names

    torch.manual_seed(3)
    m = NACNet(dim=16, num_res_blocks=1, num_nac_blocks=2, side_info=["ratio", "mutual"]).eval()
    assert input_names(m) == ["x", "ratios", "mutual"]
    sess = onnx_session(export_onnx(m, tmp_path / "side.onnx"))
    assert [(i.name, i.type) for i in sess.get_inputs()] == [
        ("x", "tensor(float)"),
        ("ratios", "tensor(float)"),
        ("mutual", "tensor(bool)"),
    ]
    g = torch.Generator().manual_seed(5)
    for B, N in ((1, 57), (3, 333)):
        x = (torch.rand(B, N, 4, generator=g) - 0.5) * 0.8
        r, mu = torch.rand(B, N, generator=g), torch.rand(B, N, generator=g) < 0.5
        with torch.inference_mode():
            ref = m({"x": x, "ratios": r, "mutual": mu})
            ref2 = m({"x": x, "ratios": r.flip(-1), "mutual": mu})
        got = run_onnx(sess, x.numpy(), ratios=r.numpy(), mutual=mu.numpy())
        got2 = run_onnx(sess, x.numpy(), ratios=r.flip(-1).numpy(), mutual=mu.numpy())
        for k in OUTPUT_NAMES:
            assert np.abs(got[k] - ref[k].numpy()).max() < 1e-4, k
            assert np.abs(got2[k] - ref2[k].numpy()).max() < 1e-4, k
        assert np.abs(got2["logits"] - got["logits"]).max() > 1e-3  # the ratios are read
    single = run_onnx(sess, x[0].numpy(), ratios=r[0].numpy(), mutual=mu[0].numpy())  # (N, 4), (N,)
    assert np.abs(single["logits"] - got["logits"][0]).max() < 1e-5
    with pytest.raises(ValueError, match=r"needs ratios= .*match_images"):
        run_onnx(sess, x.numpy(), mutual=mu.numpy())
    with pytest.raises(ValueError, match="ratios: expected shape"):
        run_onnx(sess, x.numpy(), ratios=r[:, :5].numpy(), mutual=mu.numpy())
    with pytest.raises(ValueError, match=r"in \[0, 1\]"):
        run_onnx(sess, x.numpy(), ratios=r.numpy() + 1.5, mutual=mu.numpy())
    # the CLI exports and checks it the same way
    w = save_weights(m, tmp_path / "side.pt")
    assert main(["export", str(tmp_path / "cli.onnx"), "--weights", str(w)]) == 0
    text = capsys.readouterr().out
    assert "ratios (B, N) float32" in text and "mutual (B, N) bool" in text and ": ok" in text
