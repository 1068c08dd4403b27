"""Optimal triangulation (Hartley-Sturm) and the ground truth derived from it.

:func:`optimal_triangulation` moves each match to the closest pair of points (sum of squared
image distances) that satisfies the epipolar constraint of E exactly: Hartley & Zisserman,
Multiple View Geometry, 2nd ed., Algorithm 12.1. It is vectorized over pairs and matches: the
per-match sextic is solved for all matches at once as the eigenvalues of batched 6x6 companion
matrices, in float64.
"""

from __future__ import annotations

import torch

from nacnet.geometry._checks import broadcast_shapes, check_batch, check_points, check_tensor


def _polymul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Product of polynomials with ascending coefficients along the last dim."""
    na, nb = a.shape[-1], b.shape[-1]
    shape = broadcast_shapes(a.shape[:-1], b.shape[:-1]) + (na + nb - 1,)
    out = a.new_zeros(shape)
    for i in range(na):
        out[..., i : i + nb] += a[..., i : i + 1] * b
    return out


def _companion_real_roots(g: torch.Tensor) -> torch.Tensor:
    """Real parts of the 6 roots of polynomials with ascending coefficients ``g (..., 7)``
    normalized to max |coefficient| 1. Polynomials whose leading coefficient is negligible get
    the placeholder roots 0 (their large roots are found from the reversed polynomial)."""
    lead = g[..., 6]
    ok = lead.abs() >= 1e-12
    lead = torch.where(ok, lead, torch.ones_like(lead))
    comp = torch.zeros(g.shape[:-1] + (6, 6), dtype=g.dtype, device=g.device)
    comp[..., 1:, :-1] = torch.eye(5, dtype=g.dtype, device=g.device)
    comp[..., :, -1] = -g[..., :6] / lead[..., None]
    comp = torch.where((ok[..., None, None] & torch.isfinite(comp)), comp, torch.zeros_like(comp))
    if comp.numel() == 0:
        return g.new_zeros(g.shape[:-1] + (6,))
    return _eigvals_real(comp.reshape(-1, 6, 6)).reshape(g.shape[:-1] + (6,))


def _eigvals_real(M: torch.Tensor) -> torch.Tensor:
    """Real parts of the eigenvalues of ``M (K, 6, 6)``; a matrix on which LAPACK does not
    converge gets zeros instead of failing the whole batch."""
    try:
        return torch.linalg.eigvals(M).real
    except RuntimeError:  # torch.linalg.LinAlgError
        if M.shape[0] == 1:
            return M.new_zeros(1, 6)
        h = M.shape[0] // 2
        return torch.cat([_eigvals_real(M[:h]), _eigvals_real(M[h:])])


def _polish(g: torch.Tensor, t: torch.Tensor, steps: int = 2) -> torch.Tensor:
    """A few guarded Newton steps on the polynomial ``g (..., 7)`` (ascending) from ``t``."""
    dg = g[..., 1:] * torch.arange(1, 7, dtype=g.dtype, device=g.device)
    for _ in range(steps):
        val = torch.zeros_like(t)
        der = torch.zeros_like(t)
        for k in range(6, -1, -1):
            val = val * t + g[..., k]
        for k in range(5, -1, -1):
            der = der * t + dg[..., k]
        t_new = t - val / der
        val_new = torch.zeros_like(t)
        for k in range(6, -1, -1):
            val_new = val_new * t_new + g[..., k]
        better = torch.isfinite(t_new) & (val_new.abs() < val.abs())
        t = torch.where(better, t_new, t)
    return t


def _epipoles(E: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Right and left null vectors of ``E (..., 3, 3)``: ``E e0 = 0``, ``e1^T E = 0`` (smallest
    singular vectors, so E need not be exactly rank 2)."""
    U, _, Vh = torch.linalg.svd(E)
    return Vh[..., 2, :], U[..., :, 2]


def optimal_triangulation(E: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """Hartley-Sturm optimal correction of matches onto the epipolar geometry of E.

    For each match ``(x0, x1)`` finds ``(x0', x1')`` with ``x1'^T E x0' = 0`` minimizing
    ``|x0 - x0'|^2 + |x1 - x1'|^2`` (HZ Alg. 12.1). Agrees with ``cv2.correctMatches(E, x0, x1)``.
    E is treated as rank 2 (its epipoles are its smallest singular vectors).

    Args:
        E: ``(B, 3, 3)`` (or ``(3, 3)``) essential (or fundamental) matrix, ``x1^T E x0 = 0``.
        x: ``(B, N, 4)`` (or ``(N, 4)``) matches ``(p, q, p~, q~)`` in the coordinates of E
            (normalized coordinates for an essential matrix).
    Returns:
        ``(B, N, 4)`` corrected matches, same dtype as ``x``. Computed in float64, no gradient.
    """
    check_points(x, "x", 4)
    check_tensor(E, "E", (3, 3))
    check_batch(x, E, "x", "E", 2, 2)
    dtype = x.dtype
    with torch.no_grad():
        out = _otm(E.double(), x.double())
    return out.to(dtype)


def _otm(E: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    E_pair = E
    finite_in = torch.isfinite(x).all(-1) & torch.isfinite(E).all(-1).all(-1).unsqueeze(-1)
    E = E.unsqueeze(-3)  # (..., 1, 3, 3) broadcast over matches
    e0, e1 = _epipoles(E)  # (..., 1, 3)
    px, py, qx, qy = x.unbind(-1)  # (..., N)
    # (ii) translate both points to the origin: F <- T1^-T F T0^-1
    z = torch.zeros_like(px)
    o = torch.ones_like(px)
    T0inv = torch.stack([torch.stack([o, z, px], -1), torch.stack([z, o, py], -1), torch.stack([z, z, o], -1)], -2)
    T1inv = torch.stack([torch.stack([o, z, qx], -1), torch.stack([z, o, qy], -1), torch.stack([z, z, o], -1)], -2)
    F = T1inv.transpose(-1, -2) @ E @ T0inv
    # (iii) epipoles of the translated F: T0 e0 and T1 e1, scaled so e_x^2 + e_y^2 = 1
    a0 = torch.stack([e0[..., 0] - px * e0[..., 2], e0[..., 1] - py * e0[..., 2], e0[..., 2].expand_as(px)], -1)
    a1 = torch.stack([e1[..., 0] - qx * e1[..., 2], e1[..., 1] - qy * e1[..., 2], e1[..., 2].expand_as(qx)], -1)
    tiny = 1e-300
    a0 = a0 / a0[..., :2].norm(dim=-1, keepdim=True).clamp_min(tiny)
    a1 = a1 / a1[..., :2].norm(dim=-1, keepdim=True).clamp_min(tiny)

    # (iv-v) rotate the epipoles onto the x axis: F <- R1 F R0^T
    def rot(e: torch.Tensor) -> torch.Tensor:
        return torch.stack(
            [
                torch.stack([e[..., 0], e[..., 1], z], -1),
                torch.stack([-e[..., 1], e[..., 0], z], -1),
                torch.stack([z, z, o], -1),
            ],
            -2,
        )

    R0, R1 = rot(a0), rot(a1)
    F = R1 @ F @ R0.transpose(-1, -2)
    f0, f1 = a0[..., 2], a1[..., 2]
    a, b, c, d = F[..., 1, 1], F[..., 1, 2], F[..., 2, 1], F[..., 2, 2]
    # (vii) g(t) = t((at+b)^2 + f1^2 (ct+d)^2)^2 - (ad-bc)(1+f0^2 t^2)^2 (at+b)(ct+d)
    A = torch.stack([b, a], -1)
    C = torch.stack([d, c], -1)
    P = _polymul(A, A) + f1[..., None] ** 2 * _polymul(C, C)
    term1 = torch.cat([torch.zeros_like(P[..., :1]), _polymul(P, P)], -1)  # degree 5 (6 coeffs)
    Q = torch.stack([o, z, f0**2], -1)
    term2 = (a * d - b * c)[..., None] * _polymul(_polymul(Q, Q), _polymul(A, C))  # degree 6
    g = torch.cat([term1, torch.zeros_like(term1[..., :1])], -1) - term2  # (..., N, 7) ascending
    # real-root candidates: eigenvalues of the companion matrix of g, plus (where g's leading
    # coefficient is negligible, i.e. some roots are huge and the companion matrix is badly
    # scaled) the inverted roots of the reversed polynomial. Extra candidates are harmless: the
    # cost is evaluated at all of them and the best is kept.
    scale = g.abs().amax(-1, keepdim=True).clamp_min(tiny)
    g = g / scale
    finite = torch.isfinite(g).all(-1)
    g = torch.where(finite[..., None], g, torch.zeros_like(g))
    roots = _companion_real_roots(g)  # (..., N, 6)
    roots = torch.cat([roots, roots], -1)
    ill = g[..., 6].abs() < 1e-8
    if bool(ill.any()):
        inv = _companion_real_roots(g[ill].flip(-1))
        big = torch.where(inv != 0, 1.0 / inv, torch.full_like(inv, float("inf")))
        roots[ill] = torch.cat([roots[ill][..., :6], big], -1)
    # (viii) cost at the real parts of the roots and at t = inf
    at_b = a[..., None] * roots + b[..., None]
    ct_d = c[..., None] * roots + d[..., None]
    s = roots**2 / (1 + f0[..., None] ** 2 * roots**2) + ct_d**2 / (at_b**2 + f1[..., None] ** 2 * ct_d**2)
    s = torch.where(torch.isfinite(s), s, torch.full_like(s, float("inf")))
    s_inf = 1.0 / (f0**2).clamp_min(tiny) + c**2 / (a**2 + f1**2 * c**2).clamp_min(tiny)
    best = s.argmin(-1, keepdim=True)
    t = _polish(g, roots.gather(-1, best).squeeze(-1))
    use_inf = s_inf < s.gather(-1, best).squeeze(-1)
    # (ix) the two epipolar lines and their closest points to the origin
    t_ = torch.where(use_inf, torch.zeros_like(t), t)
    l0 = torch.stack([t_ * f0, o, -t_], -1)
    l1 = torch.stack([-f1 * (c * t_ + d), a * t_ + b, c * t_ + d], -1)
    l0 = torch.where(use_inf[..., None], torch.stack([f0, z, -o], -1), l0)
    l1 = torch.where(use_inf[..., None], torch.stack([-f1 * c, a, c], -1), l1)

    def foot(l: torch.Tensor) -> torch.Tensor:
        return torch.stack([-l[..., 0] * l[..., 2], -l[..., 1] * l[..., 2], l[..., 0] ** 2 + l[..., 1] ** 2], -1)

    # (x) back to the original coordinates: x' = T^-1 R^T x_hat
    h0 = (T0inv @ R0.transpose(-1, -2) @ foot(l0).unsqueeze(-1)).squeeze(-1)
    h1 = (T1inv @ R1.transpose(-1, -2) @ foot(l1).unsqueeze(-1)).squeeze(-1)
    out = torch.cat([h0[..., :2] / h0[..., 2:], h1[..., :2] / h1[..., 2:]], -1)
    # degenerate configurations (both points exactly at their epipoles, ...) where the closed
    # form divides by zero: fall back to the first-order (Sampson) correction, exact there
    ok = torch.isfinite(out).all(-1)
    fallback = _sampson_correction(E_pair, x)
    out = torch.where(ok[..., None], out, fallback)
    return torch.where(finite_in[..., None], out, torch.full_like(out, float("nan")))


def _sampson_correction(E: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """First-order correction of matches onto E (``x - r J^T / |J|^2``), zero where ``J = 0``."""
    ones = torch.ones_like(x[..., :1])
    x0 = torch.cat([x[..., :2], ones], -1)
    x1 = torch.cat([x[..., 2:], ones], -1)
    l1 = x0 @ E.transpose(-1, -2)
    l0 = x1 @ E
    r = (x1 * l1).sum(-1, keepdim=True)
    J = torch.cat([l0[..., :2], l1[..., :2]], -1)
    den = J.square().sum(-1, keepdim=True)
    step = torch.where(den > 0, r / den.clamp_min(1e-300), torch.zeros_like(den))
    return x - step * J


def triangulate_depths(x: torch.Tensor, R: torch.Tensor, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Depths of the 3D points of matches in both views (midpoint / least squares).

    Solves ``z0 R x0 + t = z1 x1`` (homogeneous ``x0 = (p, q, 1)``, ``x1 = (p~, q~, 1)``) in the
    least-squares sense; exact for matches that satisfy the epipolar constraint of ``[t]x R``.

    Args:
        x: ``(B, N, 4)`` normalized matches; R: ``(B, 3, 3)``; t: ``(B, 3)`` (``T_0to1``).
    Returns:
        ``z0, z1``: ``(B, N)`` depths in view 0 and view 1 (NaN where the rays are parallel).
    """
    check_points(x, "x", 4)
    check_tensor(R, "R", (3, 3))
    check_tensor(t, "t", (3,))
    R = R.to(x.dtype)
    t = t.to(x.dtype)
    ones = torch.ones_like(x[..., :1])
    x0 = torch.cat([x[..., :2], ones], -1)
    x1 = torch.cat([x[..., 2:], ones], -1)
    u = x0 @ R.transpose(-1, -2)  # R x0 per row
    v = -x1
    tt = t.unsqueeze(-2).expand_as(u)
    # normal equations of [u v] [z0 z1]^T = -t
    uu, uv, vv = (u * u).sum(-1), (u * v).sum(-1), (v * v).sum(-1)
    ut, vt = (u * tt).sum(-1), (v * tt).sum(-1)
    det = uu * vv - uv * uv
    bad = det.abs() <= 1e-12 * (uu * vv).clamp_min(1e-300)
    det = torch.where(bad, torch.ones_like(det), det)
    z0 = (-vv * ut + uv * vt) / det
    z1 = (uv * ut - uu * vt) / det
    nan = torch.full_like(z0, float("nan"))
    return torch.where(bad, nan, z0), torch.where(bad, nan, z1)


def inlier_labels(
    E: torch.Tensor,
    x: torch.Tensor,
    R: torch.Tensor,
    t: torch.Tensor,
    threshold: float = 3e-3,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Ground-truth inlier labels and noise-free matches, as in the paper (OTM labels, Sec. 4.1).

    A match is an inlier when the mean over the two views of its OTM displacement
    ``|x_v - x_v'|`` (normalized units) is at most ``threshold`` and the point triangulated from
    the corrected match has positive (non-NaN) depth in both views.

    Args:
        E: ``(B, 3, 3)`` ground-truth essential matrix (``[t]x R``).
        x: ``(B, N, 4)`` normalized matches.
        R, t: ``(B, 3, 3)``, ``(B, 3)`` ground-truth ``T_0to1``.
        threshold: displacement threshold in normalized units (3e-3, paper Sec. 4.6).
    Returns:
        ``labels (B, N)`` bool (True = inlier) and ``x_clean (B, N, 4)``: the OTM-corrected
        matches for inliers, the input matches for outliers (same dtype as ``x``).
    """
    check_points(x, "x", 4)
    if not threshold > 0:
        raise ValueError(f"threshold must be positive, got {threshold}")
    xc = optimal_triangulation(E, x.double())
    disp = 0.5 * ((xc[..., :2] - x[..., :2].double()).norm(dim=-1) + (xc[..., 2:] - x[..., 2:].double()).norm(dim=-1))
    z0, z1 = triangulate_depths(xc, R.double(), t.double())
    labels = (disp <= threshold) & (z0 > 0) & (z1 > 0)
    x_clean = torch.where(labels[..., None], xc, x.double())
    return labels, x_clean.to(x.dtype)


def virtual_points(E: torch.Tensor, step: float = 0.1, low: float = -1.0, high: float = 0.9) -> torch.Tensor:
    """The model loss's virtual correspondences: a grid corrected onto E.

    The 20 x 20 grid over ``[-1, 0.9]^2`` (step 0.1) is used as the same point in both views,
    and each pair is moved onto the epipolar geometry of ``E`` by :func:`optimal_triangulation`.

    Args:
        E: ``(B, 3, 3)`` (or ``(3, 3)``) ground-truth essential matrix.
    Returns:
        ``(B, 400, 4)`` (or ``(400, 4)``) matches in normalized coordinates, same dtype as E.
    """
    check_tensor(E, "E", (3, 3))
    n = int(round((high - low) / step)) + 1
    g = low + step * torch.arange(n, dtype=torch.float64, device=E.device)
    gy, gx = torch.meshgrid(g, g, indexing="ij")
    grid = torch.stack([gx.reshape(-1), gy.reshape(-1)], -1)
    xg = torch.cat([grid, grid], -1).expand(*E.shape[:-2], n * n, 4)
    return optimal_triangulation(E, xg.to(E.dtype))
