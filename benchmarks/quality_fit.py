"""Fit the pose quality score (issue 26) on the TRAINING scenes, report it on the validation ones.

    python benchmarks/refine_cache.py                 # once: the network on every development pair
    python benchmarks/quality_fit.py [--out /tmp/quality_fit.json]

For each cached pair, the pipeline of the api's core without its degeneracy checks (the
lineage's protocol: :func:`nacnet.eval.protocol.pose_from_prediction`), then the default
refinement (:func:`nacnet.refine.refine_poses` on :func:`nacnet.refine.select_trusted`) and
:func:`nacnet.quality.quality_features` of the returned pose. A logistic regression (Newton /
IRLS, L2 1e-3, standardized features) separates poses within 5 deg (y = 1) from poses more
than 20 deg off (y = 0; pairs in between are left out of the fit) on the training scenes; the
threshold QUALITY_MIN is the smallest grid value (0.05 steps) at which at most 5 % of the
training poses above it are more than 20 deg off. Prints the constants for nacnet/quality.py
and the validation report (shares, reliability table).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from refine_sweep import TRAIN, VAL, err, linear_pose, load  # noqa: E402


def pair_features(pair: dict[str, np.ndarray]) -> tuple[dict[str, float], float, float, bool]:
    """(features, error of the returned pose, error of the linear pose, has a pose)."""
    from nacnet.geometry import essential_from_pose
    from nacnet.quality import FEATURES, quality_features
    from nacnet.refine import refine_poses, select_trusted

    R, t, ok, inl = linear_pose(pair)
    x = torch.from_numpy(pair["x"])[None]
    n = x.shape[1]
    m = torch.ones(1, n, dtype=torch.bool)
    conf = torch.from_numpy(pair["w"]).double()[None]
    f = torch.tensor([float(pair["f"])], dtype=torch.float64)
    if not ok:
        return {k: 0.0 for k in FEATURES}, 180.0, 180.0, False
    sel = select_trusted(conf, inl[None], m)
    ref = refine_poses(x, R[None], t[None], sel, torch.tensor([True]), m, f)
    Rr, tr = ref["R"], ref["t"]
    from nacnet.eval.protocol import pose_from_prediction
    n_ch = pose_from_prediction(torch.from_numpy(pair["E"])[None], x, inl[None], 5)["num_cheirality"]
    feats = quality_features(x, m, m, inl[None].sum(1), n_ch, 1.0 - torch.from_numpy(pair["p"]).double()[None], conf,
                             essential_from_pose(Rr, tr), torch.from_numpy(pair["E"])[None],
                             torch.from_numpy(pair["Ep"])[None], R[None], t[None], Rr, tr, f)
    return {k: float(v[0]) for k, v in feats.items()}, err(Rr[0], tr[0], pair), err(R, t, pair), True


def collect(cache: Path, scenes) -> list[dict]:
    rows = []
    for s in scenes:
        for i, pair in enumerate(load(cache, s)):
            feats, e, el, has = pair_features(pair)
            rows.append({"scene": s, "i": i, "feats": feats, "err": e, "err_linear": el, "has_pose": has})
    return rows


def fit_logistic(X: np.ndarray, y: np.ndarray, l2: float = 1e-3, iters: int = 50) -> np.ndarray:
    """Newton / IRLS for logistic regression with an intercept column already in X."""
    w = np.zeros(X.shape[1])
    for _ in range(iters):
        p = 1 / (1 + np.exp(-X @ w))
        g = X.T @ (p - y) + l2 * np.r_[0, w[1:]]
        H = X.T @ (X * (p * (1 - p))[:, None]) + l2 * np.diag(np.r_[0, np.ones(len(w) - 1)])
        step = np.linalg.solve(H, g)
        w -= step
        if np.abs(step).max() < 1e-10:
            break
    return w


def report(rows: list[dict], q: np.ndarray, thr: float) -> dict:
    e = np.array([r["err"] for r in rows])
    has = np.array([r["has_pose"] for r in rows])
    succ = has & (q >= thr)
    good, bad = e < 5, e > 20
    return {
        "pairs": len(rows), "with_pose": int(has.sum()), "success": int(succ.sum()),
        "success_share_gt20": float(bad[succ].mean()) if succ.any() else None,
        "success_share_lt5": float(good[succ].mean()) if succ.any() else None,
        "fail_share_lt5": float(good[~succ].mean()) if (~succ).any() else None,
        "lt5_kept": float(succ[good].mean()) if good.any() else None,
        "nosplit_gt20": float(bad[has].mean()) if has.any() else None,
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--cache", default=str(Path(os.environ.get("NACNET_CACHE", "~/.cache/nacnet")).expanduser()
                                           / "refine-v5"))
    ap.add_argument("--out", default="/tmp/quality_fit.json")
    args = ap.parse_args()
    from nacnet.quality import FEATURES

    torch.set_num_threads(1)
    tr = collect(Path(args.cache), TRAIN)
    va = collect(Path(args.cache), VAL)
    Xtr = np.array([[r["feats"][k] for k in FEATURES] for r in tr])
    etr = np.array([r["err"] for r in tr])
    htr = np.array([r["has_pose"] for r in tr])
    use = htr & ((etr < 5) | (etr > 20))
    mu, sd = Xtr[use].mean(0), Xtr[use].std(0) + 1e-12
    Z = np.c_[np.ones(use.sum()), (Xtr[use] - mu) / sd]
    w = fit_logistic(Z, (etr[use] < 5).astype(float))
    W = w[1:] / sd
    b = w[0] - (w[1:] * mu / sd).sum()

    def score(rows):
        X = np.array([[r["feats"][k] for k in FEATURES] for r in rows])
        h = np.array([r["has_pose"] for r in rows])
        return np.where(h, 1 / (1 + np.exp(-(X @ W + b))), 0.0)

    qtr, qva = score(tr), score(va)
    thr = None
    for c in np.round(np.arange(0.05, 1.0, 0.05), 2):
        rep_c = report(tr, qtr, c)
        if rep_c["success_share_gt20"] is not None and rep_c["success_share_gt20"] <= 0.05:
            thr = float(c)
            break
    thr = 0.5 if thr is None else thr
    out = {"features": list(FEATURES), "weights": W.tolist(), "bias": float(b), "threshold": thr,
           "train": report(tr, qtr, thr), "val": report(va, qva, thr),
           "train_per_scene": {s: report([r for r in tr if r["scene"] == s],
                                         qtr[[r["scene"] == s for r in tr]], thr) for s in TRAIN},
           "val_per_scene": {s: report([r for r in va if r["scene"] == s],
                                       qva[[r["scene"] == s for r in va]], thr) for s in VAL}}
    # reliability: validation pairs binned by quality
    bins = [0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0001]
    e = np.array([r["err"] for r in va])
    rel = []
    for lo, hi in zip(bins[:-1], bins[1:]):
        sel = (qva >= lo) & (qva < hi)
        if sel.any():
            rel.append({"q": [lo, min(hi, 1.0)], "n": int(sel.sum()), "median_err": float(np.median(e[sel])),
                        "share_lt5": float((e[sel] < 5).mean()), "share_gt20": float((e[sel] > 20).mean())})
    out["val_reliability"] = rel
    out["val_pairs"] = [{"scene": r["scene"], "i": r["i"], "err": r["err"], "err_linear": r["err_linear"],
                         "quality": float(q)} for r, q in zip(va, qva)]
    print(json.dumps({k: v for k, v in out.items() if k != "val_pairs"}, indent=1))
    tmp = args.out + ".tmp"
    with open(tmp, "w") as fh:
        json.dump(out, fh)
    os.replace(tmp, args.out)


if __name__ == "__main__":
    main()
