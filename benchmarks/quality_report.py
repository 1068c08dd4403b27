"""The trusted ``success`` flag (issue 26) end to end through the public API, on validation pairs.

    OMP_NUM_THREADS=1 nice python benchmarks/quality_report.py [--sets a,b] [--out /tmp/quality_report.json]

For every pair of the validation scenes (default: the four scenes no model of the lineage was
trained on, :data:`refine_sweep.VAL`), :func:`nacnet.estimate_relative_pose` exactly as a user
calls it (pixel SIFT-2000 matches, all of them, ``ratios`` / ``mutual``, the degeneracy checks
on), once per RANSAC-free mode (``refine=True``, the default, and ``refine=False``, the paper's
linear pose) and once in the hybrid mode (``mode="hybrid"``, its ``success`` as the API returns
it), the RANSAC-free modes with ``min_quality=0`` so that the pose and its ``quality`` come back for every
pair that passes the checks; ``success`` at the shipped operating point is then
``success and quality >= QUALITY_MIN`` (the same rule the API applies with the default
``min_quality``). A pair without a pose counts as 180 deg. Reports per mode: among
``success=True`` the share with error > 20 deg and < 5 deg, the share of the < 5 deg poses kept,
among ``success=False`` the share that was < 5 deg, mAP@5 / AUC@5 of the full set and of the
trusted subset, and a reliability table (error against the quality score, 0.1 bins).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
from refine_sweep import VAL, maps  # a sibling script (its folder is on sys.path)
from tqdm import tqdm

from nacnet.io import atomic_write_text

BINS = (0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0)


def shares(err: np.ndarray, succ: np.ndarray) -> dict[str, float | int | None]:
    good, bad = err < 5, err > 20

    def frac(a: np.ndarray, sel: np.ndarray) -> float | None:
        return float(a[sel].mean()) if sel.any() else None

    return {
        "pairs": int(len(err)),
        "success": int(succ.sum()),
        "success_share_gt20": frac(bad, succ),
        "success_share_lt5": frac(good, succ),
        "lt5_kept": frac(succ, good),
        "fail_share_lt5": frac(good, ~succ),
        "mAP5": maps(err.tolist())[0],
        "AUC5": maps(err.tolist())[1],
        "trusted_mAP5": maps(err[succ].tolist())[0] if succ.any() else None,
        "trusted_AUC5": maps(err[succ].tolist())[1] if succ.any() else None,
    }


def reliability(err: np.ndarray, q: np.ndarray, has: np.ndarray) -> list[dict]:
    rows = []
    for i, (lo, hi) in enumerate(zip(BINS[:-1], BINS[1:])):
        sel = has & (q >= lo) & ((q < hi) if i < len(BINS) - 2 else (q <= hi))
        if sel.any():
            rows.append(
                {
                    "q": [lo, hi],
                    "n": int(sel.sum()),
                    "median_err": float(np.median(err[sel])),
                    "share_lt5": float((err[sel] < 5).mean()),
                    "share_gt20": float((err[sel] > 20).mean()),
                }
            )
    return rows


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default=str(Path(__file__).resolve().parents[1] / ".." / "shared" / "data"))
    ap.add_argument("--sets", default=",".join(VAL))
    ap.add_argument("--weights", default="nacnet-cpu-v5")
    ap.add_argument("--out", default="/tmp/quality_report.json")
    args = ap.parse_args()
    from nacnet.api import estimate_relative_pose
    from nacnet.data.image_pairs import ImagePairDataset
    from nacnet.geometry import pose_errors
    from nacnet.pretrained import load_pretrained
    from nacnet.quality import QUALITY_MIN

    torch.set_num_threads(1)
    model = load_pretrained(args.weights, "cpu").eval()
    recs: list[dict] = []
    t_mode = {"refine": 0.0, "linear": 0.0, "hybrid": 0.0}
    for name in args.sets.split(","):
        ds = ImagePairDataset(Path(args.data) / name)
        for i in tqdm(range(len(ds)), desc=name, file=sys.stdout, mininterval=10):
            s = ds[i]
            rec = {"scene": name, "i": i}
            for mode in ("refine", "linear", "hybrid"):
                # hybrid: the API's own success (PoseLib's pose; the quality gate applies to its
                # RANSAC-free fallback only), so the default min_quality
                extra = {"mode": "hybrid"} if mode == "hybrid" else {"refine": mode == "refine", "min_quality": 0}
                t0 = time.perf_counter()
                res = estimate_relative_pose(
                    s["kpts0"],
                    s["kpts1"],
                    s["K0"],
                    s["K1"],
                    model=model,
                    ratios=s["ratios"],
                    mutual=s["mutual"],
                    **extra,
                )
                t_mode[mode] += time.perf_counter() - t0
                if res["success"]:
                    eR, et = pose_errors(
                        torch.from_numpy(res["R"]), torch.from_numpy(res["t"]), s["R"].double(), s["t"].double()
                    )
                    e = float(max(eR, et))
                else:
                    e = 180.0
                rec[mode] = {
                    "has_pose": bool(res["success"]),
                    "err": e,
                    "quality": float(res["quality"]),
                    "support": int(res["support"]),
                    "refined": bool(res["refined"]),
                    "reason": res["reason"][:80],
                }
            recs.append(rec)
    out: dict = {
        "weights": args.weights,
        "sets": args.sets.split(","),
        "quality_min": QUALITY_MIN,
        "pairs": len(recs),
        "ms_per_pair": {k: 1000 * v / max(len(recs), 1) for k, v in t_mode.items()},
    }
    for mode in ("refine", "linear", "hybrid"):
        err = np.array([r[mode]["err"] for r in recs])
        q = np.array([r[mode]["quality"] for r in recs])
        has = np.array([r[mode]["has_pose"] for r in recs])
        # RANSAC-free: the shipped operating point; hybrid: the API's success as returned (its
        # quality is the RANSAC-free pose's score, see nacnet.hybrid)
        succ = has if mode == "hybrid" else has & (q >= QUALITY_MIN)
        out[mode] = {
            "all": shares(err, succ),
            "checks_only": shares(err, has),
            "per_scene": {
                s: shares(err[sel], succ[sel])
                for s in out["sets"]
                for sel in [np.array([r["scene"] == s for r in recs])]
            },
            "reliability": reliability(err, q, has),
        }
    out["pairs_detail"] = recs
    print(json.dumps({k: v for k, v in out.items() if k != "pairs_detail"}, indent=1))
    atomic_write_text(args.out, json.dumps(out))


if __name__ == "__main__":
    main()
