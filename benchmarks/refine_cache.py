"""Cache the shipped network's outputs on the development sets, for the refinement (issue 28)
and quality (issue 26) sweeps: one forward per pair, then every option is swept on the cache.

    python benchmarks/refine_cache.py [--sets a,b] [--out ~/.cache/nacnet/refine-v5]

Per set, ``<out>/<set>.npz`` (written atomically) holds for pair ``i``: ``x{i}`` (N, 4) float64
normalized matches, ``labels{i}`` (N,) GT inlier labels (OTM, paper Sec. 4.1), ``p{i}`` outlier probability,
``w{i}`` confidence (last block), ``xd{i}`` denoised matches, ``E{i}`` (3, 3) last block's E,
``Ep{i}`` the block before's E, ``R{i}``, ``t{i}`` GT, ``f{i}`` mean focal (px). A set already
written is skipped (resumable).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

SETS = (
    "strecha_castlep30",
    "middlebury_dino",
    "sceaux_castle",
    "bundler_kermit",  # validation
    "instantngp_fox",
    "lund_door",
    "strecha_herzjesusp25",
    "astrovision_vesta",
    "ethiopianhead",
)  # training


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default=str(Path(__file__).resolve().parents[1] / ".." / "shared" / "data"))
    ap.add_argument("--sets", default=",".join(SETS))
    ap.add_argument(
        "--out", default=str(Path(os.environ.get("NACNET_CACHE", "~/.cache/nacnet")).expanduser() / "refine-v5")
    )
    args = ap.parse_args()
    from nacnet.data.image_pairs import ImagePairDataset
    from nacnet.pretrained import load_pretrained

    torch.manual_seed(0)
    model = load_pretrained("nacnet-cpu-v5", "cpu").eval()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for name in args.sets.split(","):
        dst = out / f"{name}.npz"
        if dst.exists():
            continue
        ds = ImagePairDataset(Path(args.data) / name)
        rec: dict[str, np.ndarray] = {}
        for i in tqdm(range(len(ds)), desc=name, file=sys.stdout, mininterval=10):
            s = ds[i]
            x = s["x"].double()
            data = {"x": x[None].float(), "ratios": s["ratios"][None].float(), "mutual": s["mutual"][None]}
            with torch.inference_mode():
                pred = model(data)
            K0, K1 = s["K0"].double(), s["K1"].double()
            rec[f"x{i}"] = x.numpy()
            rec[f"labels{i}"] = s["labels"].numpy().astype(bool)
            rec[f"p{i}"] = pred["prob_outlier"][0].float().numpy()
            rec[f"w{i}"] = pred["confidence"][0].float().numpy()
            rec[f"xd{i}"] = pred["x_denoised"][0].double().numpy()
            rec[f"E{i}"] = pred["E"][0].double().numpy()
            rec[f"Ep{i}"] = pred["blocks"][-2]["E"][0].double().numpy()
            rec[f"R{i}"] = s["R"].double().numpy()
            rec[f"t{i}"] = s["t"].double().numpy()
            rec[f"f{i}"] = np.array(0.25 * float(K0[0, 0] + K0[1, 1] + K1[0, 0] + K1[1, 1]))
            rec[f"ratios{i}"] = s["ratios"].numpy()
            rec[f"mutual{i}"] = s["mutual"].numpy()
        rec["n"] = np.array(len(ds))
        tmp = out / f".{name}.tmp.npz"
        np.savez(tmp, **rec)
        os.replace(tmp, dst)
        print(f"{name}: {len(ds)} pairs -> {dst}", flush=True)


if __name__ == "__main__":
    main()
