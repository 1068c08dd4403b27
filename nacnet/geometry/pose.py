"""Relative pose from an essential matrix, and pose errors."""

from __future__ import annotations

import torch

from nacnet.geometry._checks import broadcast_shapes, check_batch, check_points, check_tensor

_W = ((0.0, 1.0, 0.0), (-1.0, 0.0, 0.0), (0.0, 0.0, 1.0))


def decompose_essential(E: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The two rotations and the translation direction of ``E (..., 3, 3)``, as
    ``cv2.decomposeEssentialMat``: ``R1 = U W V^T``, ``R2 = U W^T V^T``, ``t = U[:, 2]``.
    Returns ``R1, R2 (..., 3, 3)`` and ``t (..., 3)`` (unit)."""
    check_tensor(E, "E", (3, 3))
    U, _, Vh = torch.linalg.svd(E)
    U = U * torch.where(torch.linalg.det(U) < 0, -1.0, 1.0).to(U.dtype)[..., None, None]
    Vh = Vh * torch.where(torch.linalg.det(Vh) < 0, -1.0, 1.0).to(Vh.dtype)[..., None, None]
    W = torch.tensor(_W, dtype=E.dtype, device=E.device)
    return U @ W @ Vh, U @ W.T @ Vh, U[..., :, 2]


def triangulate_dlt_depths(x: torch.Tensor, R: torch.Tensor, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Depths in both views of the linear (DLT) triangulation, as ``cv2.triangulatePoints``.

    For each match the homogeneous point X minimizes ``|A X|`` (``|X| = 1``) with the four rows
    ``p P0_3 - P0_1, q P0_3 - P0_2, p~ P1_3 - P1_1, q~ P1_3 - P1_2`` of ``P0 = [I|0]``,
    ``P1 = [R|t]`` (smallest eigenvector of ``A^T A``, batched). Unlike the least-squares depths
    of :func:`nacnet.geometry.triangulate_depths`, this matches OpenCV also on outliers.

    Args:
        x: ``(..., N, 4)`` normalized matches; R: ``(..., 3, 3)``; t: ``(..., 3)``.
    Returns:
        ``z0, z1 (..., N)``: depths ``Z / W`` in view 0 and ``(P1 X)_3 / W`` in view 1.
    """
    P1 = torch.cat([R, t.unsqueeze(-1)], -1).unsqueeze(-3)  # (..., 1, 3, 4)
    P0 = torch.eye(3, 4, dtype=x.dtype, device=x.device)
    p, q, pt, qt = (v.unsqueeze(-1) for v in x.unbind(-1))  # (..., N, 1)
    r = [p * P0[2] - P0[0], q * P0[2] - P0[1], pt * P1[..., 2, :] - P1[..., 0, :], qt * P1[..., 2, :] - P1[..., 1, :]]
    shape = broadcast_shapes(*(v.shape for v in r))
    rows = torch.stack([v.expand(shape) for v in r], dim=-2)  # (..., N, 4, 4)
    M = rows.transpose(-1, -2) @ rows
    X = torch.linalg.eigh(M)[1][..., :, 0]  # (..., N, 4)
    w = X[..., 3]
    z0 = X[..., 2] / w
    z1 = ((P1[..., 2, :3] * X[..., :3]).sum(-1) + P1[..., 2, 3] * w) / w
    return z0, z1


def pose_from_essential(
    E: torch.Tensor,
    x: torch.Tensor,
    mask: torch.Tensor | None = None,
    max_depth: float = 50.0,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Cheirality-checked relative pose from E, as ``cv2.recoverPose(E, x0, x1)``.

    The four ``(R, t)`` candidates of E are scored by the number of (masked) matches that
    triangulate (linear DLT, as OpenCV) in front of both cameras, closer than ``max_depth`` (in
    units of |t| = 1, the OpenCV default 50); the first best candidate in OpenCV's order wins.

    Args:
        E: ``(B, 3, 3)`` essential matrix (``x1^T E x0 = 0``); need not be exactly essential.
        x: ``(B, N, 4)`` normalized matches.
        mask: ``(B, N)`` bool, matches to use (e.g. predicted inliers); all if None.
        max_depth: depth limit of the cheirality test.
    Returns:
        ``R (B, 3, 3)``, ``t (B, 3)`` unit (``T_0to1``: X1 = R X0 + t), ``good (B, N)`` bool
        (matches passing the cheirality test of the chosen pose), ``num_good (B,)``.
    """
    check_points(x, "x", 4)
    check_tensor(E, "E", (3, 3))
    check_batch(x, E, "x", "E", 2, 2)
    if mask is None:
        mask = torch.ones(x.shape[:-1], dtype=torch.bool, device=x.device)
    elif mask.shape != x.shape[:-1]:
        raise ValueError(f"mask: expected shape {tuple(x.shape[:-1])}, got {tuple(mask.shape)}")
    dtype = x.dtype
    E64, x64 = E.double(), x.double()
    finite = torch.isfinite(E64).all(-1).all(-1)
    E64 = torch.where(finite[..., None, None], E64, torch.eye(3, dtype=E64.dtype, device=E64.device))
    R1, R2, t = decompose_essential(E64)
    Rs = torch.stack([R1, R2, R1, R2], -3)  # (..., 4, 3, 3)
    ts = torch.stack([t, t, -t, -t], -2)  # (..., 4, 3)
    # Only (R1, t) and (R2, t) are triangulated: the DLT rows of [R | -t] applied to (X, -w) equal
    # those of [R | t] applied to (X, w), so the -t candidates' solution is (X, -w) and both of
    # their depths are exactly the negated ones (half the batched 4x4 eigen-solves).
    z0, z1 = triangulate_dlt_depths(x64.unsqueeze(-3), Rs[..., :2, :, :], ts[..., :2, :])  # (..., 2, N)
    z0, z1 = torch.cat([z0, -z0], -2), torch.cat([z1, -z1], -2)  # (..., 4, N)
    good = (z0 > 0) & (z0 < max_depth) & (z1 > 0) & (z1 < max_depth) & mask.unsqueeze(-2)
    counts = good.sum(-1)  # (..., 4)
    best = counts.argmax(-1)  # first maximum, as OpenCV
    R = torch.gather(Rs, -3, best[..., None, None, None].expand(*best.shape, 1, 3, 3)).squeeze(-3)
    tb = torch.gather(ts, -2, best[..., None, None].expand(*best.shape, 1, 3)).squeeze(-2)
    g = torch.gather(good, -2, best[..., None, None].expand(*best.shape, 1, good.shape[-1])).squeeze(-2)
    nan = float("nan")
    R = torch.where(finite[..., None, None], R, torch.full_like(R, nan))
    tb = torch.where(finite[..., None], tb, torch.full_like(tb, nan))
    g = g & finite[..., None]
    return R.to(dtype), tb.to(dtype), g, g.sum(-1)


def rotation_angle(R: torch.Tensor) -> torch.Tensor:
    """Rotation angle in degrees of ``R (..., 3, 3)``, accurate near 0 and 180 degrees."""
    check_tensor(R, "R", (3, 3))
    tr = R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2]
    s = torch.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    return torch.rad2deg(torch.atan2(0.5 * s.norm(dim=-1), 0.5 * (tr - 1.0)))


def pose_errors(
    R: torch.Tensor, t: torch.Tensor, R_gt: torch.Tensor, t_gt: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Rotation and translation errors in degrees (the lineage's definitions).

    ``err_R`` = angle of ``R R_gt^T`` in [0, 180]; ``err_t`` = angle between the translation
    directions folded to [0, 90] (the sign of t is not observable from E). Non-finite estimates
    get the failure values 180 and 90.

    Args:
        R, R_gt: ``(..., 3, 3)``; t, t_gt: ``(..., 3)`` (any non-zero lengths).
    Returns:
        ``err_R, err_t``: ``(...)`` degrees.
    """
    check_tensor(R, "R", (3, 3))
    check_tensor(R_gt, "R_gt", (3, 3))
    check_tensor(t, "t", (3,))
    check_tensor(t_gt, "t_gt", (3,))
    dtype = torch.promote_types(R.dtype, R_gt.dtype)
    err_R = rotation_angle(R.to(dtype) @ R_gt.to(dtype).transpose(-1, -2))
    t, t_gt = t.to(dtype), t_gt.to(dtype)
    cross = torch.linalg.cross(t, t_gt.expand_as(t)).norm(dim=-1)
    dot = (t * t_gt).sum(-1).abs()
    err_t = torch.rad2deg(torch.atan2(cross, dot))
    bad_R = ~torch.isfinite(err_R)
    bad_t = ~torch.isfinite(err_t) | (t.norm(dim=-1) == 0)
    err_R = torch.where(bad_R, torch.full_like(err_R, 180.0), err_R)
    err_t = torch.where(bad_t, torch.full_like(err_t, 90.0), err_t)
    return err_R, err_t


__all__ = ["decompose_essential", "pose_from_essential", "pose_errors", "rotation_angle", "triangulate_dlt_depths"]
