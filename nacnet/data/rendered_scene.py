"""Rendered pairs, steps 1-3 (:mod:`nacnet.data.rendered`): the config, the photos, camera 0's
depth map and camera 1's pose.

:class:`RenderedConfig` is the distribution of rendered pairs; the photos are found by
:func:`list_photo_sets` / :func:`select_photos`; :func:`random_depth` draws the depth map of
camera 0 (planes, a smooth field, foreground pieces; depths in units of the look-at distance) and
:func:`sample_pose` camera 1 (``X1 = R X0 + t``, checked for baseline, rotation and overlap).
Pixels follow OpenCV (integer coordinates at pixel centres). Every draw uses only the NumPy
``Generator`` passed in. All names are re-exported by :mod:`nacnet.data.rendered`.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from nacnet.data.synthetic import _rotation as _unit_rotation
from nacnet.data.synthetic_config import DictConfig, _int_range, _prob, _range, _scalar, _set

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")
LABEL_RULES = ("epipolar", "reprojection")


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
