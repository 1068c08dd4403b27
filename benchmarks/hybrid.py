"""Issue 24: the network's ranking feeding PoseLib (``mode="hybrid"``), on the validation scenes.

Two phases:

1. cache (once per weights file): for every pair of the validation scenes (``strecha_castlep30``,
   ``middlebury_dino``, ``sceaux_castle``, ``bundler_kermit``; SIFT-2000 nearest-neighbour
   matches from the benchmark's cache) the network's outputs on all matches, through the
   benchmark's ``nacnet`` protocol (:func:`nacnet.api.estimate_from_normalized`,
   ``checks=False``, ``max_matches=None``, 1 torch thread): scores, predicted inliers, the
   paper's linear RANSAC-free pose (``refine=False``, timed: forward + pose) and the API's
   default refined one (``refine=True``, :mod:`nacnet.refine`; its extra time). Written
   atomically to ``$CACHE/hybrid24/<weights>-<digest>-v2.npz`` (default ``~/.cache/nacnet``).
2. sweep on the cache (the same matches for every row): the two RANSAC-free poses, ``nacnet+ransac``
   (OpenCV RANSAC on the predicted inliers, 0.5 px, the benchmark's row), PoseLib and OpenCV
   (RANSAC, USAC LO-RANSAC) on ratio-test and on all matches, and the hybrid variants
   (:class:`nacnet.hybrid.HybridOptions`: top fraction, probability threshold, union with the
   ratio test, all matches, each with and without PROSAC ordering; OpenCV USAC as solver), each
   through the library function the API runs (:func:`nacnet.hybrid.estimate_from_scores`; where
   it finds no model, the API's fallback: the refined RANSAC-free pose).
   PoseLib seed 0. Reports mAP@5/10/20 and AUC@5 pooled over the pairs (each pair counts once)
   and mAP@5 per scene, median ms per pair of the network (forward + RANSAC-free pose) and of
   the robust solver separately, and PoseLib's median / mean RANSAC iterations.

    OMP_NUM_THREADS=1 nice -n 10 python benchmarks/hybrid.py --out /tmp/hyb/hybrid.json   # prints the table

Finished rows are kept as JSON files in ``<out>.rows/`` and reused by a rerun (a grid change
computes only the new rows). Numbers: ``benchmarks/RESULTS.md``, "Issue 24".
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

VAL_SETS = ("strecha_castlep30", "middlebury_dino", "sceaux_castle", "bundler_kermit")


def build_cache(data_root: Path, weights: str | None, cache_dir: Path | None) -> Path:
    import torch
    from tqdm import tqdm

    from nacnet.api import estimate_from_normalized
    from nacnet.data.cache import cache_root, file_digest
    from nacnet.data.image_pairs import ImagePairDataset
    from nacnet.pretrained import load_pretrained, resolve_weights

    path = resolve_weights(weights)
    digest = file_digest(path)[:16]
    out = cache_root(cache_dir) / "hybrid24" / f"{Path(path).stem}-{digest}-v2.npz"
    if out.exists():
        return out
    torch.set_num_threads(1)
    model = load_pretrained(path, "cpu")
    rows: dict[str, list[Any]] = {
        k: []
        for k in (
            "set",
            "name",
            "kpts0",
            "kpts1",
            "K0",
            "K1",
            "ratios",
            "mutual",
            "scores",
            "net_inliers",
            "R_net",
            "t_net",
            "net_success",
            "R_ref",
            "t_ref",
            "R_gt",
            "t_gt",
            "time_net_s",
            "time_refine_s",
        )
    }
    # warm-up (first-call allocations), untimed
    g = torch.Generator().manual_seed(0)
    estimate_from_normalized(
        torch.rand(1, 256, 4, generator=g) - 0.5,
        model,
        max_matches=None,
        checks=False,
        ratios=torch.rand(1, 256, generator=g),
        mutual=torch.rand(1, 256, generator=g) < 0.5,
    )
    for s in VAL_SETS:
        ds = ImagePairDataset(data_root / s, max_keypoints=2000)
        for i in tqdm(range(len(ds)), desc=f"network {s}", unit="pair"):
            smp = ds[i]
            x = torch.as_tensor(np.asarray(smp["x"], dtype=np.float32))[None]
            side = {
                "ratios": torch.as_tensor(np.asarray(smp["ratios"], np.float32))[None],
                "mutual": torch.as_tensor(np.asarray(smp["mutual"], bool))[None],
            }
            # the paper's output (refine=False): network + weighted eight-point + cheirality, timed
            t0 = time.perf_counter()
            o = estimate_from_normalized(x, model, max_matches=None, seed=0, checks=False, refine=False, **side)
            ok = bool(o["success"][0])
            dt = time.perf_counter() - t0
            # the API's default RANSAC-free pose (refine=True, nacnet.refine), timed as a whole
            f = torch.tensor(
                [0.25 * float(smp["K0"][0, 0] + smp["K0"][1, 1] + smp["K1"][0, 0] + smp["K1"][1, 1])],
                dtype=torch.float64,
            )
            t0 = time.perf_counter()
            o2 = estimate_from_normalized(x, model, max_matches=None, seed=0, checks=False, focal=f, **side)
            ok2 = bool(o2["success"][0])
            dt2 = time.perf_counter() - t0
            assert ok2 == ok and torch.equal(o2["scores"], o["scores"])  # the same network outputs
            for k, v in (
                ("set", s),
                ("name", smp["name"]),
                ("kpts0", smp["kpts0"]),
                ("kpts1", smp["kpts1"]),
                ("K0", smp["K0"]),
                ("K1", smp["K1"]),
                ("ratios", smp["ratios"]),
                ("mutual", smp["mutual"]),
                ("scores", o["scores"][0]),
                ("net_inliers", o["inliers"][0]),
                ("R_net", o["R"][0]),
                ("t_net", o["t"][0]),
                ("net_success", ok),
                ("R_ref", o2["R"][0]),
                ("t_ref", o2["t"][0]),
                ("R_gt", smp["R"]),
                ("t_gt", smp["t"]),
                ("time_net_s", dt),
                ("time_refine_s", dt2 - dt),
            ):
                rows[k].append(np.asarray(v.detach().cpu().numpy() if hasattr(v, "detach") else v))
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".tmp.npz")
    arrays = {}
    for k, vals in rows.items():
        for j, v in enumerate(vals):
            arrays[f"{k}/{j}"] = v
    arrays["count"] = np.array(len(rows["set"]))
    np.savez(tmp, **arrays)
    os.replace(tmp, out)
    return out


def load_cache(path: Path) -> list[dict[str, Any]]:
    z = np.load(path, allow_pickle=False)
    n = int(z["count"])
    keys = sorted({k.split("/")[0] for k in z.files if "/" in k})
    return [{k: z[f"{k}/{j}"] for k in keys} for j in range(n)]


def _errors(R: Any, t: Any, R_gt: np.ndarray, t_gt: np.ndarray, success: bool) -> tuple[float, float]:
    import torch

    from nacnet.geometry import pose_errors

    if not success or R is None:
        return 180.0, 90.0
    eR, et = pose_errors(
        torch.as_tensor(np.asarray(R, np.float64)),
        torch.as_tensor(np.asarray(t, np.float64)),
        torch.as_tensor(R_gt.astype(np.float64)),
        torch.as_tensor(t_gt.astype(np.float64).reshape(3)),
    )
    return float(eR), float(et)


def run_variant(name: str, pairs: list[dict[str, Any]], fn) -> dict[str, Any]:
    from nacnet.eval import report as rep

    recs = []
    for p in pairs:
        r = fn(p)
        eR, et = _errors(r["R"], r["t"], p["R_gt"], p["t_gt"], r["success"])
        recs.append(
            {
                "set": str(p["set"]),
                "err_R": eR,
                "err_t": et,
                "success": r["success"],
                "time_s": r.get("time_s", 0.0),
                "time_net_s": float(p["time_net_s"]) if r.get("net") else 0.0,
                "iters": r.get("iters"),
                "num_input": r.get("num_input"),
            }
        )
    summ = rep.summarize(recs)
    per_set = {s: rep.summarize([r for r in recs if r["set"] == s])["mAP@5"] for s in VAL_SETS}
    it = [r["iters"] for r in recs if r["iters"] is not None]
    return {
        "name": name,
        "summary": summ,
        "per_set_mAP@5": per_set,
        "ms_net": float(np.median([r["time_net_s"] for r in recs]) * 1e3),
        "ms_solver": float(np.median([r["time_s"] for r in recs]) * 1e3),
        "iters_median": float(np.median(it)) if it else None,
        "iters_mean": float(np.mean(it)) if it else None,
        "mean_input": float(np.mean([r["num_input"] for r in recs if r["num_input"] is not None] or [0])),
        "failures": summ["failures"],
    }


def variants(pairs: list[dict[str, Any]], quick: bool) -> list[tuple[str, Any]]:
    from nacnet.eval.baselines import estimate, ratio_filter
    from nacnet.hybrid import HybridOptions, estimate_from_scores

    def ransac_free(p):
        return {
            "R": p["R_net"],
            "t": p["t_net"],
            "success": bool(p["net_success"]),
            "time_s": 0.0,
            "net": True,
            "num_input": len(p["scores"]),
        }

    def refined(p):  # the API's default mode "nacnet": time_s = the refinement's share
        return {
            "R": p["R_ref"],
            "t": p["t_ref"],
            "success": bool(p["net_success"]),
            "time_s": float(p["time_refine_s"]),
            "net": True,
            "num_input": len(p["scores"]),
        }

    def classical(method, use_ratio, th):
        def f(p):
            keep = ratio_filter(p["ratios"]) if use_ratio else np.ones(len(p["ratios"]), bool)
            r = estimate(method, p["kpts0"][keep], p["kpts1"][keep], p["K0"], p["K1"], threshold_px=th, seed=0)
            return {
                "R": r["R"],
                "t": r["t"],
                "success": r["success"],
                "time_s": r["time_s"],
                "iters": r["info"].get("iterations") if method == "poselib" else None,
                "num_input": int(keep.sum()),
            }

        return f

    def nac_ransac(p):
        keep = p["net_inliers"].astype(bool)
        r = estimate("opencv-ransac", p["kpts0"][keep], p["kpts1"][keep], p["K0"], p["K1"], threshold_px=0.5, seed=0)
        return {
            "R": r["R"],
            "t": r["t"],
            "success": r["success"],
            "time_s": r["time_s"],
            "net": True,
            "num_input": int(keep.sum()),
        }

    def hybrid(opts):
        def f(p):
            r = estimate_from_scores(
                p["kpts0"], p["kpts1"], p["K0"], p["K1"], p["scores"], ratios=p["ratios"], options=opts, seed=0
            )
            if not r["success"]:  # the API's fallback: the default RANSAC-free pose (refined)
                return {
                    **refined(p),
                    "time_s": r["time_ransac_s"],
                    "iters": r["ransac_iterations"],
                    "num_input": r["num_selected"],
                }
            return {
                "R": r["R"],
                "t": r["t"],
                "success": True,
                "time_s": r["time_ransac_s"],
                "net": True,
                "iters": r["ransac_iterations"],
                "num_input": r["num_selected"],
            }

        return f

    out: list[tuple[str, Any]] = [
        ("nacnet (RANSAC-free, paper: linear pose)", ransac_free),
        ("nacnet+refine (RANSAC-free, API default)", refined),
        ("nacnet+ransac (OpenCV RANSAC 0.5 px on p>0.5)", nac_ransac),
    ]
    for method, th_r, th_a in (("poselib", 0.5, 0.5), ("opencv-ransac", 0.5, 0.5), ("opencv-lo-ransac", 0.5, 1.0)):
        out.append((f"{method}, ratio<0.8, {th_r:g} px", classical(method, True, th_r)))
        out.append((f"{method}, all, {th_a:g} px", classical(method, False, th_a)))
    grid: list[HybridOptions] = []
    for prosac in (False, True):
        for f in (0.5,) if quick else (0.3, 0.5, 0.7):
            grid.append(HybridOptions(selection="top", fraction=f, prosac=prosac))
        grid.append(HybridOptions(selection="prob", min_prob=0.5, prosac=prosac))
        grid.append(HybridOptions(selection="union", min_prob=0.5, prosac=prosac))
        grid.append(HybridOptions(selection="all", prosac=prosac))
    if not quick:
        grid.append(HybridOptions(selection="top", fraction=0.5, threshold_px=1.0))
        grid.append(HybridOptions(selection="top", fraction=0.5, prosac=False, threshold_px=1.0))
        grid.append(HybridOptions(selection="top", fraction=0.5, max_iters=10000))
        # added after the first pass (p>0.5 without PROSAC led): its neighbours
        grid.append(HybridOptions(selection="prob", min_prob=0.3, prosac=False))
        grid.append(HybridOptions(selection="prob", min_prob=0.7, prosac=False))
        grid.append(HybridOptions(selection="prob", min_prob=0.5, prosac=False, threshold_px=1.0))
        grid.append(HybridOptions(selection="prob", min_prob=0.5, prosac=False, max_iters=10000))
        grid.append(HybridOptions(selection="top", fraction=0.5, solver="opencv"))
    for o in grid:
        out.append((f"hybrid {o.label}, {o.threshold_px:g} px", hybrid(o)))
    return out


def markdown(rows: list[dict[str, Any]], n_pairs: int) -> str:
    head = (
        "| method | mAP@5 | mAP@10 | mAP@20 | AUC@5 | "
        + " | ".join(f"{s} mAP@5" for s in VAL_SETS)
        + " | failures | matches in | ms network | ms solver | PoseLib iters (median / mean) |"
    )
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in rows:
        s = r["summary"]
        it = "" if r["iters_median"] is None else f"{r['iters_median']:.0f} / {r['iters_mean']:.0f}"
        lines.append(
            f"| {r['name']} | {100 * s['mAP@5']:.1f} | {100 * s['mAP@10']:.1f} | {100 * s['mAP@20']:.1f} | "
            f"{100 * s['AUC@5']:.1f} | "
            + " | ".join(f"{100 * r['per_set_mAP@5'][k]:.1f}" for k in VAL_SETS)
            + f" | {r['failures']} | {r['mean_input']:.0f} | {r['ms_net']:.1f} | {r['ms_solver']:.1f} | {it} |"
        )
    return f"{n_pairs} validation pairs, pooled (each pair counts once)\n\n" + "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=str(Path(__file__).resolve().parent.parent / ".." / "shared" / "data"))
    ap.add_argument("--weights", default=None, help="weights name or path (default: the shipped default)")
    ap.add_argument("--cache-dir", default=None)
    ap.add_argument("--out", default=None, help="JSON of every row (written atomically)")
    ap.add_argument("--quick", action="store_true", help="a smaller grid")
    ap.add_argument(
        "--only", default=None, help="substrings separated by ';': run only the rows whose name contains one"
    )
    a = ap.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    cache = build_cache(Path(a.data), a.weights, Path(a.cache_dir) if a.cache_dir else None)
    pairs = load_cache(cache)
    print(f"cache: {cache} ({len(pairs)} pairs)", file=sys.stderr)
    from tqdm import tqdm

    rows = []
    todo = [(n, f) for n, f in variants(pairs, a.quick) if a.only is None or any(o in n for o in a.only.split(";"))]
    rows_dir = Path(a.out).with_suffix(".rows") if a.out else None  # one JSON per finished row: resumable
    for name, fn in tqdm(todo, desc="variants", unit="row"):
        f = rows_dir / (re.sub(r"[^A-Za-z0-9_.+-]+", "_", name) + ".json") if rows_dir else None
        if f is not None and f.exists():
            rows.append(json.loads(f.read_text()))
            continue
        rows.append(run_variant(name, pairs, fn))
        if f is not None:
            f.parent.mkdir(parents=True, exist_ok=True)
            f.with_suffix(".tmp").write_text(json.dumps(rows[-1]))
            os.replace(f.with_suffix(".tmp"), f)
    md = markdown(rows, len(pairs))
    print(md)
    if a.out:
        out = Path(a.out)
        tmp = out.with_suffix(".tmp")
        tmp.write_text(json.dumps({"cache": str(cache), "rows": rows, "markdown": md}, indent=1))
        os.replace(tmp, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
