"""Photo sets, steps 4-5 (:mod:`nacnet.data.photos`): candidate pairs of a reconstruction and their
pseudo-GT check.

:func:`select_candidates` keeps the registered image pairs within the rotation, baseline and
covisibility limits of a :class:`PairSelection`; :func:`check_pairs` checks each candidate's
pose against the two stored images alone (:mod:`nacnet.data.pose_check`: SIFT ratio-test
matches, PoseLib LO-RANSAC, :class:`~nacnet.data.pose_check.CheckRule`). Poses ``T_0to1``
(X1 = R X0 + t, world-to-camera ``R, t`` per view), K in OpenCV pixels. All names are
re-exported by :mod:`nacnet.data.photos`.
"""

from __future__ import annotations

import os
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from nacnet.data import pose_check
from nacnet.data.colmap import pinhole_K, posed_views
from nacnet.data.pose_check import CheckRule, pose_angles


@dataclass(frozen=True)
class PairSelection:
    """Which registered image pairs become candidates (defaults of ``../shared/data``).

    ``max_rotation_deg``: largest relative rotation; ``min_baseline``: smallest distance between
    the camera centres over the scene depth (mean of the two views' median point depths);
    ``min_covisibility``: smallest share, min over both directions, of one view's 3D points that
    project inside the other image (in front of it); ``max_pairs_per_image``: at most this many
    pairs per image, most co-visible first (None: no limit).
    """

    max_rotation_deg: float = 30.0
    min_baseline: float = 0.01
    min_covisibility: float = 0.3
    max_pairs_per_image: int | None = None

    def __post_init__(self) -> None:
        if not 0 < self.max_rotation_deg <= 180:
            raise ValueError(f"max_rotation_deg: expected an angle in (0, 180], got {self.max_rotation_deg!r}")
        if not self.min_baseline >= 0:
            raise ValueError(f"min_baseline: expected a non-negative ratio, got {self.min_baseline!r}")
        if not 0 <= self.min_covisibility <= 1:
            raise ValueError(f"min_covisibility: expected a share in [0, 1], got {self.min_covisibility!r}")
        if self.max_pairs_per_image is not None and (
            isinstance(self.max_pairs_per_image, bool)
            or int(self.max_pairs_per_image) != self.max_pairs_per_image
            or self.max_pairs_per_image < 1
        ):
            raise ValueError(
                f"max_pairs_per_image: expected a positive integer or None, got {self.max_pairs_per_image!r}"
            )


@dataclass
class _View:
    name: str
    K: np.ndarray  # (3, 3) OpenCV convention
    size: tuple[int, int]  # (w, h)
    R: np.ndarray
    t: np.ndarray
    points: np.ndarray  # (P, 3) world points observed by this view
    point_ids: set[int]

    @property
    def centre(self) -> np.ndarray:
        return -self.R.T @ self.t


def _views(rec: Any) -> dict[int, _View]:
    out = {}
    for image_id, v in posed_views(rec).items():
        image = rec.images[image_id]
        ids = [int(p.point3D_id) for p in image.points2D if p.has_point3D()]
        pts = np.array([rec.points3D[i].xyz for i in ids], np.float64).reshape(-1, 3)
        out[image_id] = _View(
            name=v.name,
            K=pinhole_K(v.camera),
            size=(int(v.camera.width), int(v.camera.height)),
            R=v.R,
            t=v.t,
            points=pts,
            point_ids=set(ids),
        )
    return out


def _share_inside(src: _View, dst: _View) -> float:
    """Share of ``src``'s 3D points in front of ``dst`` and projecting inside its image."""
    if len(src.points) == 0:
        return 0.0
    X = src.points @ dst.R.T + dst.t
    front = X[:, 2] > 1e-9
    uv = (X[front, :2] / X[front, 2:]) @ dst.K[:2, :2].T + dst.K[:2, 2]
    w, h = dst.size
    inside = (uv[:, 0] >= -0.5) & (uv[:, 0] <= w - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] <= h - 0.5)
    return float(inside.sum()) / len(src.points)


def _median_depth(v: _View) -> float:
    if len(v.points) == 0:
        return float("nan")
    return float(np.median((v.points @ v.R.T + v.t)[:, 2]))


def select_candidates(views: dict[int, _View], sel: PairSelection) -> tuple[list[dict[str, Any]], dict[str, int]]:
    """Candidate pairs (dicts with ``i, j, rot_deg, baseline_over_depth, covisibility,
    shared_points``) and the selection log (``candidates`` = all pairs, then the number dropped
    by each criterion, in order rotation, baseline, covisibility)."""
    ids = sorted(views, key=lambda i: views[i].name)
    log = {"candidates": 0, "rot": 0, "baseline": 0, "covis": 0}
    out = []
    depth = {i: _median_depth(views[i]) for i in ids}
    for a, i in enumerate(ids):
        for j in ids[a + 1 :]:
            v0, v1 = views[i], views[j]
            log["candidates"] += 1
            R = v1.R @ v0.R.T
            rot = pose_angles(R, np.array([1.0, 0, 0]), np.eye(3), np.array([1.0, 0, 0]))[0]
            if rot > sel.max_rotation_deg:
                log["rot"] += 1
                continue
            d = np.nanmean([depth[i], depth[j]])
            base = float(np.linalg.norm(v0.centre - v1.centre) / d) if np.isfinite(d) and d > 0 else 0.0
            if base < sel.min_baseline or base == 0.0:
                log["baseline"] += 1
                continue
            cov = min(_share_inside(v0, v1), _share_inside(v1, v0))
            if cov < sel.min_covisibility:
                log["covis"] += 1
                continue
            out.append(
                {
                    "i": i,
                    "j": j,
                    "rot_deg": rot,
                    "baseline_over_depth": base,
                    "covisibility": cov,
                    "shared_points": len(v0.point_ids & v1.point_ids),
                }
            )
    if sel.max_pairs_per_image is not None:
        used: dict[int, int] = defaultdict(int)
        keep = []
        for c in sorted(out, key=lambda c: (-c["covisibility"], views[c["i"]].name, views[c["j"]].name)):
            if used[c["i"]] < sel.max_pairs_per_image and used[c["j"]] < sel.max_pairs_per_image:
                used[c["i"]] += 1
                used[c["j"]] += 1
                keep.append(c)
        log["per_image_limit"] = len(out) - len(keep)
        out = sorted(keep, key=lambda c: (views[c["i"]].name, views[c["j"]].name))
    return out, log


def check_pairs(
    views: dict[int, _View],
    cands: list[dict[str, Any]],
    rule: CheckRule,
    img_dir: Path,
    *,
    cache_dir: str | os.PathLike | None = None,
    seed: int = 0,
    progress: bool = True,
    dropped_counts: dict[str, int] | None = None,
) -> tuple[list[dict[str, Any]], list[tuple[dict[str, Any], str]], list[tuple[np.ndarray, ...]]]:
    """The pseudo-GT check of every candidate (images under ``img_dir``).

    Returns ``(kept, dropped, checked)``: the kept candidates with ``R, t`` (``T_0to1``) and the
    :func:`nacnet.data.pose_check.compare` numbers under ``check``; the dropped ones with their
    reason; and ``(R, t, kpts0, kpts1, K0, K1)`` of the kept pairs for the null test.
    ``dropped_counts`` (updated in place) counts the drops per :func:`_reason_class`.
    """
    dropped_counts = {} if dropped_counts is None else dropped_counts
    kept, dropped, checked = [], [], []
    for c in tqdm(cands, desc="checking pairs", unit="pair", disable=not progress):
        v0, v1 = views[c["i"]], views[c["j"]]
        R = v1.R @ v0.R.T
        t = v1.t - R @ v0.t
        k0, k1 = pose_check.ratio_matches(img_dir / v0.name, img_dir / v1.name, cache_dir=cache_dir)
        est = pose_check.estimate_pose(k0, k1, v0.K, v1.K, seed=seed)
        cmp = pose_check.compare(R, t, est, k0, k1, v0.K, v1.K)
        ok, why = pose_check.passes(cmp, rule)
        entry = dict(c, R=R, t=t, check=cmp)
        if ok:
            kept.append(entry)
            checked.append((R, t, k0, k1, v0.K, v1.K))
        else:
            dropped.append((entry, why))
            dropped_counts[_reason_class(why)] = dropped_counts.get(_reason_class(why), 0) + 1
    return kept, dropped, checked


def _reason_class(why: str) -> str:
    """A drop reason without its numbers, for counting."""
    if why.startswith("no independent pose"):
        return "no independent pose (too few ratio-test matches or RANSAC failed)"
    if why.startswith("PoseLib found"):
        return "too few PoseLib inliers"
    if why.startswith("support ratio"):
        return "pseudo-GT explains too few matches (support ratio)"
    if why.startswith("rotation differs"):
        return "rotation disagrees with PoseLib's"
    if why.startswith("translation direction"):
        return "translation direction disagrees with PoseLib's"
    return why
