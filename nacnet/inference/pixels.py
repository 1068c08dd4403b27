"""From pixel keypoints to the core and back: normalize once (``K^-1 [u, v, 1]``, float64), run
:func:`~nacnet.inference.core.estimate_normalized`, map the denoised matches back to pixels and
build the documented per-pair numpy result dicts (keys :data:`RESULT_KEYS`)."""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from nacnet.geometry import to_normalized, to_pixels
from nacnet.inference.core import estimate_normalized
from nacnet.inference.options import MIN_MATCHES, InferenceOptions
from nacnet.inference.validation import _check_magnitude, check_intrinsics, check_keypoints, check_side_info
from nacnet.models.nacnet import NACNet
from nacnet.timing import stage

__all__ = ["RESULT_KEYS", "estimate_pair", "single_pair_inputs"]

RESULT_KEYS = (
    "E",
    "R",
    "t",
    "E_raw",
    "inliers",
    "scores",
    "confidence",
    "kpts0_denoised",
    "kpts1_denoised",
    "num_matches",
    "num_inliers",
    "num_cheirality",
    "success",
    "reason",
    "warning",
    "E_linear",
    "R_linear",
    "t_linear",
    "refined",
    "support",
    "quality",
)


def _warn_subsampled(counts: Sequence[int], max_matches: int | None, seed: int, stacklevel: int = 3) -> None:
    """``warnings.warn`` when a pair has more than ``max_matches`` matches (nacnet.api, "Large N")."""
    if max_matches is None:
        return
    big = [n for n in counts if n > max_matches]
    if big:
        warnings.warn(
            f"{len(big)} pair(s) have more than max_matches={max_matches} matches (up to {max(big)}): the network "
            f"runs on a random subset of {max_matches} per pair (seed {seed}); the other matches are scored by "
            "their Sampson distance to the estimated E",
            UserWarning,
            stacklevel=stacklevel,
        )


@stage("result building")
def _to_result(core: dict[str, Any], b: int, n: int | None, host: dict[str, np.ndarray]) -> dict[str, Any]:
    """Pair ``b`` of a core output as the documented numpy dict, trimmed to ``n`` columns."""
    sl = slice(None) if n is None else slice(0, n)
    ok = bool(host["success"][b])
    e_raw = host["E_raw"][b]
    ran = int(host["num_matches"][b]) >= MIN_MATCHES
    return {
        "E": host["E"][b].copy() if ok else None,
        "R": host["R"][b].copy() if ok else None,
        "t": host["t"][b].copy() if ok else None,
        "E_raw": e_raw.copy() if ran and np.isfinite(e_raw).all() else None,
        "inliers": host["inliers"][b, sl].copy(),
        "scores": host["scores"][b, sl].copy(),
        "confidence": host["confidence"][b, sl].copy(),
        "kpts0_denoised": host["kpts0_denoised"][b, sl].copy(),
        "kpts1_denoised": host["kpts1_denoised"][b, sl].copy(),
        "num_matches": int(host["num_matches"][b]),
        "num_inliers": int(host["num_inliers"][b]) if ran else 0,
        "num_cheirality": int(host["num_cheirality"][b]),
        "success": ok,
        "reason": core["reason"][b],
        "warning": core["warning"][b],
        "E_linear": host["E_linear"][b].copy() if ok else None,
        "R_linear": host["R_linear"][b].copy() if ok else None,
        "t_linear": host["t_linear"][b].copy() if ok else None,
        "refined": bool(host["refined"][b]),
        "support": int(host["support"][b]),
        "quality": float(host["quality"][b]) if ran else 0.0,
    }


def _too_few(k0: torch.Tensor, k1: torch.Tensor) -> dict[str, Any]:
    """The result of a pair with fewer than :data:`MIN_MATCHES` matches (the network is not run)."""
    n = k0.shape[0]
    return {
        "E": None,
        "R": None,
        "t": None,
        "E_raw": None,
        "inliers": np.zeros(n, dtype=bool),
        "scores": np.zeros(n, np.float32),
        "confidence": np.zeros(n, np.float32),
        "kpts0_denoised": k0.float().cpu().numpy(),
        "kpts1_denoised": k1.float().cpu().numpy(),
        "num_matches": n,
        "num_inliers": 0,
        "num_cheirality": 0,
        "success": False,
        "reason": f"only {n} match(es); the eight-point solver needs at least {MIN_MATCHES}",
        "warning": "",
        "E_linear": None,
        "R_linear": None,
        "t_linear": None,
        "refined": False,
        "support": 0,
        "quality": 0.0,
    }


def _run(
    k0: torch.Tensor,
    k1: torch.Tensor,
    K0: torch.Tensor,
    K1: torch.Tensor,
    mask: torch.Tensor,
    model: NACNet,
    options: InferenceOptions,
    ratios: torch.Tensor | None = None,
    mutual: torch.Tensor | None = None,
) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """Normalize once, run the core, map the denoised matches back to pixels, copy to the host."""
    x = torch.cat([to_normalized(k0, K0), to_normalized(k1, K1)], -1)  # (B, N, 4) float64
    _check_magnitude(x, mask, "kpts / K: the normalized keypoints K^-1 [u, v, 1]")
    focal = 0.25 * (K0[:, 0, 0] + K0[:, 1, 1] + K1[:, 0, 0] + K1[:, 1, 1])
    core = estimate_normalized(x, model, options, mask, focal=focal, ratios=ratios, mutual=mutual)
    xd = core["x_denoised"].double()
    d0 = to_pixels(xd[..., :2], K0)
    d1 = to_pixels(xd[..., 2:], K1)
    # padding and never-run pairs keep their input keypoints
    keep = (~mask) | (core["num_matches"] < MIN_MATCHES)[:, None]
    d0 = torch.where(keep[..., None], k0, d0)
    d1 = torch.where(keep[..., None], k1, d1)
    scores = torch.where(keep, torch.zeros_like(core["scores"]), core["scores"])
    conf = torch.where(keep, torch.zeros_like(core["confidence"]), core["confidence"])
    inl = core["inliers"] & ~keep
    host = {
        "E": core["E"],
        "R": core["R"],
        "t": core["t"],
        "E_raw": core["E_raw"],
        "inliers": inl,
        "scores": scores,
        "confidence": conf,
        "kpts0_denoised": d0.float(),
        "kpts1_denoised": d1.float(),
        "num_matches": core["num_matches"],
        "num_inliers": inl.sum(1),
        "num_cheirality": core["num_cheirality"],
        "success": core["success"],
        "E_linear": core["E_linear"],
        "R_linear": core["R_linear"],
        "t_linear": core["t_linear"],
        "refined": core["refined"],
        "support": core["support"],
        "quality": core["quality"],
    }
    host = {k: v.detach().cpu().numpy() for k, v in host.items()}
    return core, host


def single_pair_inputs(
    kpts0: Any, kpts1: Any, K0: Any, K1: Any, ratios: Any, mutual: Any, device: torch.device
) -> tuple[torch.Tensor, ...]:
    """Validated float64 tensors on ``device`` of one pair: ``k0, k1 (N, 2)`` pixels,
    ``K0, K1 (3, 3)``, ``ratios, mutual (N,)`` (or None). Raises ``ValueError`` naming the
    argument (policies: :mod:`nacnet.api`)."""
    k0, k1 = check_keypoints(kpts0, kpts1, device)
    r, mu = check_side_info(ratios, mutual, k0.shape[0], device)
    K0t = check_intrinsics(K0, "K0", device)
    K1t = check_intrinsics(K1, "K1", device)
    if K0t.dim() != 2 or K1t.dim() != 2:
        raise ValueError(
            "K0, K1: expected (3, 3) matrices for a single pair (use estimate_relative_pose_batch for stacks)"
        )
    return k0, k1, K0t, K1t, r, mu


def estimate_pair(
    k0: torch.Tensor,
    k1: torch.Tensor,
    K0: torch.Tensor,
    K1: torch.Tensor,
    ratios: torch.Tensor | None,
    mutual: torch.Tensor | None,
    model: NACNet,
    options: InferenceOptions,
    stacklevel: int = 4,
) -> dict[str, Any]:
    """The result dict of one validated pair (:func:`single_pair_inputs`); the network is not
    run below :data:`MIN_MATCHES` matches (but the normalized keypoints are checked the same)."""
    n = k0.shape[0]
    dev = k0.device
    if n < MIN_MATCHES:
        if n:
            x = torch.cat([to_normalized(k0.double(), K0.double()), to_normalized(k1.double(), K1.double())], -1)
            _check_magnitude(
                x[None],
                torch.ones(1, n, dtype=torch.bool, device=dev),
                "kpts / K: the normalized keypoints K^-1 [u, v, 1]",
            )
        return _too_few(k0, k1)
    _warn_subsampled([n], options.max_matches, options.seed, stacklevel)
    mask = torch.ones(1, n, dtype=torch.bool, device=dev)
    core, host = _run(
        k0[None],
        k1[None],
        K0[None],
        K1[None],
        mask,
        model,
        options,
        None if ratios is None else ratios[None],
        None if mutual is None else mutual[None],
    )
    return _to_result(core, 0, None, host)
