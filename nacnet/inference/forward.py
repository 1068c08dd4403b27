"""The network part of an estimation call: the per-pair subsample of a large pair, the forward
pass in cache-sized chunks of pairs on a CPU, the side-information batch, and the Sampson
scores of the matches the network did not see (:mod:`nacnet.api`, "Large N").

The network is a set function (per-pair means, paper Sec. 3), so a pair is never cut into
chunks; only pairs are grouped.
"""

from __future__ import annotations

import math
from typing import Any

import torch

from nacnet.geometry import sampson_distance
from nacnet.inference.options import CPU_CHUNK_MATCHES
from nacnet.inference.validation import _as_flags, _as_tensor, _check_ratio_values, _side_info_needed
from nacnet.models.nacnet import SIDE_INFO_KEYS, NACNet
from nacnet.timing import stage

_PRED_KEYS = ("E", "prob_outlier", "confidence", "x_denoised", "E_prev")
_sampson = stage("Sampson distances")(sampson_distance)


def _subsample_order(mask: torch.Tensor, max_matches: int | None, seed: int) -> tuple[torch.Tensor | None, int]:
    """Column order ``(B, M)`` that puts each pair's network input first (None: keep as is).

    Pairs with at most ``max_matches`` real matches keep all of them in their order; larger ones
    get a random subset of ``max_matches``, drawn from a generator seeded with ``seed`` over the
    pair's own real matches (independent of padding and of the other pairs).
    """
    B, N = mask.shape
    count = mask.sum(1)
    if max_matches is None or not bool((count > max_matches).any()):
        return None, N
    keys = torch.arange(N, dtype=torch.float64, device=mask.device).expand(B, N).clone()
    for b in torch.nonzero(count > max_matches).flatten().tolist():
        g = torch.Generator().manual_seed(int(seed))
        n = int(count[b])
        keys[b, mask[b]] = torch.rand(n, generator=g, dtype=torch.float64).to(mask.device) * N
    keys = keys.masked_fill(~mask, math.inf)
    M = int(count.clamp(max=max_matches).max())
    return torch.argsort(keys, dim=1)[:, :M], M


def _compact(x: torch.Tensor, keep: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The ``keep`` columns of ``x (B, N, C)`` moved to the front, in order: ``(B, M, C)`` and
    their mask ``(B, M)``, ``M = max_b keep[b].sum()`` (at least 1)."""
    n_keep = keep.sum(1)
    M = max(int(n_keep.max()) if keep.numel() else 0, 1)
    order = torch.argsort((~keep).to(torch.int8), dim=1, stable=True)[:, :M]
    return torch.gather(x, 1, order[..., None].expand(-1, -1, x.shape[-1])), torch.arange(M, device=x.device)[
        None
    ] < n_keep[:, None]


def _forward_chunked(
    model: NACNet,
    x: torch.Tensor,
    mask: torch.Tensor,
    side: dict[str, torch.Tensor] | None = None,
    chunk_matches: int = CPU_CHUNK_MATCHES,
) -> dict[str, torch.Tensor]:
    """The model on ``x (B, N, 4)`` with ``mask (B, N)`` (and the side-information tensors
    ``side``: batch-dict key -> ``(B, N)``, for a model that reads them), in chunks of pairs on the CPU.

    The network is per pair (its means never mix pairs), so chunking over pairs changes nothing
    but speed: on a CPU a whole batch of large pairs does not fit the caches and its
    memory-bound layers (softplus, LayerNorm) run slower per pair than one pair at a time
    (chunks of about ``chunk_matches`` matches, :data:`CPU_CHUNK_MATCHES` by default). Each
    chunk is trimmed to its last real column, and passes ``mask=None`` when it has no padding.
    On other devices the batch runs in one call. Returns the ``(B, ...)`` outputs of
    :data:`_PRED_KEYS` (zero at padding).
    """
    B, N = mask.shape
    if x.device.type != "cpu":
        step = B
    else:
        step = max(1, chunk_matches // max(N, 1))
    if step >= B:
        chunks = [(0, B)]
    else:
        chunks = [(i, min(B, i + step)) for i in range(0, B, step)]
    outs: dict[str, list[torch.Tensor]] = {k: [] for k in _PRED_KEYS}
    for a, b in chunks:
        m = mask[a:b]
        cols = m.any(0)
        last = int(torch.nonzero(cols).max()) + 1 if bool(cols.any()) else 1
        mc = m[:, :last]
        data = {"x": x[a:b, :last], "mask": None if bool(mc.all()) else mc}
        for k, v in (side or {}).items():
            data[k] = v[a:b, :last]
        pred = model(data)
        blocks = pred.get("blocks") or []
        pred = {**pred, "E_prev": blocks[-2]["E"] if len(blocks) >= 2 else pred["E"]}  # quality signal
        for k in _PRED_KEYS:
            v = pred[k]
            if k not in ("E", "E_prev") and last < N:  # back to N columns (padding: zeros)
                pad = torch.zeros((b - a, N - last) + tuple(v.shape[2:]), dtype=v.dtype, device=v.device)
                v = torch.cat([v, pad], 1)
            outs[k].append(v)
    return {k: torch.cat(v, 0) if len(v) > 1 else v[0] for k, v in outs.items()}


@stage("side features")
def _side_batch(
    model: NACNet, ratios: Any, mutual: Any, mask: torch.Tensor, dtype: torch.dtype
) -> dict[str, torch.Tensor]:
    """The side-information tensors the model reads, as its batch-dict entries ``(B, N)`` on the
    mask's device (``ratios`` in ``dtype``, padding 1; ``mutual`` bool, padding False); given
    channels are validated (shape ``(B, N)``, values at real matches) even when not read."""
    _side_info_needed(model, ratios, mutual, "(B, N)")
    B, N = mask.shape
    dev = mask.device
    out: dict[str, torch.Tensor] = {}
    if ratios is not None:
        r = _as_tensor(ratios, "ratios", dev)
        if tuple(r.shape) != (B, N):
            raise ValueError(
                f"ratios: expected (B, N) = {(B, N)} Lowe ratios like x's first two axes, got shape {tuple(r.shape)}"
            )
        out["ratios"] = torch.where(mask, _check_ratio_values(r, mask, "ratios"), torch.ones_like(r)).to(dtype)
    if mutual is not None:
        m = _as_flags(mutual, "mutual", dev)
        if tuple(m.shape) != (B, N):
            raise ValueError(
                f"mutual: expected (B, N) = {(B, N)} bool flags like x's first two axes, got shape {tuple(m.shape)}"
            )
        out["mutual"] = m & mask
    read = {SIDE_INFO_KEYS[k] for k in model.conf.get("side_info", [])}
    return {k: v for k, v in out.items() if k in read}


def _score_unsampled(
    x: torch.Tensor, mask: torch.Tensor, E_raw: torch.Tensor, tau: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Scores, inlier flags and denoised positions of every match of ``x (B, N, 4)`` (float64,
    normalized) from its Sampson distance ``d`` to the network's ``E_raw (B, 3, 3)``: score
    ``1 / (1 + d^2 / tau^2)`` (float32; 0 on padding), inlier iff ``d < tau``, and the first-order
    (Sampson) correction onto E for the inliers (others: themselves). ``tau``: the model's
    ``noise_scale`` (the paper's inlier threshold, Sec. 4.6)."""
    E0 = torch.where(torch.isfinite(E_raw), E_raw, torch.zeros_like(E_raw))
    d2 = _sampson(E0, x)  # (B, N) squared, normalized units
    scores = torch.where(mask, 1.0 / (1.0 + d2 / tau**2), torch.zeros_like(d2)).float()
    inliers = mask & (d2 < tau**2)
    ones = torch.ones_like(x[..., :1])
    l1 = torch.cat([x[..., :2], ones], -1) @ E0.transpose(1, 2)
    l0 = torch.cat([x[..., 2:], ones], -1) @ E0
    r = (torch.cat([x[..., 2:], ones], -1) * l1).sum(-1)
    den = (l1[..., :2].square().sum(-1) + l0[..., :2].square().sum(-1)).clamp_min(1e-300)
    corr = x - (r / den)[..., None] * torch.cat([l0[..., :2], l1[..., :2]], -1)
    return scores, inliers, corr
