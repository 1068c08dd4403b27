"""Wide-baseline validation pairs of the scene registry (:mod:`nacnet.data.registry`), from the shared
sets with true GT.

:func:`absolute_poses` recovers per-image poses of a GT set from its pair list; :func:`wide_pairs`
selects the pairs whose GT rotation is in a window (30-60 deg by default) and whose GT the two
images' SIFT matches confirm (support and null test of :mod:`nacnet.data.pose_check`). Poses
``cam_from_world`` / ``T_0to1`` (X1 = R X0 + t), K in OpenCV pixels. Re-exported by
:mod:`nacnet.data.registry`.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from nacnet.data import pose_check
from nacnet.data.image_pairs import read_pairs_file
from nacnet.data.photo_report import _fmt
from nacnet.data.pose_check import pose_angles


def absolute_poses(pairs: list[Any]) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray], dict[str, float]]:
    """Per-image ``cam_from_world`` (4, 4) and K (3, 3) of a shared GT set, recovered from its
    pair list by chaining ``T_0to1`` over a spanning tree (breadth first from the first image of
    the first pair; world = that camera). The pairs of one set share one GT frame and unit, so
    ``T_j = T_0to1(i, j) T_i`` holds for every pair: the largest discrepancy of a pair not on the
    tree (rotation in degrees, translation relative to |t|) is returned as a check.

    Args:
        pairs: :class:`nacnet.data.image_pairs.PairInfo` of one set.
    Returns:
        ``(T by image name, K by image name, {"max_rot_deg", "max_trans_rel"})``; images not
        connected to the first one are left out.
    """
    if not pairs:
        raise ValueError("absolute_poses: no pairs")
    adj: dict[str, list[tuple[str, np.ndarray]]] = {}
    K: dict[str, np.ndarray] = {}
    for p in pairs:
        a, b = p.path0.name, p.path1.name
        adj.setdefault(a, []).append((b, p.T_0to1))
        adj.setdefault(b, []).append((a, np.linalg.inv(p.T_0to1)))
        K[a], K[b] = p.K0, p.K1
    start = pairs[0].path0.name
    T = {start: np.eye(4)}
    queue = [start]
    while queue:
        a = queue.pop(0)
        for b, Tab in adj[a]:
            if b not in T:
                T[b] = Tab @ T[a]
                queue.append(b)
    worst_r, worst_t = 0.0, 0.0
    for p in pairs:
        a, b = p.path0.name, p.path1.name
        if a in T and b in T:
            Trel = T[b] @ np.linalg.inv(T[a])
            worst_r = max(
                worst_r, pose_angles(Trel[:3, :3], np.array([1.0, 0, 0]), p.T_0to1[:3, :3], np.array([1.0, 0, 0]))[0]
            )
            worst_t = max(
                worst_t,
                float(np.linalg.norm(Trel[:3, 3] - p.T_0to1[:3, 3]) / max(np.linalg.norm(p.T_0to1[:3, 3]), 1e-12)),
            )
    return T, {n: K[n] for n in T}, {"max_rot_deg": worst_r, "max_trans_rel": worst_t}


def wide_pairs(
    shared_data: str | os.PathLike,
    sets: list[str],
    *,
    min_deg: float = 30.0,
    max_deg: float = 60.0,
    min_support: int = 30,
    seed: int = 0,
    cache_dir: str | os.PathLike | None = None,
    progress: bool = True,
) -> tuple[list[str], list[dict[str, Any]]]:
    """Wide-baseline pairs (GT rotation in ``(min_deg, max_deg]``) of shared sets with true GT.

    Candidates: every two images of a set whose chained GT poses (:func:`absolute_poses`) differ
    by a rotation in the window. Kept when the true GT explains the two images' SIFT ratio-test
    matches (the pose check's SIFT-4000, ratio 0.8): at least ``min_support`` matches within
    1 px (Sampson) of the GT epipolar geometry, and more than under every one of 40 perturbed
    poses (R off 3-10 deg, t off 5-20 deg; :func:`nacnet.data.pose_check.null_test` on the pair
    alone) with z >= 3. No pose is estimated: the selection is by the GT only, so it favours
    no estimator (it needs SIFT matches on the true epipolar lines, which every method's input
    needs too).

    Returns:
        ``(pairs.txt lines with paths images/<set>/<file>, meta records)``.
    """
    shared = Path(shared_data)
    lines, meta = [], []
    for s in sets:
        prs = read_pairs_file(shared / s / "pairs.txt")
        T, K, chk = absolute_poses(prs)
        if chk["max_rot_deg"] > 1e-4 or chk["max_trans_rel"] > 1e-4:
            raise ValueError(
                f"{s}: its pairs are not one consistent GT frame (chained poses off by "
                f"{chk['max_rot_deg']:.2g} deg / {chk['max_trans_rel']:.2g} relative)"
            )
        names = sorted(T)
        cands = []
        for a_i, a in enumerate(names):
            for b in names[a_i + 1 :]:
                Trel = T[b] @ np.linalg.inv(T[a])
                rot = pose_check.pose_angles(Trel[:3, :3], np.array([1.0, 0, 0]), np.eye(3), np.array([1.0, 0, 0]))[0]
                if min_deg < rot <= max_deg and np.linalg.norm(Trel[:3, 3]) > 0:
                    cands.append((a, b, Trel, rot))
        for a, b, Trel, rot in tqdm(cands, desc=f"wide pairs {s}", unit="pair", disable=not progress):
            k0, k1 = pose_check.ratio_matches(shared / s / "images" / a, shared / s / "images" / b, cache_dir=cache_dir)
            R, t = Trel[:3, :3], Trel[:3, 3]
            sup = pose_check.support(R, t, k0, k1, K[a], K[b])
            nt = pose_check.null_test([(R, t, k0, k1, K[a], K[b])], seed=seed)
            ok = sup >= min_support and nt["passed"]
            rec = {
                "set": s,
                "image0": f"images/{s}/{a}",
                "image1": f"images/{s}/{b}",
                "gt_rot_deg": round(rot, 3),
                "matches": int(len(k0)),
                "gt_support_1px": int(sup),
                "null_wrong_max": nt["wrong_max"],
                "null_z": nt["z"],
                "kept": bool(ok),
            }
            meta.append(rec)
            if ok:
                lines.append(f"images/{s}/{a} images/{s}/{b} 0 0 {_fmt(K[a])} {_fmt(K[b])} {_fmt(Trel)}")
    return lines, meta
