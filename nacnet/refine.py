"""RANSAC-free refinement of the network's pose (beyond the paper; issue 28).

The paper's inference ends at the weighted eight-point on the denoised matches (Moran et al. 2024,
Sec. 3, "Model regression block", Eq. 1-2). This module continues from that pose, deterministically (no hypothesis
sampling): it keeps the matches the network trusts most and minimizes a robust loss of their
Sampson error with PoseLib's Levenberg-Marquardt :func:`poselib.refine_relative_pose`,
starting from the linear pose.

Conventions: matches ``x (B, N, 4) = (p, q, p~, q~)`` in normalized camera coordinates
``K^-1 [u, v, 1]`` (view 0 first), in the *original* (not denoised) positions; pose ``T_0to1``
(X1 = R X0 + t, ``|t| = 1``), E = [t]x R. PoseLib's relative pose uses the same convention; it
is called with unit-focal pinhole cameras, so its loss scale is in normalized units (the pixel
scale divided by the pair's mean focal length).

Rule (chosen on the validation scenes only, benchmarks/RESULTS.md, "Issue 28"): the selection
:data:`REFINE_SELECT`, the loss :data:`REFINE_LOSS` at scale :data:`REFINE_SCALE_PX` pixels.

Fallback: a refined pose that is not finite, or whose support (matches among all of the pair's
matches within :data:`SUPPORT_PX` of its Sampson distance) is below ``min_support`` or below
:data:`SUPPORT_KEEP` x the linear pose's support, is rejected: the linear pose is kept and
the pair gets a warning (never a silent wrong pose).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

from nacnet.geometry import essential_from_pose, sampson_distance
from nacnet.timing import stage

__all__ = [
    "REFINE_SELECT",
    "REFINE_TOP_FRACTION",
    "REFINE_LOSS",
    "REFINE_SCALE_PX",
    "REFINE_MAX_ITERS",
    "SUPPORT_PX",
    "SUPPORT_KEEP",
    "NOMINAL_FOCAL_PX",
    "select_trusted",
    "support_counts",
    "refine_poses",
]

REFINE_SELECT = "top"  # "top": the REFINE_TOP_FRACTION of the matches with the highest confidence
REFINE_TOP_FRACTION = 0.1  # share of the pair's (sampled) matches the refinement uses
REFINE_LOSS = "CAUCHY"  # PoseLib robust loss of the squared Sampson error
REFINE_SCALE_PX = 0.5  # its scale, pixels (normalized by the pair's mean focal length)
REFINE_MAX_ITERS = 100  # Levenberg-Marquardt iterations (PoseLib's default)
SUPPORT_PX = 1.0  # support: matches within this Sampson distance (pixels) of a pose's E
SUPPORT_KEEP = 0.5  # refined support below this x the linear support: fall back
NOMINAL_FOCAL_PX = 1000.0  # focal length assumed to convert pixel scales when none is known

_LOSSES = ("CAUCHY", "HUBER", "TRUNCATED", "TRIVIAL", "TRUNCATED_LE_ZACH")
_SELECTS = ("top", "inliers", "all")


def _check(select: str, top_fraction: float, loss: str, scale_px: float) -> None:
    if select not in _SELECTS:
        raise ValueError(f"refine select: expected one of {_SELECTS}, got {select!r}")
    if not (isinstance(top_fraction, (int, float)) and 0.0 < float(top_fraction) <= 1.0):
        raise ValueError(f"refine top_fraction: expected a number in (0, 1], got {top_fraction!r}")
    if loss not in _LOSSES:
        raise ValueError(f"refine loss: expected one of {_LOSSES}, got {loss!r}")
    if not (isinstance(scale_px, (int, float)) and math.isfinite(scale_px) and scale_px > 0):
        raise ValueError(f"refine scale_px: expected a positive number of pixels, got {scale_px!r}")


def select_trusted(
    confidence: torch.Tensor,
    inliers: torch.Tensor,
    mask: torch.Tensor,
    select: str = REFINE_SELECT,
    top_fraction: float = REFINE_TOP_FRACTION,
) -> torch.Tensor:
    """The matches the refinement uses, ``(B, N)`` bool.

    Args:
        confidence: ``(B, N)`` the network's eight-point weights (0 where it did not run).
        inliers: ``(B, N)`` bool predicted inliers (outlier probability < 0.5).
        mask: ``(B, N)`` bool, the matches the network saw (False on padding / non-sampled).
        select: ``"top"``: the ``ceil(top_fraction x n)`` matches of highest confidence among
            the ``n`` the network saw (ties by index); ``"inliers"``: the predicted inliers;
            ``"all"``: every match the network saw.
    """
    _check(select, top_fraction, "CAUCHY", 1.0)
    if select == "inliers":
        return inliers & mask
    if select == "all":
        return mask.clone()
    B, N = mask.shape
    k = torch.ceil(mask.sum(1).double() * float(top_fraction)).long()  # (B,)
    key = torch.where(mask, confidence.double(), torch.full_like(confidence, -math.inf, dtype=torch.float64))
    order = torch.argsort(key, dim=1, descending=True, stable=True)
    rank = torch.empty_like(order)
    rank.scatter_(1, order, torch.arange(N, device=mask.device).expand(B, N))
    return (rank < k[:, None]) & mask


def support_counts(E: torch.Tensor, x: torch.Tensor, mask: torch.Tensor, threshold: torch.Tensor) -> torch.Tensor:
    """Matches within ``threshold`` Sampson distance of ``E``: ``(B,)`` int64.

    Args:
        E: ``(B, 3, 3)`` essential matrices (non-finite rows count 0).
        x: ``(B, N, 4)`` normalized matches; mask: ``(B, N)`` bool (False: not counted).
        threshold: ``(B,)`` distance in normalized units (pixels / focal).
    """
    fin = torch.isfinite(E).all(-1).all(-1)
    E0 = torch.where(fin[:, None, None], E, torch.zeros_like(E)).to(x.dtype)
    d2 = sampson_distance(E0, x)
    inside = (d2 <= threshold.to(x.dtype)[:, None] ** 2) & mask & fin[:, None]
    return inside.sum(1)


def _poselib_refine(
    x: np.ndarray, R: np.ndarray, t: np.ndarray, loss: str, scale: float, max_iters: int
) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """PoseLib's refinement of ``(R, t)`` on the normalized matches ``x (n, 4)``."""
    import poselib

    cam = {"model": "PINHOLE", "width": 2, "height": 2, "params": [1.0, 1.0, 0.0, 0.0]}
    pose = poselib.CameraPose()
    pose.R = R
    pose.t = t
    opts = {"loss_type": loss, "loss_scale": float(scale), "max_iterations": int(max_iters)}
    out, info = poselib.refine_relative_pose(
        np.ascontiguousarray(x[:, :2]), np.ascontiguousarray(x[:, 2:]), pose, cam, cam, opts
    )
    return np.asarray(out.R, dtype=np.float64), np.asarray(out.t, dtype=np.float64), dict(info)


@stage("refinement (PoseLib)")  # nacnet.timing (--verbose)
def refine_poses(
    x: torch.Tensor,
    R: torch.Tensor,
    t: torch.Tensor,
    selected: torch.Tensor,
    valid: torch.Tensor,
    mask: torch.Tensor,
    focal: torch.Tensor | None = None,
    *,
    loss: str = REFINE_LOSS,
    scale_px: float = REFINE_SCALE_PX,
    max_iters: int = REFINE_MAX_ITERS,
    min_support: int = 5,
) -> dict[str, Any]:
    """Refine each valid pair's linear pose on its selected matches (PoseLib, robust Sampson).

    Args:
        x: ``(B, N, 4)`` original normalized matches (float64 preferred).
        R, t: ``(B, 3, 3)``, ``(B, 3)`` the linear poses (T_0to1, unit t); rows where ``valid``
            is False are ignored and returned unchanged.
        selected: ``(B, N)`` bool, the matches the refinement minimizes over
            (:func:`select_trusted`).
        valid: ``(B,)`` bool, pairs with a linear pose to refine.
        mask: ``(B, N)`` bool, all real matches of each pair (the support is counted over them).
        focal: ``(B,)`` mean focal length in pixels (None: :data:`NOMINAL_FOCAL_PX`), converting
            ``scale_px`` and :data:`SUPPORT_PX` to normalized units.
        loss, scale_px, max_iters: PoseLib's ``loss_type``, ``loss_scale`` (pixels) and
            ``max_iterations``.
        min_support: a refined pose with a smaller support falls back to the linear one.
    Returns:
        dict with ``R (B, 3, 3)``, ``t (B, 3)`` (the refined pose, or the linear one where not
        refined or rejected), ``refined (B,)`` bool (the refined pose was kept), ``support (B,)``
        and ``support_linear (B,)`` (matches within :data:`SUPPORT_PX` of the returned / the
        linear E among all matches), ``num_selected (B,)``, and a list of B strings
        ``fallback`` ("" or why the linear pose was kept for a valid pair).
    """
    _check(REFINE_SELECT, REFINE_TOP_FRACTION, loss, scale_px)
    B = x.shape[0]
    dev = x.device
    x64 = x.double()
    f = (
        focal.double().to(dev)
        if focal is not None
        else torch.full((B,), NOMINAL_FOCAL_PX, dtype=torch.float64, device=dev)
    )
    scale = scale_px / f
    sup_th = SUPPORT_PX / f
    Rv = torch.where(valid[:, None, None], R.double(), torch.eye(3, dtype=torch.float64, device=dev).expand(B, 3, 3))
    tv = torch.where(valid[:, None], t.double(), torch.ones(B, 3, dtype=torch.float64, device=dev))
    E_lin = torch.where(valid[:, None, None], essential_from_pose(Rv, tv), torch.full_like(Rv, math.nan))
    sup_lin = support_counts(E_lin, x64, mask, sup_th)

    xh = x64.detach().cpu().numpy()
    sel = (selected & mask).cpu().numpy()
    Rh, th = Rv.cpu().numpy().copy(), tv.cpu().numpy().copy()
    scale_h = scale.cpu().numpy()
    tried = np.zeros(B, dtype=bool)
    fallback = [""] * B
    for b in np.flatnonzero(valid.cpu().numpy()):
        xs = xh[b, sel[b]]
        if len(xs) < min_support:
            fallback[b] = f"refinement skipped: only {len(xs)} selected match(es), need {min_support}; linear pose kept"
            continue
        R1, t1, _ = _poselib_refine(xs, Rh[b], th[b], loss, float(scale_h[b]), max_iters)
        nt = np.linalg.norm(t1)
        if not (np.isfinite(R1).all() and np.isfinite(t1).all() and nt > 0):
            fallback[b] = "refinement diverged (non-finite pose); linear pose kept"
            continue
        Rh[b], th[b] = R1, t1 / nt
        tried[b] = True
    Rr = torch.from_numpy(Rh).to(dev)
    tr = torch.from_numpy(th).to(dev)
    E_ref = essential_from_pose(Rr, tr)
    sup_ref = support_counts(
        torch.where(torch.from_numpy(tried).to(dev)[:, None, None], E_ref, torch.full_like(E_ref, math.nan)),
        x64,
        mask,
        sup_th,
    )
    sup_ref_l, sup_lin_l = sup_ref.tolist(), sup_lin.tolist()
    keep = tried.copy()
    for b in np.flatnonzero(tried):
        need = max(min_support, math.ceil(SUPPORT_KEEP * sup_lin_l[b]))
        if sup_ref_l[b] < need:
            keep[b] = False
            fallback[b] = (
                f"refinement rejected: its support ({sup_ref_l[b]} matches within {SUPPORT_PX:g} px) is "
                f"below {need} (the linear pose has {sup_lin_l[b]}); linear pose kept"
            )
    keep_t = torch.from_numpy(keep).to(dev)
    R_out = torch.where(keep_t[:, None, None], Rr, R.double())
    t_out = torch.where(keep_t[:, None], tr, t.double())
    support = torch.where(keep_t, sup_ref, sup_lin)
    return {
        "R": R_out,
        "t": t_out,
        "refined": keep_t,
        "support": support,
        "support_linear": sup_lin,
        "num_selected": (selected & mask).sum(1),
        "fallback": fallback,
    }
