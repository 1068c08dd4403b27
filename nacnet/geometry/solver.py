"""Weighted eight-point (weighted DLT) solver for the essential matrix.

How the eigen-solve is guarded (see :func:`weighted_eight_point`):

1. The 9x9 moment matrix is built and solved in float64 whatever the input dtype, with the
   weights rescaled to sum to one, so its scale does not depend on N or on the weight scale.
2. The backward pass of the smallest eigenvector is our own (:class:`_SmallestEigenvector`):
   ``dL/dM = -sum_k (g . v_k) / (lambda_k - lambda_0) v_k v_0^T``, where every eigen-gap is
   clamped from below at ``1e-9 * max(|lambda|) + 1e-12``. torch's own eigh
   backward divides by the raw gaps and returns inf/NaN when the two smallest eigenvalues
   coincide (all weights zero, fewer than 8 non-zero weights, exact duplicates); the clamped gap
   keeps gradients finite there and is exact elsewhere (gaps of real problems are far larger).
3. Pairs whose moment matrix is not finite (NaN/inf in x or the weights) are solved on a
   placeholder matrix and return NaN, so one bad pair neither crashes LAPACK nor poisons the
   rest of the batch. Degenerate but finite inputs return a finite unit-norm matrix.
4. The sign of E is canonical: its largest-magnitude entry is positive.
"""

from __future__ import annotations

import sys

import torch

from nacnet.geometry._checks import check_points

_GAP_REL = 1e-9
_GAP_ABS = 1e-12
_WSUM_MIN = 1e-12


class _SmallestEigenvector(torch.autograd.Function):
    """Eigenvector of the smallest eigenvalue of a symmetric ``(B, 9, 9)`` float64 matrix,
    with a gap-clamped backward pass."""

    @staticmethod
    def forward(ctx, M: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        evals, evecs = torch.linalg.eigh(M)
        ctx.save_for_backward(evals, evecs)
        return evecs[..., :, 0]

    @staticmethod
    def backward(ctx, g: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        evals, evecs = ctx.saved_tensors
        scale = evals.abs().amax(-1, keepdim=True)
        gap = (evals[..., 1:] - evals[..., :1]).clamp_min(_GAP_REL * scale + _GAP_ABS)
        v0 = evecs[..., :, 0]
        vk = evecs[..., :, 1:]
        coef = (vk.transpose(-1, -2) @ g.unsqueeze(-1)).squeeze(-1) / gap
        gM = -(vk @ coef.unsqueeze(-1)) @ v0.unsqueeze(-2)
        return 0.5 * (gM + gM.transpose(-1, -2))


def dlt_rows(x: torch.Tensor) -> torch.Tensor:
    """Rows ``r = [p~p, p~q, p~, q~p, q~q, q~, p, q, 1]`` of the eight-point system.

    ``r . vec(E) = x1^T E x0`` with row-major ``vec``. ``x (..., N, 4)`` -> ``(..., N, 9)``.
    """
    p, q, pt, qt = x.unbind(-1)
    one = torch.ones_like(p)
    return torch.stack([pt * p, pt * q, pt, qt * p, qt * q, qt, p, q, one], dim=-1)


def _exporting() -> bool:
    """Whether a trace or an ONNX export is running (data-dependent checks are skipped then).
    ``torch.onnx`` is consulted only when something imported it: its first import takes about
    0.5 s, which the first estimate of every process paid here (issue 25), and no export runs
    without it."""
    if torch.jit.is_tracing():
        return True
    onnx = sys.modules.get("torch.onnx")
    return onnx is not None and bool(onnx.is_in_onnx_export())


def weighted_eight_point(x: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """Weighted eight-point algorithm (weighted DLT), as in the paper (OTM labels, Sec. 4.1).

    ``M = sum_i w_i r_i r_i^T`` (9 x 9), E = eigenvector of the smallest eigenvalue of M,
    reshaped row-major to 3 x 3, unit Frobenius norm. No Hartley normalization and no rank-2
    projection (as the official NACNet code). Differentiable with finite gradients for
    degenerate weights (see the module docstring for how eigh is guarded).

    Args:
        x: ``(B, N, 4)`` (or ``(N, 4)``) normalized matches ``(p, q, p~, q~)``.
        weights: ``(B, N)`` (or ``(N,)``) non-negative weights; zero for padding.
    Returns:
        ``(B, 3, 3)`` (or ``(3, 3)``) E with ``x1^T E x0 ~ 0``, same dtype as ``x``.
    """
    check_points(x, "x", 4)
    if not torch.is_tensor(weights) or not weights.is_floating_point():
        raise ValueError("weights: expected a floating-point tensor of shape (B, N)")
    if weights.shape != x.shape[:-1]:
        raise ValueError(
            f"weights: expected shape {tuple(x.shape[:-1])} to match x {tuple(x.shape)}, got {tuple(weights.shape)}"
        )
    if not _exporting() and bool((weights < 0).any()):
        raise ValueError("weights: must be non-negative")
    dtype = x.dtype
    x64 = x.double()
    w = weights.double()
    w = w / w.sum(-1, keepdim=True).clamp_min(_WSUM_MIN)
    rows = dlt_rows(x64)
    M = (rows * w.unsqueeze(-1)).transpose(-1, -2) @ rows
    M = 0.5 * (M + M.transpose(-1, -2))
    finite = torch.isfinite(M).all(-1).all(-1)
    M = torch.where(finite[..., None, None], M, torch.eye(9, dtype=M.dtype, device=M.device))
    v = _SmallestEigenvector.apply(M)
    v = torch.where(finite[..., None], v, torch.full_like(v, float("nan")))
    # canonical sign: largest-magnitude entry positive (the sign is constant, gradients pass)
    idx = v.detach().abs().argmax(-1, keepdim=True)
    sign = torch.sign(v.detach().gather(-1, idx))
    sign = torch.where(sign == 0, torch.ones_like(sign), sign)
    v = v * sign
    E = v / torch.linalg.vector_norm(v, dim=-1, keepdim=True).clamp_min(1e-300)
    return E.reshape(*E.shape[:-1], 3, 3).to(dtype)
