"""Pixel <-> normalized camera coordinates."""

from __future__ import annotations

import torch

from nacnet.geometry._checks import check_batch, check_points, check_tensor


def to_normalized(kpts: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Pixel keypoints to normalized camera coordinates: ``x = K^-1 [u, v, 1]``.

    Args:
        kpts: ``(..., N, 2)`` pixel coordinates (OpenCV convention: integer coordinates at pixel
            centres).
        K: ``(..., 3, 3)`` intrinsics in pixels (upper triangular, ``K[2, 2] = 1``; skew allowed).
    Returns:
        ``(..., N, 2)`` normalized coordinates (pixel minus principal point, over focal length).
    """
    check_points(kpts, "kpts", 2)
    check_tensor(K, "K", (3, 3))
    check_batch(kpts, K, "kpts", "K", 2, 2)
    K = K.to(kpts.dtype)
    fx, fy = K[..., 0, 0, None], K[..., 1, 1, None]
    s, cx, cy = K[..., 0, 1, None], K[..., 0, 2, None], K[..., 1, 2, None]
    y = (kpts[..., 1] - cy) / fy
    x = (kpts[..., 0] - cx - s * y) / fx
    return torch.stack([x, y], dim=-1)


def to_pixels(x: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Normalized camera coordinates to pixels: ``[u, v] = (K [x, y, 1])[:2]``.

    Args:
        x: ``(..., N, 2)`` normalized coordinates.
        K: ``(..., 3, 3)`` intrinsics in pixels.
    Returns:
        ``(..., N, 2)`` pixel coordinates.
    """
    check_points(x, "x", 2)
    check_tensor(K, "K", (3, 3))
    check_batch(x, K, "x", "K", 2, 2)
    K = K.to(x.dtype)
    fx, fy = K[..., 0, 0, None], K[..., 1, 1, None]
    s, cx, cy = K[..., 0, 1, None], K[..., 0, 2, None], K[..., 1, 2, None]
    u = fx * x[..., 0] + s * x[..., 1] + cx
    v = fy * x[..., 1] + cy
    return torch.stack([u, v], dim=-1)
