"""Rendered training pairs: every real photo becomes a 3-D scene with exact labels.

The coordinate-space generator (:mod:`nacnet.data.synthetic`) draws matches directly; this
source keeps what real matching does to a pair (SIFT keypoints where real texture is, real
descriptor ambiguity, the real distribution of Lowe ratios and mutual flags) while the geometry,
and so every label, is known exactly.

How a pair is made (:func:`render_pair`; one NumPy ``Generator``, so item ``i`` of
:class:`RenderedPairs` is a pure function of ``(seed, i)``):

1. **Texture and camera 0.** A photo (any image of the data root: the GT scenes' and the photo
   folders' ``images/``) resized to view 0's size (long side in ``size0``, the photo's aspect);
   ``K0`` from a field of view in ``fov_deg`` along the long side, principal point near the
   centre. Pixels follow OpenCV: integer coordinates at pixel centres.
2. **Depth map of camera 0** (:func:`random_depth`): several planes at random orientations and
   depths (a back plane; walls, ground and facades tilted up to ``max_plane_tilt_deg``),
   combined into a *street / room* (the nearest plane along each ray) or an *object / building
   corner* (the farthest of the front-facing planes), bent by a smooth multiplicative
   low-frequency field (``smooth_amplitude``), plus ``num_foreground`` occluding foreground
   pieces (random polygons on their own tilted planes, nearer by ``foreground_depth``) with
   depth discontinuities at their borders. Never a single plane. Depths are in units of the
   distance to the look-at point (only ratios matter).
3. **Camera 1** (:func:`sample_pose`): orbits a look-at point near the image centre by an angle
   drawn in ``[0, wide_from_deg)`` or, with probability ``wide_share``, in ``[wide_from_deg,
   max_rotation_deg]`` (the wide-baseline share), about a random axis orthogonal to the viewing
   direction, at ``camera_distance_ratio`` times camera 0's distance, looking at the point moved
   by up to ``look_at_jitter``, rolled by up to ``max_roll_deg``; redrawn until the
   baseline-to-depth ratio is in ``baseline_range``, the rotation at most ``max_rotation_deg`` and
   at least ``min_overlap`` of view 0 projects into view 1 (the GT scenes: rotation 0-30 deg,
   baseline / depth 0.015-1.25, median 0.3, covisibility mostly above 0.8, ``pairs_meta.jsonl``).
   View 1 has its own resolution (long side ``size1_scale`` times view 0's) and focal length
   (shared with probability ``same_camera_prob``).
4. **Rendering view 1** (:func:`render_view`): forward splatting of camera 0's depth into a
   z-buffer of view 1 (nearest surface wins), holes closed from their neighbours, then a few
   fixed-point steps that put each view-1 ray exactly onto the surface, then inverse warping
   (``cv2.remap``) of the texture, with a depth test: a view-1 pixel whose surface point is
   hidden in view 0 (disocclusion) or outside it shows *filler texture* (the photo flipped and
   shifted), never flat black.
5. **Photometry** per view (:func:`photometric`): exposure, gamma, colour gains, Gaussian blur,
   noise, JPEG.
6. **Matching** with the code that matches real pairs (:func:`nacnet.data.matching.match_images`:
   SIFT-2000, unfiltered nearest neighbours, Lowe ratio and mutual flag).
7. **Labels** (:func:`true_correspondences`): every view-0 keypoint is reprojected with its
   depth; it is *visible* in view 1 when it projects inside view 1, in front of the camera and is
   not hidden there (z-buffer); ``true_match`` = visible and within ``true_match_px`` of the
   matched keypoint. ``labels`` follow the project's epipolar rule (paper Sec. 4.1: OTM displacement <=
   3e-3 and positive depths, :func:`nacnet.data.sample.make_sample`), as for real pairs;
   ``label_rule: reprojection`` also makes every match that is not a ``true_match`` an outlier
   (occluded points, matches on the epipolar line at the wrong place).
8. A pair is **kept** when it has at least ``min_true_inliers`` matches that are both
   ``labels`` inliers and ``true_match``; otherwise the pair is redrawn (a new photo, scene and
   pose, up to ``max_tries``; after that the last draw is returned, flagged ``kept = False``).

Extra keys of the sample dict (besides :mod:`nacnet.data.sample`'s): ``true_match (N,) bool``,
``visible (N,) bool``, ``reproj_px (N,) float32`` (distance of ``kpts1`` to the reprojection,
inf where not visible), ``kept`` (bool), ``tries`` (int), ``photo`` (str), ``rotation_deg``,
``baseline_over_depth``, ``overlap`` (floats).

:class:`RenderedPairs` is the training source (``type: rendered`` in a config); rendered pairs
are cached on disk (``<cache>/rendered/<key>/<i>.npz``, atomic writes), and
``python -m nacnet.data.rendered`` fills the cache (resumable, tqdm).
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from nacnet.data.synthetic_config import DictConfig, _int_range, _prob, _range, _scalar, _set
from nacnet.data.synthetic import _rotation as _unit_rotation

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")
LABEL_RULES = ("epipolar", "reprojection")
_CACHE_NAMESPACE = "rendered"
_CACHE_VERSION = 1


@dataclass(frozen=True)
class RenderedConfig(DictConfig):
    """Distribution of rendered pairs (module docstring). Ranges are ``(low, high)``, drawn
    uniformly per pair (integers inclusive). Use :meth:`from_dict` for YAML configs."""

    # --- images and cameras
    size0: tuple[int, int] = (480, 800)  # long side (px) of view 0
    size1_scale: tuple[float, float] = (0.7, 1.3)  # view 1's long side over view 0's
    fov_deg: tuple[float, float] = (40.0, 75.0)  # field of view along the long side
    same_camera_prob: float = 0.3  # view 1 has view 0's field of view
    principal_point_jitter: float = 0.02  # offset from the centre, fraction of width / height
    # --- scene
    num_planes: tuple[int, int] = (2, 4)  # planes of the background (at least 2)
    max_plane_tilt_deg: float = 75.0  # angle between a plane's normal and the optical axis
    street_prob: float = 0.6  # nearest-plane scene (street, room); else farthest (object, corner)
    smooth_amplitude: tuple[float, float] = (0.0, 0.12)  # log-depth amplitude of the smooth field
    num_foreground: tuple[int, int] = (0, 3)  # occluding foreground pieces
    foreground_depth: tuple[float, float] = (0.35, 0.8)  # a piece's depth over the background's
    foreground_size: tuple[float, float] = (0.08, 0.3)  # a piece's radius over the short side
    depth_clip: tuple[float, float] = (0.15, 8.0)  # depth range (units of the look-at distance)
    # --- relative pose
    max_rotation_deg: float = 60.0  # rotation angle of R at most this
    wide_from_deg: float = 30.0  # orbit angles of at least this are "wide baseline"
    wide_share: float = 0.3  # share of wide-baseline pairs
    camera_distance_ratio: tuple[float, float] = (0.75, 1.33)  # camera 1's distance to the
    # look-at point over camera 0's
    look_at_jitter: float = 0.15  # camera 1 looks at the point moved by up to this (sideways)
    max_roll_deg: float = 10.0  # roll of camera 1 about its optical axis
    baseline_range: tuple[float, float] = (0.02, 1.25)  # camera-centre distance / look-at distance
    min_overlap: float = 0.3  # share of view 0 that must project into view 1
    # --- photometry (per view)
    exposure: tuple[float, float] = (0.6, 1.5)  # gain
    gamma: tuple[float, float] = (0.7, 1.4)
    color_gain: tuple[float, float] = (0.9, 1.1)  # per channel
    blur_prob: float = 0.4
    blur_sigma: tuple[float, float] = (0.3, 1.5)  # px
    noise_sigma: tuple[float, float] = (0.0, 4.0)  # grey levels
    jpeg_prob: float = 0.6
    jpeg_quality: tuple[int, int] = (40, 95)
    # --- matching and labels
    max_keypoints: int = 2000  # SIFT keypoints per image (nacnet.data.matching)
    true_match_px: float = 3.0  # max distance of kpts1 to the reprojection for a true match
    label_rule: str = "epipolar"  # "epipolar" (OTM labels, as real pairs) or "reprojection" (OTM and true_match)
    min_true_inliers: int = (
        30  # a pair is kept with at least this many OTM inliers (paper Sec. 4.1) that are true matches
    )
    max_tries: int = 5  # draws per item before giving up (the last draw is returned, kept = False)
    pose_tries: int = 50  # pose draws per scene before the scene is redrawn

    def __post_init__(self) -> None:
        _set(self, "size0", _int_range(self.size0, "size0", minimum=32))
        _set(self, "size1_scale", _range(self.size1_scale, "size1_scale", positive=True))
        _set(self, "fov_deg", _range(self.fov_deg, "fov_deg", positive=True))
        if self.fov_deg[1] >= 150:
            raise ValueError(f"fov_deg: expected values below 150, got {self.fov_deg}")
        _set(self, "same_camera_prob", _prob(self.same_camera_prob, "same_camera_prob"))
        _set(self, "principal_point_jitter", _scalar(self.principal_point_jitter, "principal_point_jitter", True))
        _set(self, "num_planes", _int_range(self.num_planes, "num_planes", minimum=2))
        _set(self, "max_plane_tilt_deg", _scalar(self.max_plane_tilt_deg, "max_plane_tilt_deg", True))
        if self.max_plane_tilt_deg >= 89:
            raise ValueError(f"max_plane_tilt_deg: expected a value below 89, got {self.max_plane_tilt_deg}")
        _set(self, "street_prob", _prob(self.street_prob, "street_prob"))
        _set(self, "smooth_amplitude", _range(self.smooth_amplitude, "smooth_amplitude", nonneg=True))
        _set(self, "num_foreground", _int_range(self.num_foreground, "num_foreground", minimum=0))
        _set(self, "foreground_depth", _range(self.foreground_depth, "foreground_depth", positive=True))
        if self.foreground_depth[1] >= 1:
            raise ValueError(
                f"foreground_depth: pieces must be nearer than the background (< 1), got {self.foreground_depth}"
            )
        _set(self, "foreground_size", _range(self.foreground_size, "foreground_size", positive=True))
        _set(self, "depth_clip", _range(self.depth_clip, "depth_clip", positive=True))
        _set(self, "max_rotation_deg", _scalar(self.max_rotation_deg, "max_rotation_deg", True))
        if not self.max_rotation_deg <= 90:
            raise ValueError(f"max_rotation_deg: expected a value in [0, 90], got {self.max_rotation_deg}")
        _set(self, "wide_from_deg", _scalar(self.wide_from_deg, "wide_from_deg", True))
        if self.wide_from_deg > self.max_rotation_deg:
            raise ValueError(
                f"wide_from_deg ({self.wide_from_deg}) must not exceed max_rotation_deg ({self.max_rotation_deg})"
            )
        _set(self, "wide_share", _prob(self.wide_share, "wide_share"))
        _set(self, "camera_distance_ratio", _range(self.camera_distance_ratio, "camera_distance_ratio", positive=True))
        _set(self, "look_at_jitter", _scalar(self.look_at_jitter, "look_at_jitter", True))
        _set(self, "max_roll_deg", _scalar(self.max_roll_deg, "max_roll_deg", True))
        _set(self, "baseline_range", _range(self.baseline_range, "baseline_range", positive=True))
        _set(self, "min_overlap", _prob(self.min_overlap, "min_overlap"))
        _set(self, "exposure", _range(self.exposure, "exposure", positive=True))
        _set(self, "gamma", _range(self.gamma, "gamma", positive=True))
        _set(self, "color_gain", _range(self.color_gain, "color_gain", positive=True))
        _set(self, "blur_prob", _prob(self.blur_prob, "blur_prob"))
        _set(self, "blur_sigma", _range(self.blur_sigma, "blur_sigma", positive=True))
        _set(self, "noise_sigma", _range(self.noise_sigma, "noise_sigma", nonneg=True))
        _set(self, "jpeg_prob", _prob(self.jpeg_prob, "jpeg_prob"))
        _set(self, "jpeg_quality", _int_range(self.jpeg_quality, "jpeg_quality", minimum=1))
        if self.jpeg_quality[1] > 100:
            raise ValueError(f"jpeg_quality: expected values in [1, 100], got {self.jpeg_quality}")
        for name in ("max_keypoints", "min_true_inliers", "max_tries", "pose_tries"):
            v = getattr(self, name)
            if (
                isinstance(v, bool)
                or not isinstance(v, (int, np.integer))
                or v < (0 if name == "min_true_inliers" else 1)
            ):
                raise ValueError(f"{name}: expected a positive integer, got {v!r}")
            _set(self, name, int(v))
        _set(self, "true_match_px", _scalar(self.true_match_px, "true_match_px", True))
        if self.label_rule not in LABEL_RULES:
            raise ValueError(f"label_rule: expected one of {LABEL_RULES}, got {self.label_rule!r}")


# ----------------------------------------------------------------------------- photos


def list_photo_sets(root: str | os.PathLike) -> dict[str, list[Path]]:
    """Image folders under ``root``: ``<root>/<name>/images`` and ``<root>/photos/<name>/images``
    (the layout of ``../shared/data``), and ``root`` itself if it holds images directly.

    Returns ``{name: sorted image paths}`` (names of the folder holding ``images/``), sorted by name.
    """
    root = Path(os.path.expanduser(str(root)))
    if not root.is_dir():
        raise FileNotFoundError(f"photo root not found or not a folder: {root}")

    def images(folder: Path) -> list[Path]:
        return sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)

    out: dict[str, list[Path]] = {}
    for parent in (root, root / "photos"):
        if not parent.is_dir():
            continue
        for d in sorted(parent.iterdir()):
            if d.is_dir() and (d / "images").is_dir():
                ims = images(d / "images")
                if ims:
                    out[d.name] = ims
    if not out:
        ims = images(root)
        if ims:
            out[root.name] = ims
    return dict(sorted(out.items()))


def select_photos(root: str | os.PathLike, sets: Sequence[str] = (), exclude: Sequence[str] = ()) -> list[Path]:
    """The photos of the chosen sets (``sets`` empty: all found) minus ``exclude``, sorted."""
    found = list_photo_sets(root)
    names = list(sets) if sets else sorted(found)
    missing = [n for n in names if n not in found]
    if missing:
        raise FileNotFoundError(f"photo set(s) {missing} not found under {root} (found: {sorted(found)})")
    unknown = set(exclude) - set(found)
    if unknown:
        raise ValueError(f"exclude: photo set(s) {sorted(unknown)} not found under {root} (found: {sorted(found)})")
    photos = [p for n in names if n not in set(exclude) for p in found[n]]
    if not photos:
        raise ValueError(f"no photos left under {root} after excluding {sorted(exclude)}")
    return photos


def read_photo(path: str | os.PathLike) -> np.ndarray:
    """A photo as ``(H, W, 3)`` uint8 BGR (as ``cv2.imread``; 16-bit and grey images converted)."""
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"could not read image {path}")
    return img


# ----------------------------------------------------------------------------- geometry helpers


def _rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rodrigues: rotation by ``angle`` (rad) about ``axis`` (normalized here)."""
    return _unit_rotation(axis / np.linalg.norm(axis), angle)


def rotation_angle_deg(R: np.ndarray) -> float:
    """Angle (deg) of the rotation matrix ``R (3, 3)``."""
    return math.degrees(math.acos(float(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


def intrinsics(w: int, h: int, fov_deg: float, jitter: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
    """``K (3, 3)`` of a ``w x h`` image with field of view ``fov_deg`` along the long side, square
    pixels, principal point at the centre ``((w-1)/2, (h-1)/2)`` (OpenCV convention) moved by
    ``jitter * (w, h)``."""
    f = 0.5 * max(w, h) / math.tan(math.radians(fov_deg) / 2.0)
    return np.array([[f, 0.0, (w - 1) / 2.0 + jitter[0] * w], [0.0, f, (h - 1) / 2.0 + jitter[1] * h], [0.0, 0.0, 1.0]])


def pixel_rays(K: np.ndarray, w: int, h: int) -> np.ndarray:
    """``(h, w, 3)`` rays ``K^-1 [u, v, 1]`` (z = 1) of every pixel centre."""
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    Ki = np.linalg.inv(K)
    return np.stack([u, v, np.ones_like(u)], -1) @ Ki.T


def plane_depth(rays: np.ndarray, normal: np.ndarray, point: np.ndarray) -> np.ndarray:
    """Depth (z) along ``rays (..., 3)`` (z = 1) of the plane through ``point`` with ``normal``;
    inf where the ray does not meet the plane in front of the camera."""
    den = rays @ normal
    num = float(normal @ point)
    with np.errstate(divide="ignore", invalid="ignore"):
        z = num / den
    return np.where((den * num > 0) & np.isfinite(z) & (z > 0), z, np.inf)


def _tilted_normal(rng: np.random.Generator, max_tilt_deg: float) -> np.ndarray:
    """A unit normal facing camera 0 (pointing to -z), tilted by up to ``max_tilt_deg``
    (uniform on the spherical cap) in a random direction."""
    c = rng.uniform(math.cos(math.radians(max_tilt_deg)), 1.0)
    s = math.sqrt(max(0.0, 1.0 - c * c))
    phi = rng.uniform(0.0, 2.0 * math.pi)
    return np.array([s * math.cos(phi), s * math.sin(phi), -c])


def random_depth(
    rng: np.random.Generator, K: np.ndarray, w: int, h: int, config: RenderedConfig | None = None
) -> tuple[np.ndarray, dict[str, Any]]:
    """A random depth map of camera 0 with 3-D structure (module docstring, step 2).

    Returns ``depth (h, w)`` float64 (z in camera 0, units of the look-at distance, finite and
    positive) and ``info``: ``kind`` ("street" / "object"), ``num_planes``, ``num_foreground``,
    ``foreground (h, w) bool`` (pixels of a foreground piece).
    """
    cfg = config or RenderedConfig()
    rays = pixel_rays(K, w, h)
    street = bool(rng.random() < cfg.street_prob)
    n_planes = int(rng.integers(cfg.num_planes[0], cfg.num_planes[1] + 1))
    # the back plane: in front of every pixel (tilt at most 45 deg)
    depth = plane_depth(
        rays, _tilted_normal(rng, min(45.0, cfg.max_plane_tilt_deg)), np.array([0.0, 0.0, 1.0]) * rng.uniform(0.9, 1.3)
    )
    for _ in range(n_planes - 1):
        point = rays[int(rng.integers(h)), int(rng.integers(w))] * rng.uniform(0.5, 2.0)
        normal = _tilted_normal(rng, cfg.max_plane_tilt_deg)
        z = plane_depth(rays, normal, point)
        if street:  # the nearest surface along each ray: walls, ground, facades of a street / room
            depth = np.minimum(depth, z)
        else:  # the farthest of the front-facing planes: a convex object / building corner
            depth = np.where(np.isfinite(z), np.maximum(depth, z), depth)
    depth = np.clip(depth, cfg.depth_clip[0], cfg.depth_clip[1])
    amp = rng.uniform(*cfg.smooth_amplitude)
    if amp > 0:  # smooth bending: a low-frequency field, bicubic from a coarse grid
        gx, gy = int(rng.integers(3, 7)), int(rng.integers(3, 7))
        field = cv2.resize(rng.standard_normal((gy, gx)), (w, h), interpolation=cv2.INTER_CUBIC)
        depth = depth * np.exp(amp * field)
    fg = np.zeros((h, w), bool)
    n_fg = int(rng.integers(cfg.num_foreground[0], cfg.num_foreground[1] + 1))
    short = min(w, h)
    for _ in range(n_fg):
        cx, cy = rng.uniform(0.1 * w, 0.9 * w), rng.uniform(0.1 * h, 0.9 * h)
        r = rng.uniform(*cfg.foreground_size) * short
        k = int(rng.integers(4, 9))
        ang = np.sort(rng.uniform(0, 2 * math.pi, k))
        rad = r * rng.uniform(0.5, 1.0, k)
        poly = np.stack([cx + rad * np.cos(ang), cy + rad * np.sin(ang)], -1)
        mask = np.zeros((h, w), np.uint8)
        cv2.fillPoly(mask, [np.round(poly).astype(np.int32)], 1)
        mask = mask.astype(bool)
        if not mask.any():
            continue
        ix, iy = int(np.clip(round(cx), 0, w - 1)), int(np.clip(round(cy), 0, h - 1))
        centre = rays[iy, ix] * depth[iy, ix] * rng.uniform(*cfg.foreground_depth)
        z = plane_depth(rays, _tilted_normal(rng, 45.0), centre)
        z = np.clip(z, cfg.depth_clip[0], cfg.depth_clip[1])
        take = mask & (z < depth)
        depth = np.where(take, z, depth)
        fg |= take
    return depth, {
        "kind": "street" if street else "object",
        "num_planes": n_planes,
        "num_foreground": n_fg,
        "foreground": fg,
    }


def depth_edges(depth: np.ndarray, tol: float = 0.02) -> np.ndarray:
    """``(h, w) bool``: pixels at a depth discontinuity: the second difference of inverse depth
    along x or y exceeds ``tol`` times the inverse depth (zero on any plane, where ``1 / z`` is
    affine in pixel coordinates)."""
    inv = 1.0 / depth
    e = np.zeros(depth.shape, bool)
    e[:, 1:-1] |= np.abs(inv[:, 2:] - 2 * inv[:, 1:-1] + inv[:, :-2]) > tol * inv[:, 1:-1]
    e[1:-1, :] |= np.abs(inv[2:, :] - 2 * inv[1:-1, :] + inv[:-2, :]) > tol * inv[1:-1, :]
    return e


def _bilinear(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``img (h, w)`` at float positions (cv2.remap, linear, replicated border)."""
    return cv2.remap(
        img.astype(np.float32),
        x.astype(np.float32),
        y.astype(np.float32),
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REPLICATE,
    )


def sample_depth(depth: np.ndarray, pts: np.ndarray, max_rel_step: float = 0.02) -> np.ndarray:
    """Depth at subpixel points ``pts (N, 2)`` (pixels, OpenCV convention) in float64: bilinear
    between the four surrounding pixel centres where they agree within ``max_rel_step``
    (a smooth surface), else the nearest pixel's (a depth discontinuity: no mixed depth)."""
    h, w = depth.shape
    x = np.clip(pts[:, 0].astype(np.float64), 0, w - 1)
    y = np.clip(pts[:, 1].astype(np.float64), 0, h - 1)
    x0 = np.clip(np.floor(x).astype(np.int64), 0, max(w - 2, 0))
    y0 = np.clip(np.floor(y).astype(np.int64), 0, max(h - 2, 0))
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    fx, fy = x - x0, y - y0
    d00, d01, d10, d11 = depth[y0, x0], depth[y0, x1], depth[y1, x0], depth[y1, x1]
    bil = d00 * (1 - fx) * (1 - fy) + d01 * fx * (1 - fy) + d10 * (1 - fx) * fy + d11 * fx * fy
    stack = np.stack([d00, d01, d10, d11], -1)
    smooth = stack.max(-1) <= stack.min(-1) * (1 + max_rel_step)
    near = depth[np.clip(np.round(y).astype(np.int64), 0, h - 1), np.clip(np.round(x).astype(np.int64), 0, w - 1)]
    return np.where(smooth, bil, near)


# ----------------------------------------------------------------------------- pose


def sample_pose(
    rng: np.random.Generator,
    depth: np.ndarray,
    K0: np.ndarray,
    K1: np.ndarray,
    size1: tuple[int, int],
    config: RenderedConfig | None = None,
) -> tuple[np.ndarray, np.ndarray, dict[str, float]] | None:
    """Draw camera 1 (module docstring, step 3) for camera 0's ``depth (h, w)`` and ``K0``;
    ``K1``, ``size1 = (w1, h1)``: view 1's intrinsics and size.

    Returns ``(R, t, info)`` with ``T_0to1``: X1 = R X0 + t (t not normalized, in depth units),
    ``info``: ``rotation_deg``, ``orbit_deg``, ``baseline_over_depth``, ``overlap`` (share of
    view 0's pixels, on a grid, that project inside view 1 in front of it), ``wide`` (1.0 for a
    wide-baseline draw); ``None`` when ``pose_tries`` draws all fail the checks.
    """
    cfg = config or RenderedConfig()
    h, w = depth.shape
    w1, h1 = size1
    step = max(1, min(w, h) // 40)
    ys, xs = np.mgrid[0:h:step, 0:w:step]
    rays = np.stack([xs, ys, np.ones_like(xs)], -1).reshape(-1, 3).astype(np.float64) @ np.linalg.inv(K0).T
    X0 = rays * depth[ys, xs].reshape(-1, 1)
    for _ in range(cfg.pose_tries):
        px, py = rng.uniform(0.3 * w, 0.7 * w), rng.uniform(0.3 * h, 0.7 * h)
        P = np.linalg.inv(K0) @ np.array([px, py, 1.0]) * sample_depth(depth, np.array([[px, py]]))[0]
        D = float(np.linalg.norm(P))
        wide = bool(rng.random() < cfg.wide_share) and cfg.max_rotation_deg > cfg.wide_from_deg
        orbit = rng.uniform(cfg.wide_from_deg, cfg.max_rotation_deg) if wide else rng.uniform(0.0, cfg.wide_from_deg)
        view = P / D
        a = rng.standard_normal(3)
        a -= (a @ view) * view
        Ro = _rotation(a, math.radians(orbit))
        C1 = P + Ro @ (-P) * rng.uniform(*cfg.camera_distance_ratio)
        j = rng.standard_normal(3)
        j -= (j @ view) * view
        target = P + j / max(np.linalg.norm(j), 1e-12) * rng.uniform(0, cfg.look_at_jitter) * D
        z = target - C1
        z /= np.linalg.norm(z)
        y_ref = Ro @ np.array([0.0, 1.0, 0.0])
        x = np.cross(y_ref, z)
        if np.linalg.norm(x) < 1e-6:
            continue
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        Rw = np.stack([x, y, z])  # rows: camera-1 axes in camera-0 coordinates
        roll = _rotation(np.array([0.0, 0.0, 1.0]), math.radians(rng.uniform(-cfg.max_roll_deg, cfg.max_roll_deg)))
        R = roll @ Rw
        t = -R @ C1
        rot = rotation_angle_deg(R)
        base = float(np.linalg.norm(C1)) / D
        if rot > cfg.max_rotation_deg or not cfg.baseline_range[0] <= base <= cfg.baseline_range[1]:
            continue
        X1 = X0 @ R.T + t
        with np.errstate(divide="ignore", invalid="ignore"):
            p = X1 @ K1.T
            u, v = p[:, 0] / p[:, 2], p[:, 1] / p[:, 2]
        ok = (X1[:, 2] > 1e-6) & (u >= -0.5) & (u <= w1 - 0.5) & (v >= -0.5) & (v <= h1 - 0.5)
        overlap = float(ok.mean())
        if overlap < cfg.min_overlap:
            continue
        return (
            R,
            t,
            {
                "rotation_deg": rot,
                "orbit_deg": float(orbit),
                "baseline_over_depth": base,
                "overlap": overlap,
                "wide": float(wide),
            },
        )
    return None


# ----------------------------------------------------------------------------- rendering


def _zbuffer(
    depth0: np.ndarray, K0: np.ndarray, K1: np.ndarray, R: np.ndarray, t: np.ndarray, size1: tuple[int, int]
) -> np.ndarray:
    """Forward splatting: ``(h1, w1)`` nearest depth (z in camera 1) of camera 0's surface
    points at each view-1 pixel (each point written to the 2 x 2 pixels around its projection);
    inf where nothing lands."""
    h0, w0 = depth0.shape
    w1, h1 = size1
    X1 = (pixel_rays(K0, w0, h0) * depth0[..., None]).reshape(-1, 3) @ R.T + t
    z = X1[:, 2]
    keep = z > 1e-9
    X1, z = X1[keep], z[keep]
    p = X1 @ K1.T
    u, v = p[:, 0] / z, p[:, 1] / z
    zb = np.full(h1 * w1, np.inf)
    fu, fv = np.floor(u), np.floor(v)
    for du in (0, 1):
        for dv in (0, 1):
            iu, iv = fu + du, fv + dv
            ok = (iu >= 0) & (iu < w1) & (iv >= 0) & (iv < h1)
            np.minimum.at(zb, (iv[ok] * w1 + iu[ok]).astype(np.int64), z[ok])
    return zb.reshape(h1, w1)


def _fill_holes(zb: np.ndarray, iterations: int = 6) -> np.ndarray:
    """Close small holes (magnification gaps) of a z-buffer with the nearest depth around them
    (3 x 3 minimum, repeated); large holes stay inf."""
    out = zb.astype(np.float32)
    for _ in range(iterations):
        hole = ~np.isfinite(out)
        if not hole.any():
            break
        filled = cv2.erode(
            np.where(hole, np.float32(np.inf), out),
            np.ones((3, 3), np.uint8),
            borderType=cv2.BORDER_CONSTANT,
            borderValue=float("inf"),
        )
        out = np.where(hole, filled, out)
    return out.astype(np.float64)


def render_view(
    texture: np.ndarray,
    depth0: np.ndarray,
    K0: np.ndarray,
    K1: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    size1: tuple[int, int],
    filler: np.ndarray | None = None,
    refine_steps: int = 4,
    depth_tol: float = 0.01,
) -> dict[str, np.ndarray]:
    """Render camera 1's view of the textured depth map of camera 0 (module docstring, step 4).

    Args:
        texture: ``(H, W)`` or ``(H, W, C)`` image seen by camera 0; it may have another
            resolution than ``depth0`` (it is sampled at ``(p + 0.5) * (W / w0, H / h0) - 0.5``).
        depth0: ``(h0, w0)`` depth (z) in camera 0 of each pixel centre, finite and positive.
        K0, K1: ``(3, 3)`` intrinsics (pixels, OpenCV convention) of view 0 (of ``depth0``'s
            grid) and view 1.
        R, t: ``T_0to1`` (X1 = R X0 + t, t in depth units).
        size1: ``(w1, h1)`` of view 1.
        filler: ``(h1, w1[, C])`` image shown where view 1 sees nothing of view 0 (outside it or
            disoccluded); default: the texture flipped and resized (never flat black).
        refine_steps: fixed-point steps that move each view-1 ray's depth onto the surface.
        depth_tol: relative depth tolerance of the visibility test.

    Returns:
        ``image (h1, w1[, C])`` (texture's dtype), ``map_x, map_y (h1, w1)`` float32: the view-0
        pixel each view-1 pixel shows, ``visible (h1, w1) bool`` (it shows the scene, not
        filler), ``depth1 (h1, w1)`` float64: z in camera 1 of the surface it shows (inf where
        not visible).
    """
    h0, w0 = depth0.shape
    w1, h1 = int(size1[0]), int(size1[1])
    if not (np.isfinite(depth0).all() and (depth0 > 0).all()):
        raise ValueError("depth0: expected finite positive depths")
    zb = _fill_holes(_zbuffer(depth0, K0, K1, R, t, (w1, h1)))
    rays1 = pixel_rays(K1, w1, h1)
    d0 = depth0.astype(np.float32)
    z1 = zb.copy()
    valid = np.isfinite(z1)
    z1[~valid] = 1.0
    K0i = np.linalg.inv(K0)
    for it in range(refine_steps + 1):
        X0 = (rays1 * z1[..., None] - t) @ R  # R^T (X1 - t), row vectors
        with np.errstate(divide="ignore", invalid="ignore"):
            p = X0 @ K0.T
            mx, my = p[..., 0] / p[..., 2], p[..., 1] / p[..., 2]
        inside = valid & (X0[..., 2] > 1e-9) & (mx >= -0.5) & (mx <= w0 - 0.5) & (my >= -0.5) & (my <= h0 - 0.5)
        mxs = np.where(inside, mx, 0.0)
        mys = np.where(inside, my, 0.0)
        ds = _bilinear(d0, mxs, mys).astype(np.float64)
        if it == refine_steps:
            break
        # the surface point seen in view 0 at (mx, my); move the ray's depth to its depth in camera 1
        S0 = np.stack([mxs, mys, np.ones_like(mxs)], -1) @ K0i.T * ds[..., None]
        znew = (S0 @ R.T + t)[..., 2]
        ok = inside & (np.abs(ds - X0[..., 2]) <= 0.2 * ds) & (znew > 1e-9)  # same surface: refine
        z1 = np.where(ok, znew, z1)
    # the depth test, and no stretching across a depth discontinuity of view 0: inverse depth is
    # affine in pixels on a plane, so a pixel whose second difference of 1 / depth exceeds 2 % of
    # it (along x or y) is an edge, and a cell touching an edge pixel shows filler in view 1
    cell = ~cv2.dilate(depth_edges(depth0).astype(np.uint8), np.ones((2, 2), np.uint8), anchor=(0, 0)).astype(bool)
    cx = np.clip(np.floor(mxs), 0, w0 - 1).astype(np.int64)
    cy = np.clip(np.floor(mys), 0, h0 - 1).astype(np.int64)
    visible = inside & (np.abs(X0[..., 2] - ds) <= depth_tol * ds) & cell[cy, cx]
    tex = np.asarray(texture)
    sx, sy = tex.shape[1] / w0, tex.shape[0] / h0
    map_x = ((mxs + 0.5) * sx - 0.5).astype(np.float32)
    map_y = ((mys + 0.5) * sy - 0.5).astype(np.float32)
    img = cv2.remap(tex, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    if filler is None:
        filler = cv2.resize(cv2.flip(tex, -1), (w1, h1), interpolation=cv2.INTER_AREA)
    m = visible if img.ndim == 2 else visible[..., None]
    img = np.where(m, img, filler).astype(tex.dtype)
    depth1 = np.where(visible, z1, np.inf)
    return {
        "image": img,
        "map_x": (mxs).astype(np.float32),
        "map_y": (mys).astype(np.float32),
        "visible": visible,
        "depth1": depth1,
    }


# ----------------------------------------------------------------------------- photometry


def photometric(img: np.ndarray, rng: np.random.Generator, config: RenderedConfig | None = None) -> np.ndarray:
    """Exposure, gamma, per-channel colour gain, blur (with ``blur_prob``), Gaussian noise and JPEG
    (with ``jpeg_prob``) of a uint8 BGR image ``(H, W, 3)``; returns uint8 of the same shape."""
    cfg = config or RenderedConfig()
    x = img.astype(np.float32) / 255.0
    x = x * np.float32(rng.uniform(*cfg.exposure)) * rng.uniform(*cfg.color_gain, size=3).astype(np.float32)
    x = np.clip(x, 0.0, 1.0) ** np.float32(rng.uniform(*cfg.gamma))
    if rng.random() < cfg.blur_prob:
        x = cv2.GaussianBlur(x, (0, 0), float(rng.uniform(*cfg.blur_sigma)))
    sigma = rng.uniform(*cfg.noise_sigma)
    x = x * 255.0
    if sigma > 0:
        x = x + rng.standard_normal(x.shape).astype(np.float32) * np.float32(sigma)
    out = np.clip(np.round(x), 0, 255).astype(np.uint8)
    if rng.random() < cfg.jpeg_prob:
        q = int(rng.integers(cfg.jpeg_quality[0], cfg.jpeg_quality[1] + 1))
        ok, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, q])
        if ok:
            out = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    return out


# ----------------------------------------------------------------------------- labels


def true_correspondences(
    kpts0: np.ndarray,
    kpts1: np.ndarray,
    depth0: np.ndarray,
    depth1: np.ndarray,
    K0: np.ndarray,
    K1: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    size1: tuple[int, int],
    depth_tol: float = 0.02,
) -> dict[str, np.ndarray]:
    """Reproject each view-0 keypoint with its depth (module docstring, step 7).

    Args:
        kpts0, kpts1: ``(N, 2)`` matched pixel keypoints (OpenCV convention).
        depth0: camera 0's depth map ``(h0, w0)``; depth1: view 1's rendered depth ``(h1, w1)``
            (z in camera 1 of the surface each pixel shows, inf where none: ``render_view``).
        K0, K1, R, t: intrinsics and ``T_0to1`` (X1 = R X0 + t, depth units).
        size1: ``(w1, h1)``.
        depth_tol: relative depth tolerance of the occlusion test.

    Returns:
        ``proj1 (N, 2)`` float64: the reprojection in view 1; ``visible (N,) bool``: in front of
        camera 1, inside view 1 and not hidden there; ``reproj_px (N,)`` float64: ``|kpts1 -
        proj1|`` (inf where not visible).
    """
    w1, h1 = size1
    k0 = np.asarray(kpts0, np.float64).reshape(-1, 2)
    k1 = np.asarray(kpts1, np.float64).reshape(-1, 2)
    d = sample_depth(depth0, k0)
    X0 = np.concatenate([k0, np.ones((len(k0), 1))], 1) @ np.linalg.inv(K0).T * d[:, None]
    X1 = X0 @ R.T + t
    with np.errstate(divide="ignore", invalid="ignore"):
        p = X1 @ K1.T
        proj = p[:, :2] / p[:, 2:3]
    front = X1[:, 2] > 1e-9
    inside = front & (proj[:, 0] >= -0.5) & (proj[:, 0] <= w1 - 0.5) & (proj[:, 1] >= -0.5) & (proj[:, 1] <= h1 - 0.5)
    ix = np.clip(np.round(np.where(inside, proj[:, 0], 0)), 0, w1 - 1).astype(np.int64)
    iy = np.clip(np.round(np.where(inside, proj[:, 1], 0)), 0, h1 - 1).astype(np.int64)
    # not hidden: no nearer surface at its pixel (a 3 x 3 neighbourhood allows for a pixel edge)
    best = np.full(len(k0), np.inf)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            yy, xx = np.clip(iy + dy, 0, h1 - 1), np.clip(ix + dx, 0, w1 - 1)
            best = np.minimum(best, np.where(np.isfinite(depth1[yy, xx]), np.abs(depth1[yy, xx] - X1[:, 2]), np.inf))
    visible = inside & (best <= depth_tol * np.abs(X1[:, 2]))
    err = np.where(visible, np.linalg.norm(k1 - proj, axis=1), np.inf)
    return {"proj1": proj, "visible": visible, "reproj_px": err}


# ----------------------------------------------------------------------------- pairs


def _resize_long(img: np.ndarray, long_side: int) -> np.ndarray:
    h, w = img.shape[:2]
    s = long_side / max(h, w)
    size = (max(16, round(w * s)), max(16, round(h * s)))
    interp = cv2.INTER_AREA if s < 1 else cv2.INTER_CUBIC
    return cv2.resize(img, size, interpolation=interp)


def draw_scene(
    rng: np.random.Generator, photo: np.ndarray, config: RenderedConfig | None = None
) -> dict[str, Any] | None:
    """Steps 1-4 of the module docstring for one photo (``(H, W, 3)`` uint8 BGR): returns the
    clean views ``image0, image1`` (before photometry), ``depth0, depth1``, ``K0, K1``, ``R, t``
    (X1 = R X0 + t, depth units), ``visible1`` and the scene / pose info; ``None`` if no pose
    passes the checks."""
    cfg = config or RenderedConfig()
    L0 = int(rng.integers(cfg.size0[0], cfg.size0[1] + 1))
    img0 = _resize_long(photo, L0)
    h0, w0 = img0.shape[:2]
    fov0 = rng.uniform(*cfg.fov_deg)
    K0 = intrinsics(w0, h0, fov0, tuple(rng.uniform(-1, 1, 2) * cfg.principal_point_jitter))
    L1 = round(max(h0, w0) * rng.uniform(*cfg.size1_scale))
    s1 = L1 / max(h0, w0)
    w1, h1 = max(16, round(w0 * s1)), max(16, round(h0 * s1))
    fov1 = fov0 if rng.random() < cfg.same_camera_prob else rng.uniform(*cfg.fov_deg)
    K1 = intrinsics(w1, h1, fov1, tuple(rng.uniform(-1, 1, 2) * cfg.principal_point_jitter))
    depth0, info = random_depth(rng, K0, w0, h0, cfg)
    pose = sample_pose(rng, depth0, K0, K1, (w1, h1), cfg)
    if pose is None:
        return None
    R, t, pinfo = pose
    # texture for view 1: the photo at the larger of the two resolutions (sharper when view 1 zooms in)
    tex = img0 if L1 <= L0 else _resize_long(photo, min(max(photo.shape[:2]), L1))
    flip = int(rng.integers(-1, 2))
    shift = (int(rng.integers(0, w1)), int(rng.integers(0, h1)))
    filler = np.roll(cv2.resize(cv2.flip(tex, flip), (w1, h1), interpolation=cv2.INTER_AREA), shift, axis=(1, 0))
    r = render_view(tex, depth0, K0, K1, R, t, (w1, h1), filler=filler)
    return {
        "image0": img0,
        "image1": r["image"],
        "depth0": depth0,
        "depth1": r["depth1"],
        "visible1": r["visible"],
        "K0": K0,
        "K1": K1,
        "R": R,
        "t": t,
        "size0": (w0, h0),
        "size1": (w1, h1),
        "info": {**{k: v for k, v in info.items() if k != "foreground"}, **pinfo},
    }


def render_pair(
    rng: np.random.Generator,
    photo: np.ndarray,
    config: RenderedConfig | None = None,
    name: str = "",
    return_scene: bool = False,
) -> dict[str, Any] | None:
    """One rendered pair of ``photo`` (module docstring): the sample dict of
    :func:`nacnet.data.sample.make_sample` (pixel ``kpts0/1``, ``K0/1``, unit ``t``, OTM
    ``labels``, ``ratios``, ``mutual``, image sizes) plus ``true_match``, ``visible``,
    ``reproj_px`` and the scene info, and ``kept`` (enough true inliers); ``None`` if no pose
    passed the checks. The rendered views are returned under ``image0`` / ``image1`` (uint8 BGR);
    with ``return_scene``, the :func:`draw_scene` dict (depth maps, unnormalized ``t``) under ``scene``."""
    from nacnet.data.matching import match_images
    from nacnet.data.sample import make_sample

    cfg = config or RenderedConfig()
    sc = draw_scene(rng, photo, cfg)
    if sc is None:
        return None
    v0 = photometric(sc["image0"], rng, cfg)
    v1 = photometric(sc["image1"], rng, cfg)
    m = match_images(v0, v1, cfg.max_keypoints, max_size=None, cache=False)
    tc = true_correspondences(
        m["kpts0"], m["kpts1"], sc["depth0"], sc["depth1"], sc["K0"], sc["K1"], sc["R"], sc["t"], sc["size1"]
    )
    true_match = tc["visible"] & (tc["reproj_px"] <= cfg.true_match_px)
    s = make_sample(
        sc["R"],
        sc["t"],
        kpts0=m["kpts0"],
        kpts1=m["kpts1"],
        K0=sc["K0"],
        K1=sc["K1"],
        name=name,
        ratios=m["ratios"],
        mutual=m["mutual"],
        image_size0=tuple(float(v) for v in sc["size0"]),
        image_size1=tuple(float(v) for v in sc["size1"]),
    )
    tm = torch.from_numpy(true_match)
    if cfg.label_rule == "reprojection":
        s["labels"] = s["labels"] & tm
        s["x_clean"] = torch.where(s["labels"][:, None], s["x_clean"], s["x"])
    n_true = int((s["labels"] & tm).sum())
    s.update(
        true_match=tm,
        visible=torch.from_numpy(tc["visible"]),
        reproj_px=torch.from_numpy(tc["reproj_px"].astype(np.float32)),
        kept=n_true >= cfg.min_true_inliers,
        true_inliers=n_true,
        image0=v0,
        image1=v1,
        **{k: v for k, v in sc["info"].items()},
    )
    if return_scene:
        s["scene"] = sc
    return s


# ----------------------------------------------------------------------------- dataset and cache

# per-pair arrays of a cache entry (the sample's tensors; images are not stored)
_STORED = (
    "kpts0",
    "kpts1",
    "K0",
    "K1",
    "R",
    "t",
    "x",
    "x_clean",
    "labels",
    "ratios",
    "mutual",
    "virtual",
    "image_size0",
    "image_size1",
    "true_match",
    "visible",
    "reproj_px",
)
_INFO = (
    "rotation_deg",
    "orbit_deg",
    "baseline_over_depth",
    "overlap",
    "wide",
    "num_planes",
    "num_foreground",
    "true_inliers",
    "tries",
)


def code_digest() -> str:
    """Digest of the code a rendered pair depends on (this module, the SIFT matcher, the sample
    builder and :mod:`nacnet.geometry`) and of OpenCV's version."""
    import hashlib

    import nacnet

    pkg = Path(nacnet.__file__).resolve().parent
    h = hashlib.blake2b(digest_size=16)
    h.update(cv2.__version__.encode())
    for pattern in ("data/rendered.py", "data/matching.py", "data/sample.py", "geometry/*.py"):
        for f in sorted(pkg.glob(pattern)):
            h.update(str(f.relative_to(pkg)).encode())
            h.update(f.read_bytes())
    return h.hexdigest()


class RenderedPairs(Dataset):
    """``num_pairs`` rendered pairs from ``photos``; item ``i`` is drawn from ``(seed, i)`` alone
    (photo, scene, pose, photometry), so it is identical in every worker, run and resume.

    Items are sample dicts (module docstring) named ``"rendered/{seed}-{i}/{photo stem}"``. With
    ``cache`` (default), a pair is rendered once and stored as ``<cache root>/rendered/<key>/
    <i>.npz`` (atomic write), the key hashing the config, the seed, the photo list (paths and
    sizes) and :func:`code_digest`; :meth:`fill` renders every missing item (resumable).

    Args:
        photos: image paths (e.g. :func:`select_photos`).
        config: :class:`RenderedConfig` or a mapping of its fields.
        num_pairs: items of the set.
        seed: the set's seed.
        cache: read / write the disk cache.
        cache_dir: cache root (default ``$NACNET_CACHE`` or ``~/.cache/nacnet``).
    """

    def __init__(
        self,
        photos: Sequence[str | os.PathLike],
        config: RenderedConfig | Mapping[str, Any] | None = None,
        num_pairs: int = 1000,
        seed: int = 0,
        cache: bool = True,
        cache_dir: str | os.PathLike | None = None,
    ) -> None:
        if config is None or isinstance(config, Mapping):
            config = RenderedConfig.from_dict(config)
        if not isinstance(config, RenderedConfig):
            raise ValueError(f"config: expected a RenderedConfig or a mapping, got {type(config).__name__}")  # noqa: TRY004
        if isinstance(num_pairs, bool) or not isinstance(num_pairs, (int, np.integer)) or num_pairs < 0:
            raise ValueError(f"num_pairs: expected a non-negative integer, got {num_pairs!r}")
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"seed: expected a non-negative integer, got {seed!r}")
        self.photos = [Path(p) for p in photos]
        if not self.photos:
            raise ValueError("photos: expected at least one image path")
        missing = [str(p) for p in self.photos if not p.is_file()]
        if missing:
            raise FileNotFoundError(f"{len(missing)} photo(s) not found: {', '.join(missing[:3])}")
        self.config, self.num_pairs, self.seed, self.cache = config, int(num_pairs), int(seed), bool(cache)
        self.cache_dir = cache_dir
        self._folder: Path | None = None

    def __len__(self) -> int:
        return self.num_pairs

    @property
    def folder(self) -> Path:
        """The cache folder of this set's pairs."""
        if self._folder is None:
            from nacnet.data.cache import cache_root, hash_key

            photos = [(str(p.resolve()), p.stat().st_size) for p in self.photos]
            key = hash_key(_CACHE_VERSION, code_digest(), sorted(self.config.to_dict().items()), self.seed, photos)
            self._folder = cache_root(self.cache_dir) / _CACHE_NAMESPACE / key
        return self._folder

    def _index(self, i: int) -> int:
        if isinstance(i, bool) or not isinstance(i, (int, np.integer)):
            raise TypeError(f"RenderedPairs indices must be integers, got {type(i).__name__}")
        i = int(i)
        if i < 0:
            i += self.num_pairs
        if not 0 <= i < self.num_pairs:
            raise IndexError(f"index {i} out of range for {self.num_pairs} rendered pairs")
        return i

    def render(self, i: int, keep_images: bool = False) -> dict[str, Any]:
        """Render item ``i`` (no cache): up to ``max_tries`` draws of ``default_rng([seed, i, try])``
        until one is kept."""
        i = self._index(i)
        last = None
        for k in range(self.config.max_tries):
            rng = np.random.default_rng([self.seed, i, k])
            photo = self.photos[int(rng.integers(len(self.photos)))]
            s = render_pair(
                rng,
                read_photo(photo),
                self.config,
                name=f"rendered/{self.seed}-{i}/{photo.parent.parent.name}-{photo.stem}",
            )
            if s is None:
                continue
            s["tries"], s["photo"] = k + 1, str(photo)
            last = s
            if s["kept"]:
                break
        if last is None:
            raise RuntimeError(
                f"rendered item {i}: no pose passed the checks in {self.config.max_tries} draws "
                "(loosen min_overlap / baseline_range)"
            )
        if not keep_images:
            last.pop("image0", None)
            last.pop("image1", None)
        return last

    def __getitem__(self, i: int) -> dict[str, Any]:
        i = self._index(i)
        if self.cache:
            hit = self._load(i)
            if hit is not None:
                return hit
        s = self.render(i)
        if self.cache:
            self._save(i, s)
        return s

    def _path(self, i: int) -> Path:
        return self.folder / f"{i:07d}.npz"

    def _save(self, i: int, s: Mapping[str, Any]) -> None:
        from nacnet.data.cache import save_npz

        arrays = {k: (s[k].numpy() if torch.is_tensor(s[k]) else np.asarray(s[k])) for k in _STORED}
        arrays.update({k: np.asarray(float(s[k])) for k in _INFO})
        arrays.update(
            kept=np.asarray(bool(s["kept"])),
            name=np.asarray(str(s["name"])),
            photo=np.asarray(str(s["photo"])),
            kind=np.asarray(str(s["kind"])),
        )
        try:
            self._path(i).parent.mkdir(parents=True, exist_ok=True)
            save_npz(self._path(i), arrays)
        except OSError:  # a read-only or full cache only costs the next run the time
            pass

    def _load(self, i: int) -> dict[str, Any] | None:
        from nacnet.data.cache import load_npz

        z = load_npz(self._path(i))
        if z is None or not set(_STORED) <= set(z):
            return None
        out: dict[str, Any] = {}
        for k in _STORED:
            v = torch.from_numpy(np.ascontiguousarray(z[k]))
            out[k] = v
        from nacnet.geometry import essential_from_pose

        out["E"] = essential_from_pose(out["R"][None], out["t"][None])[0]
        for k in _INFO:
            out[k] = float(z[k])
        out.update(kept=bool(z["kept"]), name=str(z["name"]), photo=str(z["photo"]), kind=str(z["kind"]))
        return out

    def cached(self, i: int) -> bool:
        """Whether item ``i`` is in the disk cache."""
        return self._path(self._index(i)).is_file()

    def fill(self, progress: bool = True, indices: Sequence[int] | None = None) -> int:
        """Render (and cache) every item not yet cached (tqdm progress); returns how many were
        rendered. Resumable: an interrupted fill keeps what it wrote."""
        if not self.cache:
            raise ValueError("fill needs the disk cache (cache=True)")
        from tqdm import tqdm

        todo = [i for i in (indices if indices is not None else range(self.num_pairs)) if not self.cached(i)]
        for i in tqdm(todo, desc="rendering pairs", unit="pair", disable=not progress):
            self._save(i, self.render(i))
        return len(todo)


def build_rendered_source(src: Mapping[str, Any], data_root: str) -> RenderedPairs:
    """The :class:`RenderedPairs` of a resolved ``type: rendered`` source config (keys of
    :data:`nacnet.config.SOURCE_SCHEMAS` ``["rendered"]``); ``root`` null: ``data_root``;
    ``exclude`` null: the :data:`VALIDATION_SCENES` found under the root."""
    root = os.path.expanduser(str(src.get("root") or data_root))
    exclude = src.get("exclude")
    if exclude is None:  # the validation scenes never serve as textures
        found = list_photo_sets(root)
        exclude = [n for n in VALIDATION_SCENES if n in found]
    photos = select_photos(root, src.get("sets") or (), exclude)
    return RenderedPairs(
        photos,
        RenderedConfig.from_dict(src.get("config") or {}),
        num_pairs=src["num_pairs"],
        seed=src["seed"],
        cache=src.get("disk_cache", True),
        cache_dir=src.get("cache_dir"),
    )


# validation scenes of the project's protocol (nacnet/configs/cpu-campaign.yaml and the photo
# sets of the model card's validation, nacnet/weights/nacnet-cpu-v5.md): never used as textures
# by default
VALIDATION_SCENES = (
    "strecha_castlep30",
    "middlebury_dino",
    "sceaux_castle",
    "bundler_kermit",
    "hloc_sacre_coeur",
    "vggsfm_british_museum",
    "vggsfm_kitchen",
)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m nacnet.data.rendered``: fill the cache of a rendered set."""
    p = argparse.ArgumentParser(
        prog="python -m nacnet.data.rendered", description="Render pairs from photos into the disk cache (resumable)."
    )
    p.add_argument(
        "--root",
        default=os.environ.get("NACNET_SHARED_DATA", "../shared/data"),
        help="data root (set folders with images/, photos/<name>/images)",
    )
    p.add_argument("--sets", nargs="*", default=[], help="photo sets (default: all found)")
    p.add_argument(
        "--exclude",
        nargs="*",
        default=None,
        help="sets left out (default: the validation scenes found under --root, VALIDATION_SCENES)",
    )
    p.add_argument("--num-pairs", type=int, default=1000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--start", type=int, default=0, help="first item to render")
    p.add_argument("--stop", type=int, default=None, help="one past the last item (default: num-pairs)")
    p.add_argument("--config", default=None, help="YAML file of RenderedConfig fields")
    p.add_argument("--cache-dir", default=None)
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    conf = None
    if a.config:
        import yaml

        conf = yaml.safe_load(Path(a.config).read_text()) or {}
    ds = build_rendered_source(
        {
            "root": a.root,
            "sets": a.sets,
            "exclude": a.exclude,
            "config": conf,
            "num_pairs": a.num_pairs,
            "seed": a.seed,
            "cache_dir": a.cache_dir,
        },
        a.root,
    )
    stop = a.num_pairs if a.stop is None else min(a.stop, a.num_pairs)
    n = ds.fill(progress=not a.no_progress, indices=range(a.start, stop))
    print(f"rendered {n} pair(s) into {ds.folder}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
