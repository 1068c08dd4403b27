"""Rendered pairs, steps 4, 5 and 7 (:mod:`nacnet.data.rendered`): view 1 rendered from camera 0's
depth and texture, the photometry of a view, and the true correspondences of matched keypoints.

:func:`render_view` splats camera 0's depth into a z-buffer of view 1 and warps the texture
back (hidden or outside surface points show filler texture); :func:`photometric` changes
exposure, gamma, colour, blur, noise and JPEG; :func:`true_correspondences` reprojects view-0
keypoints with their depth (visibility and reprojection distance in px); :func:`draw_scene`
chains steps 1-4 for one photo. Images are ``(H, W, 3)`` uint8 BGR, pixels in the OpenCV
convention, ``X1 = R X0 + t`` in depth units. All names are re-exported by :mod:`nacnet.data.rendered`.
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np

from nacnet.data.rendered_scene import (
    RenderedConfig,
    _bilinear,
    depth_edges,
    intrinsics,
    pixel_rays,
    random_depth,
    sample_depth,
    sample_pose,
)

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
