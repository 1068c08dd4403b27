"""Tiny matplotlib helpers: an image pair side by side with its matches and epipolar lines.

As the paper's figures: inliers green, outliers red; for a few inliers, the epipolar line of
each point drawn in the other image (one colour per match). Uses matplotlib's object API with the
Agg canvas (no pyplot, no global backend switch). Images larger than ``max_size`` are shown
downscaled; coordinates are always given in original pixels (OpenCV convention, integer
coordinates at pixel centres).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from nacnet.io import atomic_path

ImageLike = Any  # a file path or an (H, W[, C]) array

INLIER_COLOR = (0.1, 0.8, 0.1)
OUTLIER_COLOR = (0.9, 0.1, 0.1)


def load_rgb(image: ImageLike) -> np.ndarray:
    """An image as ``(H, W, 3)`` uint8 RGB for display: a path (any format OpenCV reads, 8/16 bit,
    gray, colour, with alpha) or an array in RGB(A) order (see :func:`to_rgb`)."""
    if isinstance(image, (str, os.PathLike)):
        path = Path(image)
        if not path.is_file():
            raise FileNotFoundError(f"image not found: {path}")
        img = cv2.imdecode(np.fromfile(str(path), dtype=np.uint8), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise ValueError(f"could not decode image: {path}")
        return to_rgb(img, "bgr")
    if isinstance(image, np.ndarray):
        return to_rgb(image, "rgb")
    raise ValueError(f"image: expected a file path or a numpy array, got {type(image).__name__}")


def to_rgb(img: np.ndarray, order: str = "rgb") -> np.ndarray:
    """Gray / RGB / RGBA (or BGR(A) with ``order="bgr"``) of dtype uint8, uint16 or float in
    [0, 1] -> ``(H, W, 3)`` uint8 RGB."""
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[..., 0]
    if img.ndim not in (2, 3) or (img.ndim == 3 and img.shape[2] not in (3, 4)) or 0 in img.shape[:2]:
        raise ValueError(f"image: expected (H, W), (H, W, 3) or (H, W, 4), got shape {img.shape}")
    if img.dtype == np.uint16:
        img = (img.astype(np.float32) / 257.0).round().astype(np.uint8)
    elif np.issubdtype(img.dtype, np.floating):
        img = (np.clip(np.nan_to_num(img.astype(np.float32)), 0.0, 1.0) * 255.0).round().astype(np.uint8)
    elif img.dtype != np.uint8:
        raise ValueError(f"image: unsupported dtype {img.dtype}")
    if img.ndim == 2:
        return np.repeat(img[..., None], 3, axis=2)
    img = img[..., :3]
    return np.ascontiguousarray(img[..., ::-1] if order == "bgr" else img)


def _clip_line(line: np.ndarray, w: int, h: int) -> np.ndarray | None:
    """End points ``(2, 2)`` of ``a u + b v + c = 0`` inside ``[-0.5, w - 0.5] x [-0.5, h - 0.5]``."""
    a, b, c = line
    lo_u, hi_u, lo_v, hi_v = -0.5, w - 0.5, -0.5, h - 0.5
    pts = []
    if abs(b) > 1e-12:
        for u in (lo_u, hi_u):
            v = -(a * u + c) / b
            if lo_v - 1e-9 <= v <= hi_v + 1e-9:
                pts.append((u, v))
    if abs(a) > 1e-12:
        for v in (lo_v, hi_v):
            u = -(b * v + c) / a
            if lo_u - 1e-9 <= u <= hi_u + 1e-9:
                pts.append((u, v))
    if len(pts) < 2:
        return None
    pts_a = np.array(pts)
    d = ((pts_a[:, None] - pts_a[None]) ** 2).sum(-1)
    i, j = np.unravel_index(np.argmax(d), d.shape)
    return pts_a[[i, j]]


def fundamental_from_essential(E: np.ndarray, K0: np.ndarray, K1: np.ndarray) -> np.ndarray:
    """``F = K1^-T E K0^-1``: ``u1^T F u0 = 0`` for pixel points (homogeneous)."""
    return np.linalg.inv(K1).T @ E @ np.linalg.inv(K0)


def plot_pair(
    img0: ImageLike,
    img1: ImageLike,
    kpts0: np.ndarray,
    kpts1: np.ndarray,
    inliers: np.ndarray,
    *,
    E: np.ndarray | None = None,
    K0: np.ndarray | None = None,
    K1: np.ndarray | None = None,
    num_epilines: int = 6,
    title: str | None = None,
    max_size: int = 1600,
    max_outliers: int = 1000,
    seed: int = 0,
):
    """Figure of a pair side by side: matches (inliers green, outliers red) and epipolar lines.

    Args:
        img0, img1: file paths or arrays (arrays in RGB order).
        kpts0, kpts1: ``(N, 2)`` pixel keypoints of the original images.
        inliers: ``(N,)`` bool.
        E, K0, K1: essential matrix (``x1^T E x0 = 0``) and intrinsics; when all given, the
            epipolar lines of ``num_epilines`` inliers (seeded choice) are drawn in both images.
        title: figure title.
        max_size: long side (px) of the displayed images.
        max_outliers: at most this many outliers are drawn (seeded choice), to keep it legible.
    Returns:
        a ``matplotlib.figure.Figure`` (Agg canvas); save it with :func:`save_figure`.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.collections import LineCollection
    from matplotlib.figure import Figure

    im0, im1 = load_rgb(img0), load_rgb(img1)
    k0 = np.asarray(kpts0, dtype=np.float64).reshape(-1, 2)
    k1 = np.asarray(kpts1, dtype=np.float64).reshape(-1, 2)
    inl = np.asarray(inliers, dtype=bool).reshape(-1)
    if not (len(k0) == len(k1) == len(inl)):
        raise ValueError(f"kpts0, kpts1, inliers: lengths differ ({len(k0)}, {len(k1)}, {len(inl)})")
    (h0, w0), (h1, w1) = im0.shape[:2], im1.shape[:2]
    s = min(1.0, max_size / max(h0, w0, h1, w1))
    if s < 1.0:
        im0 = cv2.resize(im0, (max(1, round(w0 * s)), max(1, round(h0 * s))), interpolation=cv2.INTER_AREA)
        im1 = cv2.resize(im1, (max(1, round(w1 * s)), max(1, round(h1 * s))), interpolation=cv2.INTER_AREA)
    gap = max(4, int(0.02 * max(im0.shape[1], im1.shape[1])))
    H = max(im0.shape[0], im1.shape[0])
    W = im0.shape[1] + gap + im1.shape[1]
    canvas = np.full((H, W, 3), 255, np.uint8)
    canvas[: im0.shape[0], : im0.shape[1]] = im0
    off = im0.shape[1] + gap
    canvas[: im1.shape[0], off : off + im1.shape[1]] = im1

    def disp0(p: np.ndarray) -> np.ndarray:  # original pixels -> canvas (pixel-centre convention)
        return (p + 0.5) * (im0.shape[1] / w0, im0.shape[0] / h0) - 0.5

    def disp1(p: np.ndarray) -> np.ndarray:
        return (p + 0.5) * (im1.shape[1] / w1, im1.shape[0] / h1) - 0.5 + (off, 0)

    dpi = 100
    fig = Figure(figsize=(W / dpi * 1.0, H / dpi * 1.0 + (0.4 if title else 0.0)), dpi=dpi)
    FigureCanvasAgg(fig)
    ax = fig.add_axes((0, 0, 1, H / (H + (40 if title else 0))))
    ax.imshow(canvas, interpolation="bilinear")
    ax.set_xlim(-0.5, W - 0.5)
    ax.set_ylim(H - 0.5, -0.5)
    ax.axis("off")
    rng = np.random.default_rng(seed)
    out_idx = np.flatnonzero(~inl)
    if len(out_idx) > max_outliers:
        out_idx = np.sort(rng.choice(out_idx, max_outliers, replace=False))
    lw = max(0.4, min(1.2, 600.0 / max(1, len(k0))))
    for idx, color, alpha in ((out_idx, OUTLIER_COLOR, 0.45), (np.flatnonzero(inl), INLIER_COLOR, 0.8)):
        if len(idx):
            segs = np.stack([disp0(k0[idx]), disp1(k1[idx])], axis=1)
            ax.add_collection(LineCollection(segs, colors=[color], linewidths=lw, alpha=alpha))
            ax.scatter(segs[:, 0, 0], segs[:, 0, 1], s=2, c=[color], linewidths=0)
            ax.scatter(segs[:, 1, 0], segs[:, 1, 1], s=2, c=[color], linewidths=0)
    if E is not None and K0 is not None and K1 is not None and num_epilines > 0 and inl.any():
        F = fundamental_from_essential(
            np.asarray(E, np.float64), np.asarray(K0, np.float64), np.asarray(K1, np.float64)
        )
        pick = np.flatnonzero(inl)
        pick = np.sort(rng.choice(pick, min(num_epilines, len(pick)), replace=False))
        from matplotlib import patheffects

        outline = [patheffects.withStroke(linewidth=3.5, foreground="black")]
        colors = [
            (0.12, 0.47, 0.71),
            (1.0, 0.5, 0.05),
            (0.58, 0.4, 0.74),
            (0.09, 0.75, 0.81),
            (0.89, 0.47, 0.76),
            (0.74, 0.74, 0.13),
            (0.55, 0.34, 0.29),
            (0.5, 0.5, 0.5),
        ]
        for j, i in enumerate(pick):
            c = colors[j % len(colors)]
            u0 = np.array([k0[i, 0], k0[i, 1], 1.0])
            u1 = np.array([k1[i, 0], k1[i, 1], 1.0])
            for line, (w, h), disp, pt in ((F @ u0, (w1, h1), disp1, k1[i]), (F.T @ u1, (w0, h0), disp0, k0[i])):
                seg = _clip_line(line, w, h)
                if seg is not None:
                    d = disp(seg)
                    ax.plot(d[:, 0], d[:, 1], color=c, linewidth=2.0, zorder=5, path_effects=outline)
                p = disp(pt[None])[0]
                ax.scatter(
                    [p[0]],
                    [p[1]],
                    s=60,
                    facecolors="none",
                    edgecolors=[c],
                    linewidths=2.0,
                    zorder=6,
                    path_effects=outline,
                )
    if title:
        fig.suptitle(title, fontsize=10, y=1.0 - 0.5 * (40 / (H + 40)), va="center")
    return fig


def save_figure(fig: Any, path: str | os.PathLike) -> Path:
    """Save a figure atomically (temp file in the same folder, then rename); format from the suffix."""
    p = Path(path)
    fmt = p.suffix.lstrip(".").lower() or "png"
    if p.parent and not p.parent.exists():
        p.parent.mkdir(parents=True, exist_ok=True)
    if p.is_dir():
        raise IsADirectoryError(f"expected an image file name, got a directory: {p}")
    with atomic_path(p) as tmp:
        fig.savefig(tmp, format=fmt)
    return p


def save_pair_figure(path: str | os.PathLike, *args: Any, **kwargs: Any) -> Path:
    """:func:`plot_pair` then :func:`save_figure` to ``path`` (PNG unless the suffix says otherwise)."""
    return save_figure(plot_pair(*args, **kwargs), path)
