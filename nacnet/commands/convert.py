"""``nacnet convert OFFICIAL.ckpt OUT.pt``: an official NACNet checkpoint as a nacnet weights file.

Reads the authors' PyTorch Lightning checkpoint (``torch.load(weights_only=True)``), converts it
(:mod:`nacnet.official`: key layout, the sign of the weight logit, the two unused heads dropped,
sizes from the shapes), writes ``OUT.pt`` (loadable with ``nacnet.load_pretrained`` and
``--weights``) and the model card ``OUT.md`` beside it (source file and sha256, inferred config,
stage and where it came from, what was dropped, how to cite), then reloads ``OUT.pt`` and checks
that it holds exactly the converted tensors.

The stage (noise head muted or active) and the noise scale are not stored in the checkpoint:
``--stage`` / ``--noise-scale`` set them; without them they are inferred (training args in the
checkpoint or its experiment folder, the Adam state) or the published models' values (stage 2,
3e-3) are assumed, and the output says which.
"""

from __future__ import annotations

import argparse

from nacnet.io import check_output_path

HELP = "convert an official NACNet checkpoint (PyTorch Lightning .ckpt) to a nacnet weights file"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("ckpt", metavar="OFFICIAL.ckpt", help="the authors' checkpoint (github.com/drormoran/NACNet)")
    parser.add_argument("out", metavar="OUT.pt", help="nacnet weights file to write (its model card goes to OUT.md)")
    parser.add_argument(
        "--stage",
        type=int,
        choices=(1, 2),
        default=None,
        help="1: noise-free stage (noise head muted), 2: noise head active (default: inferred "
        "from the file, else 2 as the published models)",
    )
    parser.add_argument(
        "--noise-scale",
        type=float,
        default=None,
        metavar="S",
        help="noise-head output scale, the official stereo_geod_th (default: inferred, else 3e-3 "
        "as every official conf)",
    )


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    src = Path(args.ckpt).expanduser()
    if not src.exists():
        raise FileNotFoundError(f"checkpoint not found: {src}")
    if src.is_dir():
        raise IsADirectoryError(f"OFFICIAL.ckpt: expected a file, got a directory: {src}")
    out = Path(args.out).expanduser()
    if out.suffix != ".pt":
        raise ValueError(f"OUT: expected a file name ending in .pt (a nacnet weights file), got {out}")
    if out.resolve() == src.resolve():
        raise ValueError(f"OUT: would overwrite the source checkpoint {src}")
    check_output_path(out, "OUT")
    if args.noise_scale is not None and not (0 < args.noise_scale < float("inf")):
        raise ValueError(f"--noise-scale: expected a positive number (official: 3e-3), got {args.noise_scale}")

    import torch

    from nacnet.official import convert_file
    from nacnet.pretrained import load_pretrained

    out, card, obj = convert_file(src, out, stage=args.stage, noise_scale=args.noise_scale)
    meta, conf = obj["meta"], obj["model_conf"]
    back = load_pretrained(out, device="cpu")
    same = all(torch.equal(back.state_dict()[k], v) for k, v in obj["state_dict"].items())
    d = meta["dropped"]
    print(
        f"read {src} (sha256 {meta['source_sha256'][:16]}..., {meta['source_bytes'] / 1e6:.1f} MB, "
        f"Lightning {meta.get('lightning_version', '?')}, epoch {meta.get('epoch', '?')}, "
        f"step {meta.get('global_step', '?')})"
    )
    print(
        f"model: NACNet(dim={conf['dim']}, num_res_blocks={conf['num_res_blocks']}, "
        f"num_nac_blocks={conf['num_nac_blocks']}), {meta['num_parameters']:,} parameters (sizes from the shapes)"
    )
    print(
        f"stage {meta['stage']} ({'noise head muted' if meta['stage'] == 1 else 'noise head active'}): "
        f"{meta['stage_source']}"
    )
    print(f"noise scale {meta['noise_scale']:g}: {meta['noise_scale_source']}")
    for h in meta.get("hints", []):
        print(f"note: {h}")
    print(
        f"dropped: {', '.join(d['heads']) or 'nothing'} ({d['keys']} tensors, {d['values']:,} values; unused by "
        "the published models); row 1 of each classification head's last layer negated (weight-logit sign)"
    )
    print(f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB) and the model card {card}")
    print(f"check: {out} reloaded, {len(obj['state_dict'])} tensors " + ("identical" if same else "DIFFER"))
    return 0 if same else 1
