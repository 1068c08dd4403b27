"""Seeded synthetic two-view pairs with realistic geometry, noise and outliers.

Used for training (mixed with real data), tests and benchmarks. Every pair is generated from a
NumPy ``Generator`` alone (no global random state), so :class:`SyntheticPairs` item ``i`` is the
same in every DataLoader worker, on every run and after a resume.

How a pair is made (all lengths relative to the distance from camera 0 to the scene centre, which
is 1; only ratios matter since ``|t|`` is normalized):

- **Cameras**: per view an image size drawn from real photo sizes (landscape or portrait), a
  focal length in ``focal_range`` px that also gives a plausible field of view, square pixels,
  principal point near the image centre. With probability ``same_camera_prob`` both views share
  the camera. Pixel coordinates follow OpenCV: integer coordinates at pixel centres, the image
  spans ``[0, w-1] x [0, h-1]``.
- **Pose** ``T_0to1`` (X1 = R X0 + t): a rotation of angle up to ``max_rotation_deg`` about a
  random axis; camera 1 is placed so that its optical axis passes near the scene centre, at a
  distance comparable to camera 0's, so the views overlap. Poses whose baseline (camera-centre
  distance) falls outside ``baseline_range`` are redrawn.
- **Scene**: a few planar patches (facades, ground) plus free-standing points, all in camera 0's
  frustum with depth in ``depth_range``; points also visible in image 1 (positive depth, inside
  the image) are the candidates for inliers.
- **Inliers**: both projections of a 3D point, plus Gaussian (or Student-t) pixel noise of a per
  pair ``sigma`` drawn from ``noise_sigma_px``, on both views.
- **Outliers** (``1 - inlier_ratio`` of the matches; ``kpts0`` always a projected scene point, so
  outliers sit where keypoints are), of these kinds (``outlier_mix``):

  * ``uniform``: ``kpts1`` uniform in image 1;
  * ``near_epipolar``: ``kpts1`` on the true epipolar line of ``kpts0`` (within
    ``near_epipolar_offset_px``) but at least ``near_epipolar_min_shift_px`` away from the true
    position along it. These agree with E, so the OTM labels (paper Sec. 4.1) (OTM distance + cheirality) call
    them inliers unless the triangulated point lies behind a camera; only ``gen_inlier`` knows.
    ``near_epipolar_side="behind"`` keeps only positions behind a camera (OTM outliers (paper Sec. 4.1) by
    cheirality alone);
  * ``clustered``: several ``kpts0`` matched into one small blob of image 1 (one-to-many
    matches onto a textured spot);
  * ``repeated``: a compact group of ``kpts0`` whose true correspondences are all shifted by the
    same image translation (repeated windows on a facade); a shift along the epipolar lines
    makes them agree with E (OTM inliers (paper Sec. 4.1)), as on real facades;
  * ``near_miss``: the true correspondence pushed off the epipolar line so that the mean OTM
    displacement is ``near_miss_range`` times the inlier threshold: just beyond it.

- **Ratios / mutual**: Lowe ratios from Beta distributions, lower for inliers than for outliers
  with overlap, and mutual-nearest-neighbour flags more likely for inliers, so ratio-test
  filtering behaves roughly like on real SIFT matches.

The sample dict is the shared one of :mod:`nacnet.data.sample` (built by ``make_sample``, which
computes ``labels`` and ``x_clean`` as in the paper (OTM labels, Sec. 4.1)) with these extra keys:

====================  ==========  ==========================================================
``gen_inlier``        (N,) bool   generated as a true correspondence (before noise)
``gen_kind``          (N,) int8   index into :data:`GEN_KINDS` (0 = inlier)
``points3d``          (N, 3)      camera-0 coordinates of the scene point that ``kpts0`` is
                                  the (noise-free) projection of, in the units of the unit
                                  ``t`` (float64); for inliers also the origin of ``kpts1``
``noise_sigma_px``    ()          the pixel-noise scale of this pair (float64)
====================  ==========  ==========================================================

Matches are shuffled (inliers are not first).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from nacnet.data.sample import make_sample
from nacnet.data.synthetic_config import (  # re-exported: public names of this module
    GEN_KINDS,
    INLIER_THRESHOLD,
    OUTLIER_KINDS,
    REAL_PHOTO_SIZES,
    DictConfig,
    SyntheticConfig,
)

__all__ = [
    "GEN_KINDS",
    "INLIER_THRESHOLD",
    "OUTLIER_KINDS",
    "REAL_PHOTO_SIZES",
    "DictConfig",
    "SyntheticConfig",
    "SyntheticPairs",
    "generate_arrays",
    "generate_pair",
]


# ----------------------------------------------------------------------------- geometry helpers


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rodrigues: rotation by ``angle`` (rad) about unit ``axis``."""
    k = _skew(axis)
    return np.eye(3) + math.sin(angle) * k + (1.0 - math.cos(angle)) * (k @ k)


def _unit_vectors(rng: np.random.Generator, n: int) -> np.ndarray:
    v = rng.standard_normal((n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def _project(X: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(M, 3) camera coordinates -> (M, 2) pixels (no depth check)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return (X[:, :2] / X[:, 2:3]) * K[[0, 1], [0, 1]] + K[:2, 2]


def _inside(uv: np.ndarray, size: tuple[int, int], margin: float = 0.0) -> np.ndarray:
    w, h = size
    return (uv[:, 0] >= margin) & (uv[:, 0] <= w - 1 - margin) & (uv[:, 1] >= margin) & (uv[:, 1] <= h - 1 - margin)


def _uniform_pixels(rng: np.random.Generator, n: int, size: tuple[int, int]) -> np.ndarray:
    w, h = size
    return np.stack([rng.uniform(0.0, w - 1, n), rng.uniform(0.0, h - 1, n)], axis=1)


# ----------------------------------------------------------------------------- sampling steps


def _sample_camera(rng: np.random.Generator, cfg: SyntheticConfig) -> tuple[np.ndarray, tuple[int, int]]:
    w, h = cfg.image_sizes[int(rng.integers(len(cfg.image_sizes)))]
    if rng.random() < cfg.portrait_prob:
        w, h = h, w
    lo, hi = cfg._focal_interval(w, h)
    f = math.exp(rng.uniform(math.log(lo), math.log(hi)))  # log-uniform: as many wide as tele
    jit = cfg.principal_point_jitter
    cx = (w - 1) / 2 + rng.uniform(-jit, jit) * w
    cy = (h - 1) / 2 + rng.uniform(-jit, jit) * h
    K = np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])
    return K, (int(w), int(h))


def _sample_pose(rng: np.random.Generator, cfg: SyntheticConfig) -> tuple[np.ndarray, np.ndarray]:
    """R, t (unnormalized, scene distance 1) with camera 1 looking near the scene centre."""
    centre = np.array([0.0, 0.0, 1.0])
    for _ in range(200):
        angle = math.radians(rng.uniform(0.0, cfg.max_rotation_deg))
        R = _rotation(_unit_vectors(rng, 1)[0], angle)
        axis1 = R[2]  # camera 1's optical axis in camera-0 coordinates (R^T e3)
        # look-at point: scene centre moved sideways (orthogonal to axis1) by up to look_at_jitter
        v = rng.standard_normal(3)
        v -= (v @ axis1) * axis1
        v *= cfg.look_at_jitter * math.sqrt(rng.random()) / max(np.linalg.norm(v), 1e-12)
        dist = rng.uniform(*cfg.camera_distance_ratio) * np.linalg.norm(centre + v)
        c1 = centre + v - dist * axis1  # camera-1 centre in camera-0 coordinates
        b = float(np.linalg.norm(c1))
        if cfg.baseline_range[0] <= b <= cfg.baseline_range[1]:
            return R, -R @ c1
    raise ValueError(
        f"could not draw a camera pose with baseline in {cfg.baseline_range} for rotations up to "
        f"{cfg.max_rotation_deg} deg (camera_distance_ratio {cfg.camera_distance_ratio}, look_at_jitter "
        f"{cfg.look_at_jitter}); widen baseline_range"
    )


class _Scene:
    """A few planar patches plus free points in camera 0's frustum (depth in depth_range)."""

    def __init__(self, rng: np.random.Generator, cfg: SyntheticConfig, K0: np.ndarray, size0: tuple[int, int]) -> None:
        self.cfg, self.K0, self.size0 = cfg, K0, size0
        n_planes = int(rng.integers(cfg.num_planes[0], cfg.num_planes[1] + 1))
        self.plane_share = float(rng.uniform(*cfg.plane_share)) if n_planes else 0.0
        w, h = size0
        lo_d, hi_d = cfg.depth_range
        self.planes = []  # (normal n, offset d: n.X = d, pixel box (u0, v0, u1, v1))
        for _ in range(n_planes):
            # normal within max tilt of camera 0's axis (pointing towards the camera)
            tilt = math.radians(cfg.max_plane_tilt_deg) * math.sqrt(rng.random())
            az = rng.uniform(0, 2 * math.pi)
            n = np.array([math.sin(tilt) * math.cos(az), math.sin(tilt) * math.sin(az), -math.cos(tilt)])
            # patch: a pixel box covering 15-100% of the image side, anchored at a point at
            # depth drawn around the scene centre
            bw, bh = rng.uniform(0.15, 1.0) * (w - 1), rng.uniform(0.15, 1.0) * (h - 1)
            u0, v0 = rng.uniform(0, w - 1 - bw), rng.uniform(0, h - 1 - bh)
            depth = math.exp(rng.uniform(math.log(max(lo_d, 0.6)), math.log(min(hi_d, 1.6))))
            ray = np.linalg.solve(K0, [u0 + bw / 2, v0 + bh / 2, 1.0])
            P = depth * ray
            self.planes.append((n, float(n @ P), (u0, v0, u0 + bw, v0 + bh)))

    def sample(self, rng: np.random.Generator, m: int) -> np.ndarray:
        """About ``m`` points (M, 3) in camera-0 coordinates (inside image 0, depth in range)."""
        cfg, K0 = self.cfg, self.K0
        lo_d, hi_d = cfg.depth_range
        n_plane = int(round(m * self.plane_share))
        n_free = m - n_plane
        uv = [_uniform_pixels(rng, n_free, self.size0)]
        depth = [np.exp(rng.uniform(math.log(lo_d), math.log(hi_d), n_free))]
        if self.planes:
            which = rng.integers(len(self.planes), size=n_plane)
            for j, (n, d, (u0, v0, u1, v1)) in enumerate(self.planes):
                k = int((which == j).sum())
                puv = np.stack([rng.uniform(u0, u1, k), rng.uniform(v0, v1, k)], axis=1)
                rays = np.concatenate([(puv - K0[:2, 2]) / K0[0, 0], np.ones((k, 1))], axis=1)
                with np.errstate(divide="ignore", invalid="ignore"):
                    z = d / (rays @ n)  # depth along the ray (z of the ray is 1)
                uv.append(puv)
                depth.append(z)
        uv, depth = np.concatenate(uv), np.concatenate(depth)
        keep = np.isfinite(depth) & (depth >= lo_d) & (depth <= hi_d)
        uv, depth = uv[keep], depth[keep]
        rays = np.concatenate([(uv - K0[:2, 2]) / K0[0, 0], np.ones((len(uv), 1))], axis=1)
        return rays * depth[:, None]


def _epipolar_lines(F: np.ndarray, kpts0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Lines in image 1 of ``kpts0`` (M, 2): unit normals (M, 2) and offsets c (M,), n.p + c = 0."""
    l = np.concatenate([kpts0, np.ones((len(kpts0), 1))], axis=1) @ F.T
    norm = np.maximum(np.linalg.norm(l[:, :2], axis=1), 1e-300)
    return l[:, :2] / norm[:, None], l[:, 2] / norm


def _near_epipolar(
    rng: np.random.Generator,
    cfg: SyntheticConfig,
    R: np.ndarray,
    t: np.ndarray,
    K0: np.ndarray,
    K1: np.ndarray,
    kpts0: np.ndarray,
    true1: np.ndarray,
    size1: tuple[int, int],
    candidates: int = 16,
) -> tuple[np.ndarray, np.ndarray]:
    """kpts1 on the epipolar line of kpts0, at least near_epipolar_min_shift_px along the line
    from ``true1`` (rows of NaN: no exclusion). With ``near_epipolar_side == "behind"`` only
    where the triangulated point is behind a camera. Returns (kpts1 (M, 2), ok (M,) bool);
    ``ok`` is False where no such position lies inside the image."""
    m = len(kpts0)
    F = np.linalg.inv(K1).T @ _skew(t) @ R @ np.linalg.inv(K0)
    n, c = _epipolar_lines(F, kpts0)
    d = np.stack([-n[:, 1], n[:, 0]], axis=1)  # direction along the line
    w, h = size1
    centre = np.array([(w - 1) / 2, (h - 1) / 2])
    o = centre - ((n @ centre) + c)[:, None] * n  # foot of the image centre on the line
    margin = cfg.near_epipolar_offset_px + 0.5
    s_lo, s_hi = np.full(m, -np.inf), np.full(m, np.inf)
    for ax, top in ((0, w - 1), (1, h - 1)):
        with np.errstate(divide="ignore", invalid="ignore"):
            a = (margin - o[:, ax]) / d[:, ax]
            b = (top - margin - o[:, ax]) / d[:, ax]
        flat = np.abs(d[:, ax]) < 1e-12
        inside = (o[:, ax] >= margin) & (o[:, ax] <= top - margin)
        a = np.where(flat, np.where(inside, -np.inf, np.inf), a)
        b = np.where(flat, np.where(inside, np.inf, -np.inf), b)
        s_lo, s_hi = np.maximum(s_lo, np.minimum(a, b)), np.minimum(s_hi, np.maximum(a, b))
    s_true = np.einsum("ij,ij->i", true1 - o, d)
    s_true = np.where(np.isfinite(s_true), s_true, np.inf)  # no exclusion zone
    gap = cfg.near_epipolar_min_shift_px
    with np.errstate(invalid="ignore"):
        la = np.clip(np.minimum(s_hi, s_true - gap) - s_lo, 0.0, None)  # [s_lo, s_true - gap]
        lb = np.clip(s_hi - np.maximum(s_lo, s_true + gap), 0.0, None)  # [s_true + gap, s_hi]
    la = np.nan_to_num(la, nan=0.0, posinf=0.0)
    lb = np.nan_to_num(lb, nan=0.0, posinf=0.0)
    k = 1 if cfg.near_epipolar_side == "any" else candidates
    u = rng.random((m, k)) * (la + lb)[:, None]
    start_b = np.where(np.isfinite(s_true), np.maximum(s_lo, s_true + gap), 0.0)
    s = np.where(u < la[:, None], s_lo[:, None] + u, start_b[:, None] + (u - la[:, None]))
    s = np.where(((la + lb) > 0)[:, None], s, 0.0)
    pos = o[:, None, :] + s[..., None] * d[:, None, :]  # (M, k, 2)
    ok = np.broadcast_to(((la + lb) > 0)[:, None], (m, k)).copy()
    if cfg.near_epipolar_side == "behind":
        # the line point at cam-0 depth lam: (lam a + t) projected, a = R x0; solve lam
        x0 = np.concatenate([(kpts0 - K0[:2, 2]) / K0[0, 0], np.ones((m, 1))], axis=1)
        ray = x0 @ R.T  # (M, 3)
        x1 = (pos - K1[:2, 2]) / K1[0, 0]  # (M, k, 2)
        g = ray[:, None, :2] - x1 * ray[:, None, 2:]
        r = x1 * t[2] - t[:2]
        with np.errstate(divide="ignore", invalid="ignore"):
            lam = (g * r).sum(-1) / (g * g).sum(-1)
        z1 = lam * ray[:, None, 2] + t[2]
        ok &= np.isfinite(lam) & ((lam < 0) | (z1 < 0))
        # keep clear of where the depth signs flip: the epipole and the vanishing point
        with np.errstate(divide="ignore", invalid="ignore"):
            flips = [
                K1[:2, :2] @ (t[:2] / t[2]) + K1[:2, 2] + 0 * ray[:, :2],
                (ray[:, :2] / ray[:, 2:]) * K1[0, 0] + K1[:2, 2],
            ]
        for q in flips:
            dist = np.linalg.norm(pos - q[:, None, :], axis=-1)
            ok &= ~(dist < 3.0)  # NaN / inf (no such point) passes
    first = ok.argmax(axis=1)
    pick = pos[np.arange(m), first]
    ok_any = ok.any(axis=1)
    off = rng.uniform(-cfg.near_epipolar_offset_px, cfg.near_epipolar_offset_px, m)
    return pick + off[:, None] * n, ok_any


def _near_miss(
    rng: np.random.Generator,
    cfg: SyntheticConfig,
    E: np.ndarray,
    K0: np.ndarray,
    K1: np.ndarray,
    kpts0: np.ndarray,
    true1: np.ndarray,
    size1: tuple[int, int],
) -> tuple[np.ndarray, np.ndarray]:
    """The true correspondence pushed off the epipolar line so that the (first-order, Sampson)
    mean OTM displacement over the two views is near_miss_range x threshold."""
    m = len(kpts0)
    x0 = np.concatenate([(kpts0 - K0[:2, 2]) / K0[0, 0], np.ones((m, 1))], axis=1)
    x1 = np.concatenate([(true1 - K1[:2, 2]) / K1[0, 0], np.ones((m, 1))], axis=1)
    l1 = x0 @ E.T  # E x0: line in view 1
    l0 = x1 @ E  # E^T x1: line in view 0
    g1 = np.maximum(np.linalg.norm(l1[:, :2], axis=1), 1e-300)
    g0 = np.linalg.norm(l0[:, :2], axis=1)
    target = rng.uniform(*cfg.near_miss_range, m) * cfg.inlier_threshold
    # residual r = g1 * dist in view 1; mean displacement = |r| (g0 + g1) / (2 (g0^2 + g1^2))
    dist = 2.0 * target * (g0**2 + g1**2) / ((g0 + g1) * g1)  # normalized units of view 1
    sign = np.where(rng.random(m) < 0.5, -1.0, 1.0)
    normal_px = l1[:, :2] / g1[:, None]  # same direction in pixels (fx = fy)
    out = np.empty((m, 2))
    ok = np.zeros(m, dtype=bool)
    for s in (sign, -sign):
        cand = true1 + (s * dist * K1[0, 0])[:, None] * normal_px
        good = ~ok & _inside(cand, size1) & np.isfinite(cand).all(axis=1)
        out[good] = cand[good]
        ok |= good
    return out, ok


def _split(rng: np.random.Generator, total: int, size_range: tuple[int, int]) -> np.ndarray:
    """Group ids (total,) for consecutive groups of sizes drawn from size_range."""
    sizes = rng.integers(size_range[0], size_range[1] + 1, size=total // size_range[0] + 1)
    return np.searchsorted(np.cumsum(sizes), np.arange(total), side="right")


# ----------------------------------------------------------------------------- public generation


def _check_generate_args(rng: Any, config: SyntheticConfig | None) -> SyntheticConfig:
    """The config (default: ``SyntheticConfig()``); ValueError on a wrong type of either argument."""
    cfg = config if config is not None else SyntheticConfig()
    if not isinstance(cfg, SyntheticConfig):
        raise ValueError(f"config: expected a SyntheticConfig, got {type(cfg).__name__}")
    if not isinstance(rng, np.random.Generator):
        raise ValueError(
            f"rng: expected a numpy.random.Generator (np.random.default_rng(seed)), got {type(rng).__name__}"
        )
    return cfg


def _draw_counts(rng: np.random.Generator, cfg: SyntheticConfig, n: int) -> tuple[int, dict[str, int], int]:
    """``(n_in, counts, need_both)``: the number of inliers among ``n`` matches, the number of
    outliers of each kind of :data:`OUTLIER_KINDS`, and how many matches need a true
    correspondence (inliers, repeated and near-miss outliers)."""
    n_in = min(n, max(1, int(round(n * rng.uniform(*cfg.inlier_ratio)))))
    n_out = n - n_in
    mix = np.array([cfg.outlier_mix[k] for k in OUTLIER_KINDS])
    counts = dict(zip(OUTLIER_KINDS, rng.multinomial(n_out, mix / mix.sum())))
    need_both = n_in + counts["repeated"] + counts["near_miss"]  # need a true correspondence
    return n_in, counts, need_both


def _draw_pose_and_points(
    rng: np.random.Generator,
    cfg: SyntheticConfig,
    cams: tuple[np.ndarray, tuple[int, int], np.ndarray, tuple[int, int]],
    n: int,
    need_both: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(R, t, pts, both)``: a pose and scene points (camera 0, ``(M, 3)``) with at least
    ``need_both`` of them visible in both views (``both``, ``(M,)`` bool) and at least ``n`` in
    all; ValueError if 20 poses give (almost) no overlap."""
    K0, size0, K1, size1 = cams
    for _ in range(20):
        R, t = _sample_pose(rng, cfg)
        scene = _Scene(rng, cfg, K0, size0)
        pts = np.zeros((0, 3))
        for _ in range(8):
            pts = np.concatenate([pts, scene.sample(rng, max(2 * n, 1000))])
            X1 = pts @ R.T + t
            both = (X1[:, 2] > 1e-9) & _inside(_project(X1, K1), size1)
            if both.sum() >= need_both and len(pts) >= n:
                break
            if len(pts) >= 4000 and both.mean() < 0.02:
                break  # (almost) no overlap: draw another pose
        if both.sum() >= need_both and len(pts) >= n:
            return R, t, pts, both
    raise ValueError(
        "could not generate enough points visible in both views; the config gives "
        "(almost) no overlap (check max_rotation_deg, baseline_range, depth_range)"
    )


def _repeated_outliers(
    rng: np.random.Generator,
    cfg: SyntheticConfig,
    uv0: np.ndarray,
    true1: np.ndarray,
    size1: tuple[int, int],
    code: dict[str, np.int8],
) -> tuple[np.ndarray, np.ndarray]:
    """Repeated structures: compact groups of ``uv0`` (``(M, 2)`` px, ``M >= 1``), each group's
    true correspondences ``true1`` shifted by one translation in image 1 (or the opposite one
    when it leaves the image; uniform where both do). Returns ``(kpts1, kind)``."""
    n_rep = len(uv0)
    n_groups = max(1, -(-n_rep // int(rng.integers(cfg.repeated_group_size[0], cfg.repeated_group_size[1] + 1))))
    seeds = uv0[rng.choice(n_rep, size=min(n_groups, n_rep), replace=False)]
    d2 = ((uv0[:, None, :] - seeds[None]) ** 2).sum(-1)
    group = d2.argmin(1)
    length = rng.uniform(*cfg.repeated_shift_px, len(seeds))
    ang = np.where(
        rng.random(len(seeds)) < 0.5,  # facades: mostly horizontal / vertical
        rng.integers(4, size=len(seeds)) * (math.pi / 2),
        rng.uniform(0, 2 * math.pi, len(seeds)),
    )
    shift = (length[:, None] * np.stack([np.cos(ang), np.sin(ang)], 1))[group]
    k1 = true1 + shift
    bad = ~_inside(k1, size1)
    k1[bad] = true1[bad] - shift[bad]  # the repetition on the other side
    bad = ~_inside(k1, size1)
    k1[bad] = _uniform_pixels(rng, int(bad.sum()), size1)
    kind = np.where(bad, code["uniform"], code["repeated"]).astype(np.int8)
    return k1, kind


def _clustered_outliers(
    rng: np.random.Generator, cfg: SyntheticConfig, n_cl: int, size1: tuple[int, int]
) -> np.ndarray:
    """``(n_cl, 2)`` px in image 1: blobs of ``cluster_size`` matches around uniform centres."""
    group = _split(rng, n_cl, cfg.cluster_size)
    n_groups = int(group.max()) + 1
    centres = _uniform_pixels(rng, n_groups, size1)
    radius = rng.uniform(*cfg.cluster_radius_px, n_groups)
    k1 = centres[group] + radius[group, None] * rng.standard_normal((n_cl, 2))
    return np.clip(k1, 0.0, np.array(size1) - 1.0)


def generate_arrays(rng: np.random.Generator, config: SyntheticConfig | None = None) -> dict[str, Any]:
    """Generate one pair as float64 NumPy arrays, before ``make_sample``.

    Returns a dict with ``kpts0, kpts1 (N, 2)`` pixels (OpenCV convention), ``K0, K1 (3, 3)``,
    ``R (3, 3)``, ``t (3,)`` unit (X1 = R X0 + t), ``image_size0/1`` ``(w, h)`` ints,
    ``gen_inlier (N,) bool``, ``gen_kind (N,) int8`` (index into :data:`GEN_KINDS`),
    ``points3d (N, 3)`` (camera-0 coordinates, scaled with ``t``), ``ratios (N,)``,
    ``mutual (N,) bool``, ``noise_sigma_px`` float. Uses only ``rng``; ValueError on a wrong
    argument type or a config without overlap.
    """
    cfg = _check_generate_args(rng, config)
    K0, size0 = _sample_camera(rng, cfg)
    if rng.random() < cfg.same_camera_prob:
        K1, size1 = K0.copy(), size0
    else:
        K1, size1 = _sample_camera(rng, cfg)
    n = int(rng.integers(cfg.num_matches[0], cfg.num_matches[1] + 1))
    n_in, counts, need_both = _draw_counts(rng, cfg, n)
    R, t, pts, both = _draw_pose_and_points(rng, cfg, (K0, size0, K1, size1), n, need_both)

    idx_both = rng.permutation(np.flatnonzero(both))
    i_in = idx_both[:n_in]
    i_rn = idx_both[n_in:need_both]  # repeated + near_miss, in this order
    used = np.zeros(len(pts), dtype=bool)
    used[i_in] = True
    used[i_rn] = True
    # the other outliers: any remaining scene point (visible in image 0; maybe not in image 1)
    i_other = rng.permutation(np.flatnonzero(~used))[: n - need_both]

    uv0_all = _project(pts, K0)
    uv1_all = _project(pts @ R.T + t, K1)
    kinds, k0s, k1s, idx = [], [], [], []

    # inliers
    sigma = float(rng.uniform(*cfg.noise_sigma_px))
    if cfg.noise_dof is None:
        noise = rng.standard_normal((2, n_in, 2))
    else:
        noise = rng.standard_t(cfg.noise_dof, size=(2, n_in, 2))
    k0 = np.clip(uv0_all[i_in] + sigma * noise[0], 0.0, np.array(size0) - 1.0)
    k1 = np.clip(uv1_all[i_in] + sigma * noise[1], 0.0, np.array(size1) - 1.0)
    kinds.append(np.zeros(n_in, dtype=np.int8)), k0s.append(k0), k1s.append(k1), idx.append(i_in)

    E = _skew(t) @ R
    code = {k: np.int8(GEN_KINDS.index(k)) for k in OUTLIER_KINDS}

    # repeated structures: compact groups in image 0, each shifted by one translation in image 1
    n_rep = counts["repeated"]
    i_rep_pool, i_nm = i_rn[:n_rep], i_rn[n_rep:]
    if n_rep:
        k1, kind = _repeated_outliers(rng, cfg, uv0_all[i_rep_pool], uv1_all[i_rep_pool], size1, code)
        kinds.append(kind), k0s.append(uv0_all[i_rep_pool]), k1s.append(k1), idx.append(i_rep_pool)

    # near-miss: just beyond the inlier threshold
    if len(i_nm):
        k1, ok = _near_miss(rng, cfg, E, K0, K1, uv0_all[i_nm], uv1_all[i_nm], size1)
        k1[~ok] = _uniform_pixels(rng, int((~ok).sum()), size1)
        kind = np.where(ok, code["near_miss"], code["uniform"]).astype(np.int8)
        kinds.append(kind), k0s.append(uv0_all[i_nm]), k1s.append(k1), idx.append(i_nm)

    # the rest: uniform, near-epipolar, clustered
    n_u, n_ne, n_cl = counts["uniform"], counts["near_epipolar"], counts["clustered"]
    i_u, i_ne, i_cl = i_other[:n_u], i_other[n_u : n_u + n_ne], i_other[n_u + n_ne :]
    if n_u:
        kinds.append(np.full(n_u, code["uniform"], dtype=np.int8)), k0s.append(uv0_all[i_u])
        k1s.append(_uniform_pixels(rng, n_u, size1)), idx.append(i_u)
    if n_ne:
        X1 = pts[i_ne] @ R.T + t
        true1 = np.where((X1[:, 2] > 1e-9)[:, None], uv1_all[i_ne], np.nan)
        k1, ok = _near_epipolar(rng, cfg, R, t, K0, K1, uv0_all[i_ne], true1, size1)
        k1[~ok] = _uniform_pixels(rng, int((~ok).sum()), size1)
        kind = np.where(ok, code["near_epipolar"], code["uniform"]).astype(np.int8)
        kinds.append(kind), k0s.append(uv0_all[i_ne]), k1s.append(k1), idx.append(i_ne)
    if n_cl:
        kinds.append(np.full(n_cl, code["clustered"], dtype=np.int8)), k0s.append(uv0_all[i_cl])
        k1s.append(_clustered_outliers(rng, cfg, n_cl, size1)), idx.append(i_cl)

    kind = np.concatenate(kinds)
    kpts0, kpts1, pid = np.concatenate(k0s), np.concatenate(k1s), np.concatenate(idx)
    gen_inlier = kind == 0
    ratios = np.where(gen_inlier, rng.beta(*cfg.ratio_beta_inlier, n), rng.beta(*cfg.ratio_beta_outlier, n))
    ratios = np.clip(ratios, 1e-3, 1.0)
    mutual = rng.random(n) < np.where(gen_inlier, cfg.mutual_prob_inlier, cfg.mutual_prob_outlier)

    perm = rng.permutation(n)
    scale = float(np.linalg.norm(t))
    return {
        "kpts0": kpts0[perm],
        "kpts1": kpts1[perm],
        "K0": K0,
        "K1": K1,
        "R": R,
        "t": t / scale,
        "image_size0": size0,
        "image_size1": size1,
        "gen_inlier": gen_inlier[perm],
        "gen_kind": kind[perm],
        "points3d": pts[pid][perm] / scale,
        "ratios": ratios[perm],
        "mutual": mutual[perm],
        "noise_sigma_px": sigma,
    }


def generate_pair(
    rng: np.random.Generator, config: SyntheticConfig | None = None, name: str = "synthetic"
) -> dict[str, Any]:
    """Generate one pair as the shared sample dict (see module docstring).

    ``labels`` and ``x_clean`` come from :func:`nacnet.data.sample.make_sample` (paper Sec. 4.1: OTM
    distance and cheirality); ``gen_inlier`` is the generator's own truth. Uses only ``rng``.
    """
    cfg = config if config is not None else SyntheticConfig()
    a = generate_arrays(rng, cfg)
    return make_sample(
        a["R"],
        a["t"],
        kpts0=a["kpts0"],
        kpts1=a["kpts1"],
        K0=a["K0"],
        K1=a["K1"],
        name=name,
        ratios=a["ratios"],
        mutual=a["mutual"],
        image_size0=a["image_size0"],
        image_size1=a["image_size1"],
        threshold=cfg.inlier_threshold,
        gen_inlier=torch.from_numpy(a["gen_inlier"]),
        gen_kind=torch.from_numpy(a["gen_kind"]),
        points3d=torch.from_numpy(a["points3d"]),
        noise_sigma_px=torch.tensor(a["noise_sigma_px"], dtype=torch.float64),
    )


class SyntheticPairs(Dataset):
    """``num_pairs`` synthetic pairs; item ``i`` is generated from ``(seed, i)`` alone, so it is
    identical in every DataLoader worker, in every run and after a resume.

    Items are sample dicts (see module docstring) named ``"synthetic/{seed}-{i}"``; batch them
    with :func:`nacnet.data.sample.collate`.
    """

    def __init__(
        self, config: SyntheticConfig | Mapping[str, Any] | None = None, num_pairs: int = 1000, seed: int = 0
    ) -> None:
        if config is None or isinstance(config, Mapping):
            config = SyntheticConfig.from_dict(config)
        if not isinstance(config, SyntheticConfig):
            raise ValueError(f"config: expected a SyntheticConfig or a mapping, got {type(config).__name__}")
        if isinstance(num_pairs, bool) or not isinstance(num_pairs, (int, np.integer)) or num_pairs < 0:
            raise ValueError(f"num_pairs: expected a non-negative integer, got {num_pairs!r}")
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"seed: expected a non-negative integer, got {seed!r}")
        self.config, self.num_pairs, self.seed = config, int(num_pairs), int(seed)

    def __len__(self) -> int:
        return self.num_pairs

    def __getitem__(self, i: int) -> dict[str, Any]:
        if isinstance(i, bool) or not isinstance(i, (int, np.integer)):
            raise TypeError(f"SyntheticPairs indices must be integers, got {type(i).__name__}")
        i = int(i)
        if i < 0:
            i += self.num_pairs
        if not 0 <= i < self.num_pairs:
            raise IndexError(f"index {i} out of range for {self.num_pairs} synthetic pairs")
        rng = np.random.default_rng([self.seed, i])
        return generate_pair(rng, self.config, name=f"synthetic/{self.seed}-{i}")
