"""Sweep the RANSAC-free refinement's options on cached network outputs (issue 28).

    python benchmarks/refine_cache.py            # once: the network on every development pair
    python benchmarks/refine_sweep.py [--split val|train] [--out /tmp/refine_sweep.json]

For each pair of the cache: the linear pose exactly as the api's core computes it (predicted
inliers = outlier probability < 0.5, E of the last block, cheirality test on the inliers in the
original coordinates, :func:`nacnet.eval.protocol.pose_from_prediction`), then
:func:`nacnet.refine.refine_poses` under each option (selection x loss x scale), and the ceiling
(uniform weights on the GT inliers: weighted eight-point, then the refinement on the GT inliers).
Reports mAP@5 / AUC@5 per scene and mean over scenes, and the refinement's time per pair.
The selection rule is chosen on the validation split only.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import time
from pathlib import Path

import numpy as np
import torch

from nacnet.io import atomic_write_text

VAL = ("strecha_castlep30", "middlebury_dino", "sceaux_castle", "bundler_kermit")
TRAIN = ("instantngp_fox", "lund_door", "strecha_herzjesusp25", "astrovision_vesta", "ethiopianhead")


def load(cache: Path, name: str) -> list[dict[str, np.ndarray]]:
    z = np.load(cache / f"{name}.npz")
    keys = ("x", "labels", "p", "w", "xd", "E", "Ep", "R", "t", "f")
    return [{k: z[f"{k}{i}"] for k in keys} for i in range(int(z["n"]))]


def linear_pose(pair: dict[str, np.ndarray]) -> tuple[torch.Tensor, torch.Tensor, bool, torch.Tensor]:
    from nacnet.eval.protocol import pose_from_prediction

    x = torch.from_numpy(pair["x"])[None]
    inl = torch.from_numpy(pair["p"] < 0.5)[None]
    E = torch.from_numpy(pair["E"])[None]
    out = pose_from_prediction(E, x, inl, 5)
    return out["R"][0], out["t"][0], bool(out["success"][0]), inl[0]


def err(R: torch.Tensor, t: torch.Tensor, pair: dict[str, np.ndarray]) -> float:
    from nacnet.geometry import pose_errors

    eR, et = pose_errors(R.double(), t.double(), torch.from_numpy(pair["R"]), torch.from_numpy(pair["t"]))
    return float(max(eR, et))


def maps(errors: list[float]) -> tuple[float, float]:
    from nacnet.eval.metrics import pose_auc, pose_map

    return 100 * pose_map(errors, (5,))["mAP@5"], 100 * pose_auc(errors, (5,))["AUC@5"]


def refine_one(pair, R, t, ok, sel, loss, scale):
    from nacnet.refine import refine_poses

    x = torch.from_numpy(pair["x"])[None]
    n = x.shape[1]
    out = refine_poses(
        x,
        R[None],
        t[None],
        sel[None],
        torch.tensor([ok]),
        torch.ones(1, n, dtype=torch.bool),
        torch.tensor([float(pair["f"])]),
        loss=loss,
        scale_px=scale,
    )
    return out["R"][0], out["t"][0], bool(out["refined"][0]), int(out["support"][0])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument(
        "--cache", default=str(Path(os.environ.get("NACNET_CACHE", "~/.cache/nacnet")).expanduser() / "refine-v5")
    )
    ap.add_argument("--split", default="val")
    ap.add_argument("--out", default="/tmp/refine_sweep.json")
    ap.add_argument(
        "--quick",
        action="store_true",
        help="only the default option (nacnet.refine's constants), the linear pose and the ceiling",
    )
    ap.add_argument(
        "--sels",
        default="top0.1,top0.2,top0.3,top0.4,top0.5,inliers,all",
        help="selections: topF (the fraction F of highest confidence), inliers, all",
    )
    ap.add_argument("--losses", default="CAUCHY,HUBER,TRUNCATED")
    ap.add_argument("--scales", default="0.5,1,2,4", help="loss scales, pixels")
    args = ap.parse_args()
    from nacnet.geometry import weighted_eight_point
    from nacnet.refine import REFINE_LOSS, REFINE_SCALE_PX, REFINE_TOP_FRACTION, select_trusted

    torch.set_num_threads(1)
    scenes = VAL if args.split == "val" else TRAIN
    data = {s: load(Path(args.cache), s) for s in scenes}
    sels = [("top", float(v[3:])) if v.startswith("top") else (v, 1.0) for v in args.sels.split(",")]
    losses = args.losses.split(",")
    scales = [float(v) for v in args.scales.split(",")]
    opts = list(itertools.product(sels, losses, scales))
    if args.quick:
        opts = [(("top", REFINE_TOP_FRACTION), REFINE_LOSS, REFINE_SCALE_PX)]
    res: dict[str, dict[str, list[float]]] = {}
    times: dict[str, float] = {}
    for s, pairs in data.items():
        for pair in pairs:
            R, t, ok, inl = linear_pose(pair)
            res.setdefault("linear", {}).setdefault(s, []).append(err(R, t, pair) if ok else 180.0)
            conf = torch.from_numpy(pair["w"])[None]
            n = conf.shape[1]
            m = torch.ones(1, n, dtype=torch.bool)
            for (sel_name, frac), loss, scale in opts:
                key = f"{sel_name}{'' if sel_name != 'top' else frac}/{loss}/{scale}"
                sel = select_trusted(conf, inl[None], m, sel_name, frac)[0]
                t0 = time.perf_counter()
                Rr, tr, refd, _ = refine_one(pair, R, t, ok, sel, loss, scale)
                times[key] = times.get(key, 0.0) + time.perf_counter() - t0
                res.setdefault(key, {}).setdefault(s, []).append(err(Rr, tr, pair) if ok else 180.0)
            # ceiling: uniform weights on the GT inliers
            lab = torch.from_numpy(pair["labels"])
            x = torch.from_numpy(pair["x"])
            if int(lab.sum()) >= 8:
                w = lab.double() / lab.sum()
                Eg = weighted_eight_point(x[None], w[None])
                from nacnet.eval.protocol import pose_from_prediction

                o = pose_from_prediction(Eg, x[None], lab[None], 5)
                okg = bool(o["success"][0])
                Rg, tg = o["R"][0], o["t"][0]
                eg = err(Rg, tg, pair) if okg else 180.0
                Rgr, tgr, _, _ = refine_one(pair, Rg, tg, okg, lab, REFINE_LOSS, REFINE_SCALE_PX)
                egr = err(Rgr, tgr, pair) if okg else 180.0
            else:
                eg = egr = 180.0
            res.setdefault("ceiling-linear", {}).setdefault(s, []).append(eg)
            res.setdefault("ceiling-refined", {}).setdefault(s, []).append(egr)
    npairs = sum(len(p) for p in data.values())
    rows = []
    for key, per in res.items():
        sc = {s: maps(e) for s, e in per.items()}
        mean5 = float(np.mean([v[0] for v in sc.values()]))
        auc5 = float(np.mean([v[1] for v in sc.values()]))
        allp = maps(sum(per.values(), []))
        rows.append(
            {
                "option": key,
                "mean_scene_mAP5": mean5,
                "mean_scene_AUC5": auc5,
                "pooled_mAP5": allp[0],
                "pooled_AUC5": allp[1],
                "per_scene_mAP5": {s: v[0] for s, v in sc.items()},
                "ms_per_pair": 1000 * times.get(key, float("nan")) / npairs,
            }
        )
    rows.sort(key=lambda r: -r["mean_scene_mAP5"])
    for r in rows:
        print(
            f"{r['option']:26s} mean-scene mAP@5 {r['mean_scene_mAP5']:5.1f} AUC@5 {r['mean_scene_AUC5']:5.1f} "
            f"pooled {r['pooled_mAP5']:5.1f} | "
            + " ".join(f"{v:5.1f}" for v in r["per_scene_mAP5"].values())
            + f" | {r['ms_per_pair']:.2f} ms"
        )
    atomic_write_text(args.out, json.dumps({"split": args.split, "pairs": npairs, "rows": rows, "errors": res}))


if __name__ == "__main__":
    main()
