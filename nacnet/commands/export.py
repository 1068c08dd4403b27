"""``nacnet export --format onnx OUT.onnx``: the network as an ONNX file (dynamic N).

Exports the network up to the last block's outlier logits, confidences and denoised matches
(:mod:`nacnet.export`: the eigen-solve of the weighted eight-point has no ONNX operator and runs
outside, see ``docs/usage.md``), then checks the file with onnxruntime against torch on random
matches (two sizes of N) unless ``--no-check``.
"""

from __future__ import annotations

import argparse

from nacnet.io import check_output_path

HELP = "export the network to ONNX (dynamic number of matches)"

CHECK_TOL = 1e-4


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("out", metavar="OUT.onnx", help="file to write")
    parser.add_argument("--format", choices=["onnx"], default="onnx", help="export format (only onnx)")
    parser.add_argument(
        "--weights",
        metavar="NAME_OR_PATH",
        default=None,
        help="shipped weights name, a weights file or an official NACNet .ckpt (default: the shipped model)",
    )
    parser.add_argument("--opset", type=int, default=17, help="ONNX opset (default 17)")
    parser.add_argument("--no-check", action="store_true", help="skip the onnxruntime vs torch check")


def check_export(model, path, sizes=(100, 1000), seed: int = 0) -> float:
    """Max abs difference between onnxruntime and torch outputs on random matches."""
    import numpy as np
    import torch

    from nacnet.export import onnx_session, run_onnx

    sess = onnx_session(path)
    g = torch.Generator().manual_seed(seed)
    import copy

    # the graph is float32 (export_onnx traces an fp32 copy): compare with the model in fp32
    model = copy.deepcopy(model).float().cpu().eval().set_precision("fp32")
    worst = 0.0
    for n in sizes:
        x = (torch.rand(2, n, 4, generator=g) - 0.5) * 0.8
        side = {"ratios": torch.rand(2, n, generator=g), "mutual": torch.rand(2, n, generator=g) < 0.5}
        with torch.inference_mode():
            ref = model({"x": x, **side})  # a 4-channel model ignores the side information
        got = run_onnx(sess, x.numpy(), ratios=side["ratios"].numpy(), mutual=side["mutual"].numpy())
        for key in ("logits", "confidence", "x_denoised"):
            worst = max(worst, float(np.abs(got[key] - ref[key].numpy()).max()))
    return worst


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from nacnet.commands.estimate import load_model  # lazy (as the next): torch, after the cheap checks
    from nacnet.export import export_onnx, input_names

    out = Path(args.out)
    if out.suffix.lower() != ".onnx":
        raise ValueError(f"OUT: expected a file name ending in .onnx, got {out}")
    check_output_path(out, "OUT")
    model = load_model(args.weights, "cpu", "fp32")  # the ONNX graph is float32: check against fp32
    export_onnx(model, out, opset=args.opset)
    conf = {k: model.conf[k] for k in ("dim", "num_res_blocks", "num_nac_blocks")}
    side = {"ratios": ", ratios (B, N) float32 Lowe ratios", "mutual": ", mutual (B, N) bool mutual-NN flags"}
    inputs = "input x (B, N, 4) normalized matches" + "".join(side[k] for k in input_names(model)[1:])
    print(
        f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB; model {conf}, opset {args.opset}; {inputs}; "
        "outputs logits (B, N), confidence (B, N), x_denoised (B, N, 4))"
    )
    if not args.no_check:
        diff = check_export(model, out)
        verdict = "ok" if diff <= CHECK_TOL else "MISMATCH"
        print(f"check: onnxruntime vs torch, max abs difference {diff:.2e} (tolerance {CHECK_TOL:g}): {verdict}")
        if diff > CHECK_TOL:
            return 1
    return 0
