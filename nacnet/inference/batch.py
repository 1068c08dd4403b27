"""Many pairs in one call: list input (B arrays ``(N_i, 2)``) or padded input (``(B, N, 2)`` with
a mask) packed into padded float64 tensors, intrinsics stacked, one core call for the batch, and
one result dict per pair (:func:`nacnet.api.estimate_relative_pose_batch`)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from nacnet.inference.options import InferenceOptions
from nacnet.inference.pixels import _run, _to_result, _warn_subsampled
from nacnet.inference.validation import _as_tensor, check_intrinsics, check_keypoints, check_side_info
from nacnet.models.nacnet import NACNet

__all__ = ["PackedBatch", "estimate_packed", "pack_batch", "stack_intrinsics"]


@dataclass
class PackedBatch:
    """Padded pixel keypoints ``k0, k1 (B, N, 2)`` float64 (zeros at padding), the real-match
    ``mask (B, N)``, side information ``ratios`` / ``mutual`` (``(B, N)`` tensors for list input,
    the caller's ``(B, N)`` arrays for padded input, checked by the core; or None) and ``trim``:
    per pair its length ``N_i`` (list input) or None (padded input, results keep N columns)."""

    k0: torch.Tensor
    k1: torch.Tensor
    mask: torch.Tensor
    ratios: Any
    mutual: Any
    trim: list[int | None]


def stack_intrinsics(K: Any, name: str, B: int, dev: torch.device) -> torch.Tensor:
    """``(B, 3, 3)`` float64 from one shared ``(3, 3)``, a ``(B, 3, 3)`` stack or a list of B."""
    if isinstance(K, (list, tuple)) and len(K) > 0 and np.ndim(K[0]) == 2:  # a list of matrices
        if len(K) != B:
            raise ValueError(f"{name}: got {len(K)} matrices for {B} pairs")
        K = torch.stack([check_intrinsics(k, f"{name}[{i}]", dev) for i, k in enumerate(K)])
    Kt = check_intrinsics(K, name, dev)
    if Kt.dim() == 2:
        Kt = Kt.expand(B, 3, 3)
    if Kt.dim() != 3 or Kt.shape[0] != B:
        raise ValueError(f"{name}: expected (3, 3) (shared) or ({B}, 3, 3), got {tuple(Kt.shape)}")
    return Kt


def _pack_list(kpts0: Any, kpts1: Any, mask: Any, ratios: Any, mutual: Any, dev: torch.device) -> PackedBatch | None:
    if not isinstance(kpts1, (list, tuple)) or len(kpts1) != len(kpts0):
        raise ValueError(
            f"kpts1: expected a list of {len(kpts0)} arrays like kpts0, got "
            f"{len(kpts1) if isinstance(kpts1, (list, tuple)) else type(kpts1).__name__}"
        )
    if len(kpts0) == 0:
        return None
    if mask is not None:
        raise ValueError("mask: only for padded (B, N, 2) input, not for lists of arrays")
    for name, v in (("ratios", ratios), ("mutual", mutual)):
        if v is not None and (not isinstance(v, (list, tuple)) or len(v) != len(kpts0)):
            raise ValueError(
                f"{name}: expected a list of {len(kpts0)} (N_i,) arrays like kpts0, got "
                f"{f'{len(v)} items' if isinstance(v, (list, tuple)) else type(v).__name__}"
            )
    pairs, sides = [], []
    for i, (a, b) in enumerate(zip(kpts0, kpts1)):
        try:
            pairs.append(check_keypoints(a, b, dev))
            sides.append(
                check_side_info(
                    None if ratios is None else ratios[i],
                    None if mutual is None else mutual[i],
                    pairs[-1][0].shape[0],
                    dev,
                )
            )
        except ValueError as exc:
            raise ValueError(f"pair {i}: {exc}") from None
    ns = [p[0].shape[0] for p in pairs]
    B, N = len(pairs), max(max(ns), 1)
    k0 = torch.zeros(B, N, 2, dtype=torch.float64, device=dev)
    k1 = torch.zeros_like(k0)
    m = torch.zeros(B, N, dtype=torch.bool, device=dev)
    r_pad = torch.ones(B, N, dtype=torch.float64, device=dev) if ratios is not None else None
    mu_pad = torch.zeros(B, N, dtype=torch.bool, device=dev) if mutual is not None else None
    for i, ((a, b), (r, mu)) in enumerate(zip(pairs, sides)):
        k0[i, : ns[i]] = a
        k1[i, : ns[i]] = b
        m[i, : ns[i]] = True
        if r_pad is not None:
            r_pad[i, : ns[i]] = r
        if mu_pad is not None:
            mu_pad[i, : ns[i]] = mu
    return PackedBatch(k0, k1, m, r_pad, mu_pad, list(ns))


def _pack_padded(kpts0: Any, kpts1: Any, mask: Any, ratios: Any, mutual: Any, dev: torch.device) -> PackedBatch | None:
    k0 = _as_tensor(kpts0, "kpts0", dev)
    k1 = _as_tensor(kpts1, "kpts1", dev)
    for name, k in (("kpts0", k0), ("kpts1", k1)):
        if k.dim() != 3 or k.shape[-1] != 2:
            raise ValueError(
                f"{name}: expected a list of (N_i, 2) arrays or a padded (B, N, 2) array, got shape {tuple(k.shape)}"
            )
    if k0.shape != k1.shape:
        raise ValueError(f"kpts0 and kpts1 must have the same shape, got {tuple(k0.shape)} and {tuple(k1.shape)}")
    B, N = k0.shape[:2]
    if mask is None:
        m = torch.ones(B, N, dtype=torch.bool, device=dev)
    else:
        mt = mask.detach() if torch.is_tensor(mask) else torch.from_numpy(np.asarray(mask))
        if tuple(mt.shape) != (B, N) or not (mt.dtype == torch.bool or not mt.is_floating_point()):
            raise ValueError(f"mask: expected a ({B}, {N}) bool array, got {tuple(mt.shape)} {mt.dtype}")
        m = mt.to(dev).bool()
    bad = m & ~(torch.isfinite(k0).all(-1) & torch.isfinite(k1).all(-1))
    if bool(bad.any()):
        b, i = (int(v) for v in torch.nonzero(bad)[0])
        raise ValueError(
            f"kpts0/kpts1: NaN or inf at real matches (first: pair {b}, match {i}); remove them or mask them out"
        )
    k0 = torch.where(m[..., None], k0, torch.zeros_like(k0))
    k1 = torch.where(m[..., None], k1, torch.zeros_like(k1))
    if B == 0:
        return None
    # (B, N) side information: checked (shape, values at real matches) by the core
    return PackedBatch(k0, k1, m, ratios, mutual, [None] * B)


def pack_batch(kpts0: Any, kpts1: Any, mask: Any, ratios: Any, mutual: Any, dev: torch.device) -> PackedBatch | None:
    """Validate and pack the batch input of :func:`nacnet.api.estimate_relative_pose_batch` on
    ``dev``; None for an empty batch. Raises ``ValueError`` naming the argument (and the pair)."""
    if isinstance(kpts0, (list, tuple)):  # one array per pair (a nested list is read the same way)
        return _pack_list(kpts0, kpts1, mask, ratios, mutual, dev)
    return _pack_padded(kpts0, kpts1, mask, ratios, mutual, dev)


def estimate_packed(
    batch: PackedBatch,
    K0: torch.Tensor,
    K1: torch.Tensor,
    model: NACNet,
    options: InferenceOptions,
    stacklevel: int = 4,
) -> list[dict[str, Any]]:
    """One core call for the packed batch with ``K0, K1 (B, 3, 3)``: the per-pair result dicts,
    trimmed to ``N_i`` columns for list input."""
    _warn_subsampled(batch.mask.sum(1).tolist(), options.max_matches, options.seed, stacklevel)
    core, host = _run(batch.k0, batch.k1, K0, K1, batch.mask, model, options, batch.ratios, batch.mutual)
    return [_to_result(core, b, batch.trim[b], host) for b in range(len(batch.trim))]
