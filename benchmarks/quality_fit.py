"""Fit the pose quality score (issue 26) on the TRAINING scenes, report it on the validation ones.

    python benchmarks/refine_cache.py                 # once: the network on every development pair
    python benchmarks/quality_fit.py [--out /tmp/quality_fit.json]

For each cached pair, the pipeline of the api's core without its degeneracy checks (the
lineage's protocol: :func:`nacnet.eval.protocol.pose_from_prediction`), then the default
refinement (:func:`nacnet.refine.refine_poses` on :func:`nacnet.refine.select_trusted`) and
:func:`nacnet.quality.quality_features` of the returned pose. A logistic regression (Newton /
IRLS, standardized features) separates poses within 5 deg (y = 1) from poses more
than 20 deg off (y = 0; pairs in between are left out of the fit) on the training scenes; the
fit is class-balanced (the training scenes have few wrong poses: the network was trained on
them) with a fixed ridge :data:`L2`; the threshold QUALITY_MIN is the largest grid value (0.05
steps) that keeps at least :data:`KEEP_GOOD` of the training poses within 5 deg. The
validation scenes are only scored, never fitted on. Prints the constants for
nacnet/quality.py and the validation report (shares, reliability table). ``--rows FILE``
reuses the features of an earlier ``--out`` file.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

import numpy as np
import torch
from refine_sweep import TRAIN, VAL, err, linear_pose, load  # a sibling script (its folder is on sys.path)

from nacnet.io import atomic_write_text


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
    feats = quality_features(
        x,
        m,
        m,
        inl[None].sum(1),
        n_ch,
        1.0 - torch.from_numpy(pair["p"]).double()[None],
        conf,
        essential_from_pose(Rr, tr),
        torch.from_numpy(pair["E"])[None],
        torch.from_numpy(pair["Ep"])[None],
        R[None],
        t[None],
        Rr,
        tr,
        f,
    )
    return {k: float(v[0]) for k, v in feats.items()}, err(Rr[0], tr[0], pair), err(R, t, pair), True


def collect(cache: Path, scenes) -> list[dict]:
    rows = []
    for s in scenes:
        for i, pair in enumerate(load(cache, s)):
            feats, e, el, has = pair_features(pair)
            rows.append({"scene": s, "i": i, "feats": feats, "err": e, "err_linear": el, "has_pose": has})
    return rows


def fit_logistic(
    X: np.ndarray, y: np.ndarray, l2: float = 1e-3, iters: int = 100, sample_weight: np.ndarray | None = None
) -> np.ndarray:
    """Newton / IRLS for (weighted) logistic regression with an intercept column already in X."""
    w = np.zeros(X.shape[1])
    sw = np.ones(len(y)) if sample_weight is None else sample_weight
    for _ in range(iters):
        p = 1 / (1 + np.exp(-np.clip(X @ w, -60, 60)))
        g = X.T @ (sw * (p - y)) + l2 * np.r_[0, w[1:]]
        H = X.T @ (X * (sw * p * (1 - p))[:, None]) + l2 * np.diag(np.r_[0, np.ones(len(w) - 1)])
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
        "pairs": len(rows),
        "with_pose": int(has.sum()),
        "success": int(succ.sum()),
        "success_share_gt20": float(bad[succ].mean()) if succ.any() else None,
        "success_share_lt5": float(good[succ].mean()) if succ.any() else None,
        "fail_share_lt5": float(good[~succ].mean()) if (~succ).any() else None,
        "lt5_kept": float(succ[good].mean()) if good.any() else None,
        "nosplit_gt20": float(bad[has].mean()) if has.any() else None,
    }


L2 = 1.0  # ridge of the standardized, class-balanced fit (fixed beforehand, not tuned)
KEEP_GOOD = 0.95  # the operating point: keep at least this share of the training poses within 5 deg


def fit(rows: list[dict], l2: float) -> tuple[np.ndarray, float]:
    """Logistic regression (< 5 deg against > 20 deg) on ``rows``; weights on the raw features."""
    from nacnet.quality import FEATURES

    X = np.array([[r["feats"][k] for k in FEATURES] for r in rows])
    e = np.array([r["err"] for r in rows])
    h = np.array([r["has_pose"] for r in rows])
    use = h & ((e < 5) | (e > 20))
    mu, sd = X[use].mean(0), X[use].std(0) + 1e-12
    Z = np.c_[np.ones(use.sum()), (X[use] - mu) / sd]
    y = (e[use] < 5).astype(float)
    # class-balanced: both classes weigh half (the training scenes have few wrong poses)
    sw = np.where(y > 0, 0.5 / max(y.sum(), 1.0), 0.5 / max((1 - y).sum(), 1.0)) * len(y)
    w = fit_logistic(Z, y, l2=l2, sample_weight=sw)
    return w[1:] / sd, float(w[0] - (w[1:] * mu / sd).sum())


def score(rows: list[dict], W: np.ndarray, b: float) -> np.ndarray:
    from nacnet.quality import FEATURES

    X = np.array([[r["feats"][k] for k in FEATURES] for r in rows])
    h = np.array([r["has_pose"] for r in rows])
    return np.where(h, 1 / (1 + np.exp(-np.clip(X @ W + b, -60, 60))), 0.0)


def log_loss(rows: list[dict], q: np.ndarray) -> float:
    e = np.array([r["err"] for r in rows])
    use = (e < 5) | (e > 20)
    y = (e[use] < 5).astype(float)
    p = np.clip(q[use], 1e-6, 1 - 1e-6)
    return float(-np.mean(y * np.log(p) + (1 - y) * np.log(1 - p)))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument(
        "--cache", default=str(Path(os.environ.get("NACNET_CACHE", "~/.cache/nacnet")).expanduser() / "refine-v5")
    )
    ap.add_argument("--out", default="/tmp/quality_fit.json")
    ap.add_argument("--rows", default=None, help="features json of an earlier run (skips the refinement)")
    args = ap.parse_args()
    from nacnet.quality import FEATURES

    torch.set_num_threads(1)
    if args.rows:
        with open(args.rows) as fh:
            cached = json.load(fh)
        tr, va = cached["train_rows"], cached["val_rows"]
    else:
        tr = collect(Path(args.cache), TRAIN)
        va = collect(Path(args.cache), VAL)
    W, b = fit(tr, L2)
    qtr, qva = score(tr, W, b), score(va, W, b)
    # the operating point (training scenes only): the largest threshold of the 0.05 grid that
    # keeps at least KEEP_GOOD of the training poses within 5 deg (the training scenes have too
    # few wrong poses, 46 of 889, for a precision target to bind there)
    etr = np.array([r["err"] for r in tr])
    grid = np.round(np.arange(0.05, 1.0, 0.05), 2)
    thr = float(max([c for c in grid if (qtr[etr < 5] >= c).mean() >= KEEP_GOOD], default=0.05))
    out = {
        "features": list(FEATURES),
        "weights": W.tolist(),
        "bias": float(b),
        "threshold": thr,
        "l2": L2,
        "keep_good": KEEP_GOOD,
        "train_log_loss": log_loss(tr, qtr),
        "train": report(tr, qtr, thr),
        "val": report(va, qva, thr),
        "val_log_loss": log_loss(va, qva),
        "train_per_scene": {
            s: report([r for r in tr if r["scene"] == s], qtr[[r["scene"] == s for r in tr]], thr) for s in TRAIN
        },
        "val_per_scene": {
            s: report([r for r in va if r["scene"] == s], qva[[r["scene"] == s for r in va]], thr) for s in VAL
        },
    }
    # reliability: validation pairs binned by quality
    bins = [0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0001]
    e = np.array([r["err"] for r in va])
    rel = []
    for lo, hi in zip(bins[:-1], bins[1:]):
        sel = (qva >= lo) & (qva < hi)
        if sel.any():
            rel.append(
                {
                    "q": [lo, min(hi, 1.0)],
                    "n": int(sel.sum()),
                    "median_err": float(np.median(e[sel])),
                    "share_lt5": float((e[sel] < 5).mean()),
                    "share_gt20": float((e[sel] > 20).mean()),
                }
            )
    out["val_reliability"] = rel
    out["val_pairs"] = [
        {"scene": r["scene"], "i": r["i"], "err": r["err"], "err_linear": r["err_linear"], "quality": float(q)}
        for r, q in zip(va, qva)
    ]
    out["train_rows"], out["val_rows"] = tr, va
    print(json.dumps({k: v for k, v in out.items() if k not in ("val_pairs", "train_rows", "val_rows")}, indent=1))
    print(f"nacnet/quality.py: WEIGHTS = ({', '.join(f'{v:.6g}' for v in W)})  BIAS = {b:.6g}  QUALITY_MIN = {thr:g}")
    atomic_write_text(args.out, json.dumps(out))


if __name__ == "__main__":
    main()
