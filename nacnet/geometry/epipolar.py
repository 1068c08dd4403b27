"""Essential matrices and epipolar distances.

Convention: ``x = (p, q, p~, q~)`` holds a view-0 point ``(p, q)`` and a view-1 point
``(p~, q~)`` in normalized camera coordinates; ``E`` satisfies ``x1^T E x0 = 0`` with
``x0 = (p, q, 1)``, ``x1 = (p~, q~, 1)``; for the pose ``T_0to1`` (X1 = R X0 + t), E = [t]x R.
"""

from __future__ import annotations

import torch

from nacnet.geometry._checks import check_batch, check_points, check_tensor


def skew(v: torch.Tensor) -> torch.Tensor:
    """Cross-product matrix ``[v]x`` of ``v (..., 3)``: ``[v]x w = v x w``. Returns ``(..., 3, 3)``."""
    check_tensor(v, "v", (3,))
    z = torch.zeros_like(v[..., 0])
    return torch.stack(
        [
            torch.stack([z, -v[..., 2], v[..., 1]], -1),
            torch.stack([v[..., 2], z, -v[..., 0]], -1),
            torch.stack([-v[..., 1], v[..., 0], z], -1),
        ],
        dim=-2,
    )


def essential_from_pose(R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """``E = [t]x R`` scaled to unit Frobenius norm.

    Args:
        R: ``(..., 3, 3)`` rotation of ``T_0to1`` (X1 = R X0 + t).
        t: ``(..., 3)`` translation of ``T_0to1`` (any non-zero length).
    Returns:
        ``(..., 3, 3)`` essential matrix with ``x1^T E x0 = 0``.
    """
    check_tensor(R, "R", (3, 3))
    check_tensor(t, "t", (3,))
    E = skew(t) @ R.to(t.dtype)
    return E / torch.linalg.matrix_norm(E, keepdim=True).clamp_min(torch.finfo(E.dtype).tiny)


def _lines(E: torch.Tensor, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Epipolar lines and algebraic residuals for ``x (..., N, 4)`` and ``E (..., 3, 3)``.

    Returns ``l1 = E x0`` (line in view 1), ``l0 = E^T x1`` (line in view 0), both ``(..., N, 3)``,
    and the residual ``x1^T E x0`` ``(..., N)``.
    """
    check_points(x, "x", 4)
    check_tensor(E, "E", (3, 3))
    check_batch(x, E, "x", "E", 2, 2)
    E = E.to(x.dtype)
    ones = torch.ones_like(x[..., :1])
    x0 = torch.cat([x[..., :2], ones], -1)
    x1 = torch.cat([x[..., 2:], ones], -1)
    l1 = x0 @ E.transpose(-1, -2)  # (E x0)^T per row
    l0 = x1 @ E  # (E^T x1)^T per row
    r = (x1 * l1).sum(-1)
    return l1, l0, r


def epipolar_residual(E: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """Algebraic epipolar residual ``x1^T E x0`` for ``x (..., N, 4)``, ``E (..., 3, 3)`` -> ``(..., N)``."""
    return _lines(E, x)[2]


def symmetric_epipolar_distance(E: torch.Tensor, x: torch.Tensor, eps: float = 1e-15) -> torch.Tensor:
    """Squared symmetric epipolar distance (the lineage's geometric loss and label quantity).

    ``d = (x1^T E x0)^2 (1 / |(E^T x1)_{1,2}|^2 + 1 / |(E x0)_{1,2}|^2)``, i.e. the sum of the
    squared distances (normalized units) of each point to the epipolar line of its match.

    Args:
        E: ``(..., 3, 3)``; x: ``(..., N, 4)`` normalized matches.
    Returns:
        ``(..., N)`` squared distances.
    """
    l1, l0, r = _lines(E, x)
    return r**2 * (1.0 / (l0[..., :2].square().sum(-1) + eps) + 1.0 / (l1[..., :2].square().sum(-1) + eps))


def sampson_distance(E: torch.Tensor, x: torch.Tensor, eps: float = 1e-15) -> torch.Tensor:
    """Squared Sampson distance ``(x1^T E x0)^2 / (|(E x0)_{1,2}|^2 + |(E^T x1)_{1,2}|^2)``.

    First-order approximation of the squared reprojection error of the optimal correction.
    Args:
        E: ``(..., 3, 3)``; x: ``(..., N, 4)`` normalized matches.
    Returns:
        ``(..., N)`` squared distances (normalized units).
    """
    l1, l0, r = _lines(E, x)
    return r**2 / (l1[..., :2].square().sum(-1) + l0[..., :2].square().sum(-1) + eps)
