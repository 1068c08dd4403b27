#!/usr/bin/env python
"""Rendered pairs (issue 21): throughput per core, kept share, and the statistics that tell
rendered from real and coordinate-synthetic pairs.

    OMP_NUM_THREADS=1 nice -n 10 python benchmarks/rendered_pairs.py [--pairs 120] [--seed 0] \\
        [--root ../shared/data] [--cache-dir out/rendered-bench] [--real-per-set 16] [--json out/x.json]

1. **Throughput**: :meth:`nacnet.data.rendered.RenderedPairs.fill` of ``--pairs`` items (default
   config, photos of every set under ``--root`` except the validation scenes) into a fresh cache
   folder under ``--cache-dir``: everything a pair costs (photo read, scene, pose, z-buffer
   render, photometry, SIFT-2000 on both views, matching, OTM labels by OTM, reprojection
   labels, npz write), one torch thread and one OpenCV thread, so pairs/s is *per core*.
   Kept share = kept draws / all draws (a draw is kept with at least ``min_true_inliers``
   OTM inliers that are true matches; items whose draws all fail are returned unkept).
2. **Statistics**, side by side for the rendered pairs (the cache just filled), real pairs
   (:class:`nacnet.data.image_pairs.ImagePairDataset` of the GT scenes under ``--root``, at most
   ``--real-per-set`` random pairs per set; SIFT from the disk cache when there) and
   coordinate-synthetic pairs (:class:`nacnet.data.synthetic.SyntheticPairs`, default config,
   ``--pairs`` items): the Lowe ratio over all matches (quantiles, share below 0.8), of inliers
   and of outliers (medians), the mutual share, the inlier ratio per pair (quantiles; share of
   pairs within 5-90 %) and the spread of the inliers in view 0: the share of the 8 x 8 cells of
   the bounding box of all matches that hold an inlier (1 = everywhere), median over pairs.

Prints a Markdown table (and ``--json``) with the machine's load average before and after.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def spread(x0: np.ndarray, inl: np.ndarray, cells: int = 8) -> float:
    """Share of the ``cells x cells`` grid over the bounding box of all points ``x0 (N, 2)``
    holding at least one inlier (nan without inliers)."""
    if not inl.any():
        return float("nan")
    lo, hi = x0.min(0), x0.max(0)
    g = np.clip(((x0[inl] - lo) / np.maximum(hi - lo, 1e-12) * cells).astype(int), 0, cells - 1)
    return len({(a, b) for a, b in g}) / cells**2


def stats(samples) -> dict:
    ratios, r_in, r_out, mutual, inl_ratio, spr, nmatch = [], [], [], [], [], [], []
    for s in samples:
        lab = s["labels"].numpy().astype(bool)
        r = s["ratios"].numpy()
        ratios.append(r)
        r_in.append(r[lab])
        r_out.append(r[~lab])
        mutual.append(s["mutual"].numpy().astype(bool))
        inl_ratio.append(lab.mean() if len(lab) else 0.0)
        spr.append(spread(s["x"].numpy()[:, :2], lab))
        nmatch.append(len(lab))
    ra, ri, ro = np.concatenate(ratios), np.concatenate(r_in), np.concatenate(r_out)
    ir = np.asarray(inl_ratio)
    q = [10, 25, 50, 75, 90]
    return {
        "pairs": len(samples),
        "matches_median": float(np.median(nmatch)),
        "ratio_quantiles": dict(zip(map(str, q), np.percentile(ra, q).round(3).tolist())),
        "ratio_below_0.8": float((ra < 0.8).mean()),
        "ratio_median_inliers": float(np.median(ri)) if len(ri) else float("nan"),
        "ratio_median_outliers": float(np.median(ro)) if len(ro) else float("nan"),
        "mutual_share": float(np.concatenate(mutual).mean()),
        "mutual_share_inliers": float(
            np.concatenate([m[s["labels"].numpy().astype(bool)] for m, s in zip(mutual, samples)]).mean()
        ),
        "inlier_ratio_quantiles": dict(zip(map(str, q), np.percentile(ir, q).round(3).tolist())),
        "inlier_ratio_in_5_90": float(((ir >= 0.05) & (ir <= 0.9)).mean()),
        "spread_median": float(np.nanmedian(spr)),
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--pairs", type=int, default=120)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--root", default=os.environ.get("NACNET_SHARED_DATA", str(REPO.parent / "shared" / "data")))
    p.add_argument("--cache-dir", default=str(REPO / "out" / "rendered-bench"))
    p.add_argument("--real-per-set", type=int, default=16)
    p.add_argument("--keep-cache", action="store_true", help="reuse an existing cache (no throughput timing)")
    p.add_argument("--json", default=None)
    a = p.parse_args()

    import cv2
    import torch

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    from nacnet.data import rendered as rd
    from nacnet.data.image_pairs import ImagePairDataset, list_sets
    from nacnet.data.synthetic import SyntheticConfig, SyntheticPairs

    load0 = os.getloadavg()
    ds = rd.build_rendered_source(
        {
            "root": a.root,
            "sets": [],
            "exclude": None,
            "config": {},
            "num_pairs": a.pairs,
            "seed": a.seed,
            "cache_dir": a.cache_dir,
        },
        a.root,
    )
    out: dict = {
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "machine": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
        "photos": len(ds.photos),
        "pairs": a.pairs,
        "seed": a.seed,
        "command": " ".join(sys.argv),
    }
    if ds.folder.exists() and not a.keep_cache:
        shutil.rmtree(ds.folder)
    t0 = time.perf_counter()
    n = ds.fill(progress=True)
    wall = time.perf_counter() - t0
    rendered = [ds[i] for i in range(a.pairs)]
    tries = np.array([s["tries"] for s in rendered])
    kept = np.array([s["kept"] for s in rendered])
    rot = np.array([s["rotation_deg"] for s in rendered])
    base = np.array([s["baseline_over_depth"] for s in rendered])
    if n:
        out["throughput"] = {
            "rendered": n,
            "wall_s": round(wall, 1),
            "pairs_per_s_per_core": round(n / wall, 3),
            "draws_per_s_per_core": round(float(tries.sum()) / wall, 3),
        }
    out["kept"] = {
        "items_kept": float(kept.mean()),
        "kept_share_of_draws": float(kept.sum() / tries.sum()),
        "draws_per_item_mean": float(tries.mean()),
        "rotation_deg_quantiles": np.percentile(rot, [10, 50, 90]).round(1).tolist(),
        "rotation_over_30_share": float((rot > 30).mean()),
        "baseline_over_depth_quantiles": np.percentile(base, [10, 50, 90]).round(3).tolist(),
        "true_inliers_median": float(np.median([s["true_inliers"] for s in rendered])),
        "spec_inliers_true_match_share": float(
            sum(int((s["labels"] & s["true_match"]).sum()) for s in rendered)
            / max(1, sum(int(s["labels"].sum()) for s in rendered))
        ),
    }

    rng = np.random.default_rng(a.seed)
    real = []
    for folder in list_sets(Path(a.root)):
        part = ImagePairDataset(folder)
        idx = rng.choice(len(part), size=min(a.real_per_set, len(part)), replace=False)
        real += [part[int(i)] for i in sorted(idx)]
    syn = SyntheticPairs(SyntheticConfig(), num_pairs=a.pairs, seed=a.seed + 1000)
    out["stats"] = {
        "rendered": stats(rendered),
        "real": stats(real),
        "synthetic": stats([syn[i] for i in range(a.pairs)]),
    }
    out["loadavg_before"], out["loadavg_after"] = load0, os.getloadavg()

    print(json.dumps(out, indent=1))
    st = out["stats"]
    rows = [
        ("pairs", "pairs", "{:.0f}"),
        ("matches per pair (median)", "matches_median", "{:.0f}"),
        ("Lowe ratio q10 / q50 / q90", None, None),
        ("share of ratio < 0.8", "ratio_below_0.8", "{:.1%}"),
        ("ratio median, inliers / outliers", None, None),
        ("mutual share (all / inliers)", None, None),
        ("inlier ratio q10 / q50 / q90", None, None),
        ("pairs with 5-90 % inliers", "inlier_ratio_in_5_90", "{:.0%}"),
        ("inlier spread (8x8 cells with an inlier, median)", "spread_median", "{:.2f}"),
    ]
    print("\n| statistic | rendered | real | coordinate synthetic |\n|---|---|---|---|")
    for label, key, fmt in rows:
        cells = []
        for kind in ("rendered", "real", "synthetic"):
            s = st[kind]
            if key:
                cells.append(fmt.format(s[key]))
            elif label.startswith("Lowe"):
                cells.append(" / ".join(f"{s['ratio_quantiles'][q]:.2f}" for q in ("10", "50", "90")))
            elif label.startswith("ratio median"):
                cells.append(f"{s['ratio_median_inliers']:.2f} / {s['ratio_median_outliers']:.2f}")
            elif label.startswith("mutual"):
                cells.append(f"{s['mutual_share']:.1%} / {s['mutual_share_inliers']:.1%}")
            else:
                cells.append(" / ".join(f"{s['inlier_ratio_quantiles'][q]:.1%}" for q in ("10", "50", "90")))
        print(f"| {label} | " + " | ".join(cells) + " |")
    if a.json:
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
