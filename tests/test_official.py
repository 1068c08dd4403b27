"""The authors' Lightning checkpoints (issue 11): conversion checked against what the official
code computed on the fixtures in ``../shared/reference/official_nacnet/`` (its README.md), the
official key layout of ``state_dict_layout.json``, the error cases and the CLI paths.

The references are independent of nacnet: ``expected_stage{1,2}.npz`` were computed by the
official NACNet code on ``inputs.npz``; ``state_dict_layout.json`` is the official state dict's
key list; the paper-size check uses a numpy forward of the official block written from the
fixture README's definitions.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import SHARED_DATA, require_shared

from nacnet.cli import main
from nacnet.official import convert_checkpoint, infer_stage, load_official, official_layout, torch_load
from nacnet.pretrained import load_pretrained, read_weights

REF = Path(SHARED_DATA).resolve().parent / "reference" / "official_nacnet"
STAGES = {"stage1": 1, "stage2": 2}
TOL = {"f64": 1e-10, "f32": 1e-5}


@pytest.fixture(scope="module")
def ref() -> Path:
    require_shared(REF / "stage2.ckpt", "official NACNet fixtures")
    return REF


@pytest.fixture(scope="module")
def layout(ref) -> dict:
    return json.loads((ref / "state_dict_layout.json").read_text())


def _batch(x: np.ndarray, offsets: np.ndarray, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
    sizes = np.diff(offsets)
    xb = torch.zeros(len(sizes), int(sizes.max()), 4, dtype=dtype)
    mask = torch.zeros(len(sizes), int(sizes.max()), dtype=torch.bool)
    for i, n in enumerate(sizes):
        xb[i, :n] = torch.as_tensor(x[offsets[i] : offsets[i + 1]], dtype=dtype)
        mask[i, :n] = True
    return xb, mask


def _fp32(model):
    """The reference numbers are float32 / float64 computations: no bf16 autocast."""
    return model.set_precision("fp32") or model


def _unpad(t: torch.Tensor, offsets: np.ndarray) -> np.ndarray:
    return np.concatenate([t[i, : offsets[i + 1] - offsets[i]].double().numpy() for i in range(len(offsets) - 1)])


# ----------------------------------------------------------------------------------------------
# layout and numerics


@pytest.mark.parametrize("size", ["tiny", "paper"])
def test_layout_is_the_official_one(layout, size):
    ref = layout[size]
    ours = official_layout(ref["encoder_dim"], ref["n_blocks"], ref["n_eor_blocks"], ref["input_dim"])
    assert list(ours) == [e["key"] for e in ref["keys"]]  # same keys, same order
    for e in ref["keys"]:
        shape, nac, neg = ours[e["key"]]
        assert (list(shape), nac, neg) == (e["shape"], e["nacnet"], e["negate_row1"]), e["key"]
    assert len(ours) == ref["num_tensors"]


@pytest.mark.parametrize("stage", sorted(STAGES))
@pytest.mark.parametrize("prec", ["f64", "f32"])
def test_converted_checkpoint_reproduces_the_official_outputs(ref, stage, prec, device):
    inp, exp = np.load(ref / "inputs.npz"), np.load(ref / f"expected_{stage}.npz")
    model = load_pretrained(ref / f"{stage}.ckpt", device=device)  # the public one-line path
    assert model.conf["mute_noise"] == (stage == "stage1")  # inferred from the Adam state
    assert "Adam state" in model.meta["stage_source"]
    assert (model.conf["dim"], model.conf["num_res_blocks"], model.conf["num_nac_blocks"]) == (32, 2, 3)
    dtype = torch.float64 if prec == "f64" else torch.float32
    model = _fp32(model).to(dtype)
    off = inp["offsets"]
    xb, mask = _batch(inp[f"x_{prec}"], off, dtype)
    with torch.no_grad():
        out = model({"x": xb.to(device), "mask": mask.to(device)})
    out["blocks"] = [{k: v.cpu() for k, v in o.items()} for o in out["blocks"]]
    tol = TOL[prec]
    assert len(out["blocks"]) == 3
    for k, o in enumerate(out["blocks"]):
        logits = exp[f"logits_{prec}"][k]
        pairs = {
            "p_outlier": (_unpad(o["prob_outlier"], off), exp[f"p_outlier_{prec}"][k]),
            "c0": (_unpad(o["logits"], off), logits[:, 0]),
            "-c1": (_unpad(o["weight_logits"], off), -logits[:, 1]),
            "delta": (_unpad(o["delta"], off), exp[f"delta_{prec}"][k]),
            "x_denoised": (_unpad(o["x_denoised"], off), exp[f"x_denoised_{prec}"][k]),
            "weights": (_unpad(o["confidence"], off), exp[f"weights_{prec}"][k]),
        }
        for name, (got, want) in pairs.items():
            assert got.shape == want.shape, name
            assert np.abs(got - want).max() <= tol, (stage, prec, k, name, np.abs(got - want).max())
        for i in range(3):  # E up to sign
            E, Ee = o["E"][i].double().numpy(), exp[f"E_{prec}"][k, i]
            assert min(np.abs(E - Ee).max(), np.abs(E + Ee).max()) <= tol, (stage, prec, k, i)
    if prec == "f64":  # the same pair alone, no padding or mask: the same numbers
        n0, n1 = off[2], off[3]
        with torch.no_grad():
            alone = model({"x": torch.as_tensor(inp["x_f64"][n0:n1], device=device)[None]})
        assert np.abs(alone["prob_outlier"][0].cpu().numpy() - exp["p_outlier_f64"][2, n0:n1]).max() <= tol


def _official_block0_numpy(sd: dict, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Official block 0 in numpy float64 (fixture README): set layer LN(Softplus(fc_0 x +
    fc_1 mean(x))), residual blocks h + b2(b1(h)), class head Linear-Softplus-Linear -> (c0, c1)."""
    g = {k: v.double().numpy() for k, v in sd.items() if k.startswith("eor_blocks.0.")}

    def softplus(z):
        return np.logaddexp(0.0, z)

    def set_layer(pre, h):
        z = (
            h @ g[f"{pre}.fc_0.weight"].T
            + g[f"{pre}.fc_0.bias"]
            + (h.mean(0) @ g[f"{pre}.fc_1.weight"].T + g[f"{pre}.fc_1.bias"])
        )
        z = softplus(z)
        z = (z - z.mean(-1, keepdims=True)) / np.sqrt(z.var(-1, keepdims=True) + 1e-5)
        return z * g[f"{pre}.layer_norm.weight"] + g[f"{pre}.layer_norm.bias"]

    h = set_layer("eor_blocks.0.encoder.init_layer", x)
    j = 0
    while f"eor_blocks.0.encoder.blocks.{j}.b1.fc_0.weight" in g:
        h = h + set_layer(f"eor_blocks.0.encoder.blocks.{j}.b2", set_layer(f"eor_blocks.0.encoder.blocks.{j}.b1", h))
        j += 1
    m = "eor_blocks.0.class_head.mlp.mlp_layers"
    c = softplus(h @ g[f"{m}.0.weight"].T + g[f"{m}.0.bias"]) @ g[f"{m}.2.weight"].T + g[f"{m}.2.bias"]
    return c[:, 0], c[:, 1]


def _synthetic_paper_state_dict(layout: dict, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    sd = {}
    for e in layout["paper"]["keys"]:
        shape = tuple(e["shape"])
        fan_in = shape[1] if len(shape) == 2 else 1
        v = torch.randn(shape, generator=g) / float(np.sqrt(fan_in))
        if "layer_norm.weight" in e["key"]:
            v = 1.0 + 0.1 * torch.randn(shape, generator=g)
        sd[e["key"]] = v
    return sd


def test_synthetic_paper_size_checkpoint_loads_and_runs(layout, tmp_path):
    sd = _synthetic_paper_state_dict(layout)
    assert sum(v.numel() for v in sd.values()) == layout["paper"]["num_values"] == 22_143_024
    path = tmp_path / "paper.ckpt"
    torch.save({"epoch": 9, "global_step": 123, "pytorch-lightning_version": "2.4.0", "state_dict": sd}, path)
    with pytest.warns(UserWarning, match="assumed stage 2"):  # no Adam state: the published models' stage
        model = load_pretrained(path, device="cpu")
    assert (model.conf["dim"], model.conf["num_res_blocks"], model.conf["num_nac_blocks"]) == (512, 6, 3)
    assert not model.conf["mute_noise"] and model.conf["noise_scale"] == 3e-3
    assert model.num_parameters() == 20_551_698  # the paper's 22.14M less reg_head and features_head
    assert model.meta["stage"] == 2 and "stage 2" in model.meta["assumed"]
    assert model.meta["dropped"]["values"] == 22_143_024 - 20_551_698
    w = sd["eor_blocks.2.class_head.mlp.mlp_layers.2.weight"]
    assert torch.equal(model.blocks[2].cls_head[2].weight[0], w[0])
    assert torch.equal(model.blocks[2].cls_head[2].weight[1], -w[1])
    rng = np.random.default_rng(0)
    x = rng.uniform(-0.8, 0.8, size=(200, 4))
    c0, c1 = _official_block0_numpy(sd, x)
    model = _fp32(model).double()
    with torch.no_grad():
        out = model({"x": torch.as_tensor(x)[None]})
    b0 = out["blocks"][0]
    assert np.abs(b0["logits"][0].numpy() - c0).max() < 1e-10
    assert np.abs(b0["weight_logits"][0].numpy() + c1).max() < 1e-10
    assert torch.isfinite(out["E"]).all() and torch.isfinite(out["x_denoised"]).all()
    assert float(out["delta"].abs().max()) > 0  # stage 2: the noise head is on


# ----------------------------------------------------------------------------------------------
# stage and noise scale


def test_stage_and_noise_scale_inference(ref, tmp_path):
    ck1, ck2 = torch_load(ref / "stage1.ckpt"), torch_load(ref / "stage2.ckpt")
    assert infer_stage(ck1)["stage"] == 1 and infer_stage(ck2)["stage"] == 2
    st = infer_stage(ck2)
    assert st["noise_scale"] == 3e-3 and st["assumed"] == ["noise_scale 3e-3"]
    # explicit values win; a disagreement with the file is recorded
    st = infer_stage(ck2, stage=1, noise_scale=2e-3)
    assert (st["stage"], st["noise_scale"], st["assumed"]) == (1, 2e-3, [])
    assert any("differs" in h for h in st["hints"])
    # training args saved in the checkpoint (as a Namespace: still weights_only=True)
    hp = dict(
        ck1,
        hyper_parameters={
            "args": argparse.Namespace(noise_loss_weight=100.0, stereo_geod_th=2e-3, noise_norm_func="max_noise")
        },
    )
    p = tmp_path / "hp.ckpt"
    torch.save(hp, p)
    m = load_pretrained(p, device="cpu")
    assert not m.conf["mute_noise"] and m.conf["noise_scale"] == 2e-3
    assert "hyper_parameters" in m.meta["stage_source"] and m.meta["assumed"][0].startswith("architecture")
    with pytest.raises(ValueError, match="noise_norm_func"):
        convert_checkpoint(dict(ck1, hyper_parameters={"noise_norm_func": "from_data"}))
    # the official experiment folder: <exp>/chckpt/x.ckpt and <exp>/lightning_logs/version_0/hparams.yaml
    exp = tmp_path / "Experiments" / "run" / "v1"
    (exp / "chckpt").mkdir(parents=True)
    (exp / "lightning_logs" / "version_0").mkdir(parents=True)
    (exp / "lightning_logs" / "version_0" / "hparams.yaml").write_text(
        "noise_loss_weight: 0.0\nstereo_geod_th: 0.003\n"
    )
    shutil.copy(ref / "stage2.ckpt", exp / "chckpt" / "best.ckpt")
    m = load_official(exp / "chckpt" / "best.ckpt", device="cpu")
    assert m.conf["mute_noise"] and "hparams.yaml" in m.meta["stage_source"]
    # nothing to go by: stage 2 assumed, with a warning; an explicit stage silences it
    bare = {k: v for k, v in ck1.items() if k != "optimizer_states"}
    with pytest.warns(UserWarning, match="--stage 1"):
        obj = convert_checkpoint(bare)
    assert obj["model_conf"]["mute_noise"] is False and obj["meta"]["stage_source"].startswith("assumed")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert convert_checkpoint(bare, stage=1)["model_conf"]["mute_noise"] is True
        convert_checkpoint(ck1["state_dict"], stage=2)  # a bare state dict converts too
    with pytest.raises(ValueError, match="stage must be 1"):
        convert_checkpoint(ck1, stage=3)


# ----------------------------------------------------------------------------------------------
# errors


class NotPlainData:  # a class torch's weights_only loader refuses to build
    pass


def _edit(ref, fn):
    ck = torch_load(ref / "stage2.ckpt")
    fn(ck, ck["state_dict"])
    return ck


ERROR_CASES = {
    "another Lightning model": (
        lambda ref: {
            "pytorch-lightning_version": "2.4.0",
            "epoch": 0,
            "state_dict": {"backbone.conv1.weight": torch.zeros(8, 3, 3, 3)},
        },
        "not an official NACNet checkpoint: a checkpoint of another model",
    ),
    "Lightning without state_dict": (
        lambda ref: {"pytorch-lightning_version": "2.4.0", "epoch": 0},
        "without a 'state_dict'",
    ),
    "missing key": (
        lambda ref: _edit(ref, lambda c, sd: sd.pop("eor_blocks.1.noise_head.mlp.mlp_layers.2.bias")),
        "missing 1 key(s): 'eor_blocks.1.noise_head.mlp.mlp_layers.2.bias'",
    ),
    "extra key": (
        lambda ref: _edit(
            ref, lambda c, sd: sd.__setitem__("eor_blocks.0.class_head.mlp.mlp_layers.4.weight", torch.zeros(2, 32))
        ),
        "unexpected 1 key(s): 'eor_blocks.0.class_head.mlp.mlp_layers.4.weight'",
    ),
    "wrong shape": (
        lambda ref: _edit(
            ref, lambda c, sd: sd.__setitem__("eor_blocks.2.class_head.mlp.mlp_layers.2.weight", torch.zeros(3, 32))
        ),
        "eor_blocks.2.class_head.mlp.mlp_layers.2.weight: (3, 32), expected (2, 32)",
    ),
    "integer tensor": (
        lambda ref: _edit(
            ref,
            lambda c, sd: sd.__setitem__(
                "eor_blocks.0.encoder.init_layer.fc_1.bias", torch.zeros(32, dtype=torch.int64)
            ),
        ),
        "expected floating point",
    ),
    "NaN values": (
        lambda ref: _edit(
            ref, lambda c, sd: sd["eor_blocks.1.encoder.blocks.0.b2.fc_0.weight"].__setitem__((0, 0), float("nan"))
        ),
        "non-finite values",
    ),
    "first layer missing": (
        lambda ref: _edit(ref, lambda c, sd: sd.pop("eor_blocks.0.encoder.init_layer.fc_0.weight")),
        "'eor_blocks.0.encoder.init_layer.fc_0.weight' (the first set layer",
    ),
}


@pytest.mark.parametrize("case", sorted(ERROR_CASES))
def test_not_nacnet_checkpoints_are_named(ref, tmp_path, capsys, case):
    make, fragment = ERROR_CASES[case]
    p = tmp_path / "bad.ckpt"
    torch.save(make(ref), p)
    with pytest.raises(ValueError) as exc:
        load_pretrained(p, device="cpu")
    assert fragment in str(exc.value) and str(p) in str(exc.value)
    rc = main(["convert", str(p), str(tmp_path / "out.pt")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and err[0].startswith("nacnet convert: error:") and fragment in err[0]
    assert not (tmp_path / "out.pt").exists() and not (tmp_path / "out.md").exists()


def test_unreadable_files(ref, tmp_path):
    data = (ref / "stage2.ckpt").read_bytes()
    (tmp_path / "half.ckpt").write_bytes(data[: len(data) // 2])
    (tmp_path / "empty.ckpt").write_bytes(b"")
    torch.save({"state_dict": {}, "hyper_parameters": NotPlainData()}, tmp_path / "code.ckpt")
    for name, fragment in (
        ("half", "corrupt or truncated?"),
        ("empty", "the file is empty"),
        ("code", "NotPlainData"),
    ):  # refused, never unpickled
        for load in (load_pretrained, load_official):
            with pytest.raises(ValueError, match="not a readable") as exc:
                load(tmp_path / f"{name}.ckpt", device="cpu")
            assert fragment in str(exc.value), (name, str(exc.value))
    with pytest.raises(FileNotFoundError, match="weights file not found"):
        load_pretrained("gone.ckpt")
    with pytest.raises(FileNotFoundError, match="checkpoint not found"):
        load_official(tmp_path / "gone.ckpt")


# ----------------------------------------------------------------------------------------------
# CLI


def test_cli_convert_writes_weights_and_card(ref, tmp_path, capsys):
    out = tmp_path / "w" / "yfcc.pt"
    assert main(["convert", str(ref / "stage2.ckpt"), str(out)]) == 0
    text = capsys.readouterr().out
    assert "stage 2 (noise head active): Adam state" in text and "tensors identical" in text
    sha = hashlib.sha256((ref / "stage2.ckpt").read_bytes()).hexdigest()
    card = (tmp_path / "w" / "yfcc.md").read_text()
    for needed in (
        "stage2.ckpt",
        sha,
        "dim=32, num_res_blocks=2, num_nac_blocks=3",
        "**stage 2**",
        "Adam state",
        "assumed: noise_scale 3e-3",
        "`reg_head`, `features_head` (24 tensors",
        "row 1 of blocks.k.cls_head.2",
        "@inproceedings{moran2024consensus",
        "github.com/drormoran/NACNet",
        "Lightning 2.4.0",
    ):
        assert needed in card, needed
    obj = read_weights(out)  # a plain nacnet weights file now: no conversion on load
    assert obj["format"] == "nacnet-weights" and obj["meta"]["source_sha256"] == sha
    a, b = load_pretrained(out, device="cpu"), load_pretrained(ref / "stage2.ckpt", device="cpu")
    assert a.conf == b.conf
    assert all(torch.equal(v, b.state_dict()[k]) for k, v in a.state_dict().items())
    # --stage overrides what the file says, and says so
    assert main(["convert", str(ref / "stage2.ckpt"), str(tmp_path / "s1.pt"), "--stage", "1"]) == 0
    assert "differs from the inferred one" in capsys.readouterr().out
    assert load_pretrained(tmp_path / "s1.pt", device="cpu").conf["mute_noise"] is True
    for argv, fragment in (
        ([str(ref / "stage2.ckpt"), str(tmp_path / "x.onnx")], "ending in .pt"),
        ([str(tmp_path / "gone.ckpt"), str(tmp_path / "x.pt")], "checkpoint not found"),
        ([str(ref / "stage2.ckpt"), str(tmp_path / "x.pt"), "--noise-scale", "-1"], "--noise-scale"),
    ):
        assert main(["convert", *argv]) == 2
        assert fragment in capsys.readouterr().err


def test_weights_flag_takes_the_checkpoint_everywhere(ref, tmp_path, capsys):
    from nacnet.commands.demo import DEMO_DIR
    from nacnet.eval.benchmark import BenchmarkConfig, _load_model

    ckpt = ref / "stage2.ckpt"
    model, info = _load_model(BenchmarkConfig(methods=("nacnet",), weights=str(ckpt), device="cpu"))  # benchmark
    assert (
        model.conf["dim"] == 32 and info["weights_digest"] and info["training_data"]["official run name"] == "YFCC_SIFT"
    )
    assert main(["demo", "--weights", str(ckpt), "--out", str(tmp_path / "demo"), "--device", "cpu"]) == 0
    res = json.loads((tmp_path / "demo" / "demo.json").read_text())
    assert res["nacnet"]["weights"] == "official:stage2.ckpt"
    capsys.readouterr()
    # the acceptance path: convert, then estimate with the converted file (the tiny model finds no
    # pose: exit 1 is "ran, no pose")
    assert main(["convert", str(ckpt), str(tmp_path / "x.pt")]) == 0
    rc = main(
        [
            "estimate",
            str(DEMO_DIR / "castle_0003.jpg"),
            str(DEMO_DIR / "castle_0006.jpg"),
            "--weights",
            str(tmp_path / "x.pt"),
            "--pairs",
            str(DEMO_DIR / "pairs.txt"),
            "--device",
            "cpu",
        ]
    )
    out = capsys.readouterr().out
    assert rc in (0, 1) and "inliers:" in out and "pose error vs ground truth" in out
