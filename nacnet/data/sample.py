"""The sample dict shared by every data source, and batching of samples.

Every data source (synthetic pairs, image-pair folders, OANet-layout HDF5 files, COLMAP
reconstructions) yields one dict per image pair with these keys (torch tensors, CPU):

==================  ==========  =============================================================
key                 shape       meaning
==================  ==========  =============================================================
``name``            str         identifier of the pair (e.g. ``"lund_door/DSC_0001-DSC_0002"``)
``x``               (N, 4)      normalized matches ``(p, q, p~, q~)``: pixel minus principal
                                point, over focal length; view 0 first (float32)
``kpts0, kpts1``    (N, 2)      pixel keypoints, OpenCV convention (integer coordinates at
                                pixel centres); absent when the source stores only ``x``
``K0, K1``          (3, 3)      intrinsics in pixels (float64)
``R, t``            (3,3), (3,) ground-truth ``T_0to1``: X1 = R X0 + t, ``|t| = 1`` (float64)
``E``               (3, 3)      ``[t]x R`` with unit Frobenius norm (float64)
``labels``          (N,) bool   ground-truth inliers as in the paper (OTM labels, Sec. 4.1): mean OTM displacement over the
                                two views <= 3e-3 (normalized units) and positive depth in
                                both views
``x_clean``         (N, 4)      noise-free matches: OTM-corrected for the GT inliers, equal to
                                ``x`` for the outliers (float32)
``ratios``          (N,)        Lowe ratio of each match (1.0 where unknown) (float32)
``mutual``          (N,) bool   mutual nearest neighbour (False where unknown)
``image_size0/1``   (2,)        ``(width, height)`` in pixels (0 where unknown)
``virtual``         (400, 4)    the model loss's virtual matches: the grid corrected onto E
                                (:func:`nacnet.geometry.virtual_points`) (float32)
==================  ==========  =============================================================

Use :func:`make_sample` to build one (it computes ``x``, ``E``, ``labels`` and ``x_clean``
in float64), and :func:`collate` to batch samples of different ``N`` into padded tensors with a
``mask``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from nacnet.geometry import (
    essential_from_pose,
    inlier_labels,
    to_normalized,
    virtual_points,
)

INLIER_THRESHOLD = 3e-3  # normalized units, the paper's label threshold (Sec. 4.6)

ArrayLike = Any  # numpy array or torch tensor


def _tensor(a: ArrayLike, dtype: torch.dtype, name: str, shape: tuple[int | None, ...]) -> torch.Tensor:
    try:
        t = torch.as_tensor(np.asarray(a) if not torch.is_tensor(a) else a).to(dtype)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: expected a numeric array of shape {shape}, got {type(a).__name__}") from exc
    if t.dim() != len(shape) or any(s is not None and s != d for s, d in zip(shape, t.shape)):
        raise ValueError(f"{name}: expected shape {shape}, got {tuple(t.shape)}")
    return t


def make_sample(
    R: ArrayLike,
    t: ArrayLike,
    *,
    kpts0: ArrayLike | None = None,
    kpts1: ArrayLike | None = None,
    K0: ArrayLike | None = None,
    K1: ArrayLike | None = None,
    x: ArrayLike | None = None,
    name: str = "",
    ratios: ArrayLike | None = None,
    mutual: ArrayLike | None = None,
    image_size0: Sequence[float] | None = None,
    image_size1: Sequence[float] | None = None,
    threshold: float = INLIER_THRESHOLD,
    **extras: Any,
) -> dict[str, Any]:
    """Build a sample dict (see module docstring) and its ground truth.

    Give either pixel keypoints ``kpts0, kpts1 (N, 2)`` with intrinsics ``K0, K1 (3, 3)``, or
    normalized matches ``x (N, 4)`` directly (then K may be given for reference).
    ``R (3, 3)``, ``t (3,)`` is the ground-truth ``T_0to1`` (X1 = R X0 + t); t is normalized
    to unit length. Labels and noise-free points are computed in float64 as in the paper (OTM labels, Sec. 4.1).
    Extra keyword arguments are stored as they are.
    """
    R64 = _tensor(R, torch.float64, "R", (3, 3))
    t_arr = t.detach().cpu().numpy() if torch.is_tensor(t) else np.asarray(t)
    if t_arr.size != 3:
        raise ValueError(f"t: expected 3 values (shape (3,) or (3, 1)), got shape {t_arr.shape}")
    t64 = _tensor(t_arr.reshape(3), torch.float64, "t", (3,))
    tn = torch.linalg.norm(t64)
    if not torch.isfinite(tn) or tn <= 0:
        raise ValueError("t: ground-truth translation must be finite and non-zero")
    t64 = t64 / tn
    out: dict[str, Any] = {"name": name}
    if x is None:
        if kpts0 is None or kpts1 is None or K0 is None or K1 is None:
            raise ValueError("make_sample needs either x (N, 4) or kpts0, kpts1 (N, 2) with K0, K1 (3, 3)")
        k0 = _tensor(kpts0, torch.float64, "kpts0", (None, 2))
        k1 = _tensor(kpts1, torch.float64, "kpts1", (k0.shape[0], 2))
        K0_ = _tensor(K0, torch.float64, "K0", (3, 3))
        K1_ = _tensor(K1, torch.float64, "K1", (3, 3))
        x64 = torch.cat([to_normalized(k0, K0_), to_normalized(k1, K1_)], dim=-1)
        out.update(kpts0=k0.float(), kpts1=k1.float(), K0=K0_, K1=K1_)
    else:
        x64 = _tensor(x, torch.float64, "x", (None, 4))
        if K0 is not None:
            out["K0"] = _tensor(K0, torch.float64, "K0", (3, 3))
        if K1 is not None:
            out["K1"] = _tensor(K1, torch.float64, "K1", (3, 3))
    n = x64.shape[0]
    E = essential_from_pose(R64[None], t64[None])
    if n > 0:
        labels, x_clean = inlier_labels(E, x64[None], R64[None], t64[None], threshold=threshold)
        labels, x_clean = labels[0], x_clean[0]
    else:
        labels, x_clean = torch.zeros(0, dtype=torch.bool), x64.clone()
    out.update(
        x=x64.float(),
        R=R64,
        t=t64,
        E=E[0],
        virtual=virtual_points(E[0]).float(),
        labels=labels,
        x_clean=x_clean.float(),
        ratios=(
            _tensor(ratios, torch.float32, "ratios", (n,)) if ratios is not None else torch.ones(n, dtype=torch.float32)
        ),
        mutual=(
            _tensor(mutual, torch.bool, "mutual", (n,)) if mutual is not None else torch.zeros(n, dtype=torch.bool)
        ),
        image_size0=torch.tensor(image_size0 if image_size0 is not None else (0.0, 0.0), dtype=torch.float32),
        image_size1=torch.tensor(image_size1 if image_size1 is not None else (0.0, 0.0), dtype=torch.float32),
    )
    out.update(extras)
    return out


# keys padded along the match dimension by collate, with their padding value
_PER_MATCH = {"x": 0.0, "x_clean": 0.0, "labels": False, "ratios": 1.0, "mutual": False, "kpts0": 0.0, "kpts1": 0.0}


def collate(samples: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Batch samples with different numbers of matches.

    Per-match tensors (``x``, ``x_clean``, ``labels``, ``ratios``, ``mutual``, ``kpts0/1``)
    are padded to ``(B, N_max, ...)``; ``mask (B, N_max)`` is True on real matches. Per-pair
    tensors are stacked to ``(B, ...)``; ``name`` becomes a list; ``num_matches (B,)`` is added.
    Keys missing from some samples are dropped.
    """
    if len(samples) == 0:
        raise ValueError("collate: need at least one sample")
    keys = set(samples[0])
    for s in samples[1:]:
        keys &= set(s)
    ns = [int(s["x"].shape[0]) for s in samples]
    nmax = max(max(ns), 1)
    batch: dict[str, Any] = {"num_matches": torch.tensor(ns, dtype=torch.long)}
    mask = torch.zeros(len(samples), nmax, dtype=torch.bool)
    for i, n in enumerate(ns):
        mask[i, :n] = True
    batch["mask"] = mask
    for k in sorted(keys):
        vals = [s[k] for s in samples]
        if k in _PER_MATCH and torch.is_tensor(vals[0]):
            shape = (len(samples), nmax) + tuple(vals[0].shape[1:])
            out = torch.full(shape, _PER_MATCH[k], dtype=vals[0].dtype)
            for i, v in enumerate(vals):
                out[i, : v.shape[0]] = v
            batch[k] = out
        elif torch.is_tensor(vals[0]) and all(v.shape == vals[0].shape for v in vals):
            batch[k] = torch.stack(vals)
        else:
            batch[k] = list(vals)
    return batch


def to_device(batch: dict[str, Any], device: torch.device | str) -> dict[str, Any]:
    """Move every tensor of a batch to ``device`` (other values are kept)."""
    return {k: (v.to(device, non_blocking=True) if torch.is_tensor(v) else v) for k, v in batch.items()}
