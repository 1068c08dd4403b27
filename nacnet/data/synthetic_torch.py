"""Batched synthetic pairs generated in torch, on any device (CPU, CUDA).

The same distribution as :mod:`nacnet.data.synthetic` (every :class:`SyntheticConfig` field has
the same meaning; read that module's docstring for how cameras, poses, scenes, noise, the five
outlier kinds and the matcher side information are drawn), but ``B`` pairs are made at once
with tensor operations on the training device, so a GPU is not starved by a CPU generator.

Differences from the NumPy generator (same distribution family, not the same numbers):

- all pairs of one batch have the same number of matches ``N`` (drawn once per batch from
  ``num_matches``); the batch's ``mask`` is all True;
- each scene has ``8 N`` candidate points; a pose / scene whose overlap cannot supply the
  matches that need a point visible in both views is redrawn (the NumPy generator adds points
  instead), so pairs with very little overlap (under about 1/8) are rarer;
- the share of scene points on the planes is a per-point Bernoulli draw (NumPy: rounded count).

Randomness comes only from a ``torch.Generator`` derived from ``(seed, index)``
(:func:`batch_generator`), so batch ``(seed, index)`` is the same in every run and after a
resume on the same device type (CPU and CUDA generators give different numbers).

:func:`generate_batch` returns a batch in the format of :func:`nacnet.data.sample.collate`
(padded per-match tensors with ``mask``; here without padding), with the OTM labels of the paper (Sec. 4.1)
computed on the device by :func:`nacnet.geometry.inlier_labels` in float64:

====================  =============  =======================================================
``x``                 (B, N, 4) f32  normalized matches ``(p, q, p~, q~)``, view 0 first
``kpts0, kpts1``      (B, N, 2) f32  pixels, OpenCV convention, inside the images
``K0, K1``            (B, 3, 3) f64  intrinsics in pixels
``R, t``              (B, 3, 3), (B, 3) f64  ``T_0to1``: X1 = R X0 + t, ``|t| = 1``
``E``                 (B, 3, 3) f64  ``[t]x R``, unit Frobenius norm
``labels``            (B, N) bool    OTM inliers (paper Sec. 4.1) (OTM displacement <= threshold, cheirality)
``x_clean``           (B, N, 4) f32  OTM-corrected for the labelled inliers, else ``x``
``ratios``            (B, N) f32     Lowe ratios
``mutual``            (B, N) bool    mutual-nearest-neighbour flags
``virtual``           (B, 400, 4) f32  the model loss's virtual matches
``image_size0/1``     (B, 2) f32     ``(width, height)`` in pixels
``mask``              (B, N) bool    all True
``num_matches``       (B,) long      all N
``name``              list of str    ``"synthetic-torch/{seed}-{index}-{b}"``
``gen_inlier``        (B, N) bool    generated as a true correspondence
``gen_kind``          (B, N) int8    index into :data:`nacnet.data.synthetic.GEN_KINDS`
``points3d``          (B, N, 3) f64  camera-0 coordinates of the point ``kpts0`` projects
                                     (units of the unit ``t``)
``noise_sigma_px``    (B,) f64       pixel-noise scale of each pair
====================  =============  =======================================================

The generation itself runs in float64 (cheap next to the OTM of the labels): the keypoints
are rounded to float32 first, and the labels are computed on exactly those stored keypoints.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch

from nacnet.data.synthetic_config import GEN_KINDS, OUTLIER_KINDS, SyntheticConfig
from nacnet.data.synthetic_torch_random import _Rand, batch_generator  # re-exported: public here
from nacnet.geometry import essential_from_pose, inlier_labels, skew, to_normalized, virtual_points

F64 = torch.float64
OVERSAMPLE = 8  # candidate scene points per match
_CODE = {k: GEN_KINDS.index(k) for k in GEN_KINDS}


# ----------------------------------------------------------------------------- tensor helpers


def _rodrigues(axis: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """Rotations ``(..., 3, 3)`` by ``angle (...)`` rad about unit ``axis (..., 3)``."""
    k = skew(axis)
    eye = torch.eye(3, dtype=axis.dtype, device=axis.device)
    return eye + torch.sin(angle)[..., None, None] * k + (1.0 - torch.cos(angle))[..., None, None] * (k @ k)


def _project(X: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Camera coordinates ``(B, M, 3)`` -> pixels ``(B, M, 2)`` (fx = fy, no skew, no depth check)."""
    return X[..., :2] / X[..., 2:3] * K[:, None, 0, 0, None] + K[:, None, :2, 2]


def _inside(uv: torch.Tensor, wh: torch.Tensor, margin: float = 0.0) -> torch.Tensor:
    """``uv (B, M, [k,] 2)`` pixels inside ``[margin, w-1-margin] x [margin, h-1-margin]``,
    ``wh (B, 2)``."""
    top = (wh - 1.0 - margin).view(wh.shape[0], *([1] * (uv.dim() - 2)), 2)
    return ((uv >= margin) & (uv <= top)).all(-1)


def _normalized(uv: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Pixels ``(B, M, [k,] 2)`` -> homogeneous normalized ``(B, M, [k,] 3)`` (fx = fy)."""
    shape = (K.shape[0],) + (1,) * (uv.dim() - 2)
    xy = (uv - K[:, :2, 2].view(*shape, 2)) / K[:, 0, 0].view(*shape, 1)
    return torch.cat([xy, torch.ones_like(xy[..., :1])], -1)


def _gather(a: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """``a (B, M, ...)`` rows picked by ``idx (B, N)`` -> ``(B, N, ...)``."""
    view = idx.view(*idx.shape, *([1] * (a.dim() - 2))).expand(*idx.shape, *a.shape[2:])
    return a.gather(1, view)


# ----------------------------------------------------------------------------- sampling steps


def _cameras(r: _Rand, cfg: SyntheticConfig, B: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Intrinsics ``(B, 3, 3)`` and image sizes ``(B, 2)`` (width, height)."""
    sizes = torch.tensor(cfg.image_sizes, dtype=F64, device=r.dev)
    focal = torch.tensor([cfg._focal_interval(w, h) for w, h in cfg.image_sizes], dtype=F64, device=r.dev)
    idx = r.randint(0, len(cfg.image_sizes) - 1, B)
    wh = sizes[idx]
    wh = torch.where((r.rand(B) < cfg.portrait_prob)[:, None], wh.flip(-1), wh)
    lo, hi = focal[idx].unbind(-1)
    f = torch.exp(r.uniform(lo.log(), hi.log(), B))  # log-uniform
    jit = cfg.principal_point_jitter
    c = (wh - 1.0) / 2.0 + r.uniform(-jit, jit, B, 2) * wh
    K = torch.zeros(B, 3, 3, dtype=F64, device=r.dev)
    K[:, 0, 0], K[:, 1, 1], K[:, :2, 2], K[:, 2, 2] = f, f, c, 1.0
    return K, wh


def _poses(r: _Rand, cfg: SyntheticConfig, B: int, tries: int = 64) -> tuple[torch.Tensor, torch.Tensor]:
    """``R (B, 3, 3)``, ``t (B, 3)`` (unnormalized, scene distance 1): camera 1 looks near the
    scene centre, baseline in ``baseline_range`` (``tries`` candidates per pair, the first valid)."""
    R_out = torch.zeros(B, 3, 3, dtype=F64, device=r.dev)
    t_out = torch.zeros(B, 3, dtype=F64, device=r.dev)
    todo = torch.ones(B, dtype=torch.bool, device=r.dev)
    centre = torch.tensor([0.0, 0.0, 1.0], dtype=F64, device=r.dev)
    for _ in range(4):
        angle = torch.deg2rad(r.uniform(0.0, cfg.max_rotation_deg, B, tries))
        axis = r.randn(B, tries, 3)
        axis = axis / axis.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        R = _rodrigues(axis, angle)
        axis1 = R[..., 2, :]  # camera 1's optical axis in camera-0 coordinates
        v = r.randn(B, tries, 3)
        v = v - (v * axis1).sum(-1, keepdim=True) * axis1
        v = v * (cfg.look_at_jitter * r.rand(B, tries, 1).sqrt() / v.norm(dim=-1, keepdim=True).clamp_min(1e-12))
        dist = r.uniform(*cfg.camera_distance_ratio, B, tries, 1) * (centre + v).norm(dim=-1, keepdim=True)
        c1 = centre + v - dist * axis1
        b = c1.norm(dim=-1)
        ok = (b >= cfg.baseline_range[0]) & (b <= cfg.baseline_range[1])
        first = ok.to(torch.uint8).argmax(-1)
        ar = torch.arange(B, device=r.dev)
        Rf, cf = R[ar, first], c1[ar, first]
        take = todo & ok.any(-1)
        R_out = torch.where(take[:, None, None], Rf, R_out)
        t_out = torch.where(take[:, None], -(Rf @ cf[..., None])[..., 0], t_out)
        todo = todo & ~take
        if not bool(todo.any()):
            return R_out, t_out
    raise ValueError(
        f"could not draw a camera pose with baseline in {cfg.baseline_range} for rotations up to "
        f"{cfg.max_rotation_deg} deg (camera_distance_ratio {cfg.camera_distance_ratio}, look_at_jitter "
        f"{cfg.look_at_jitter}); widen baseline_range"
    )


def _scene(
    r: _Rand, cfg: SyntheticConfig, K0: torch.Tensor, wh0: torch.Tensor, M: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """``M`` candidate scene points ``(B, M, 3)`` in camera-0 coordinates (planar patches plus
    free points in camera 0's frustum) and ``valid (B, M)`` (depth in ``depth_range``)."""
    B = K0.shape[0]
    lo_d, hi_d = cfg.depth_range
    P = cfg.num_planes[1]
    n_planes = r.randint(cfg.num_planes[0], cfg.num_planes[1], B)
    share = torch.where(n_planes > 0, r.uniform(*cfg.plane_share, B), torch.zeros(B, dtype=F64, device=r.dev))
    f, c = K0[:, 0, 0], K0[:, :2, 2]
    w, h = (wh0 - 1.0).unbind(-1)
    free_uv = r.rand(B, M, 2) * (wh0 - 1.0)[:, None]
    depth = torch.exp(r.uniform(math.log(lo_d), math.log(hi_d), B, M))
    uv = free_uv
    if P > 0:
        tilt = math.radians(cfg.max_plane_tilt_deg) * r.rand(B, P).sqrt()
        az = r.uniform(0.0, 2 * math.pi, B, P)
        normal = torch.stack([torch.sin(tilt) * torch.cos(az), torch.sin(tilt) * torch.sin(az), -torch.cos(tilt)], -1)
        bw, bh = r.uniform(0.15, 1.0, B, P) * w[:, None], r.uniform(0.15, 1.0, B, P) * h[:, None]
        u0, v0 = r.rand(B, P) * (w[:, None] - bw), r.rand(B, P) * (h[:, None] - bh)
        pd = torch.exp(r.uniform(math.log(max(lo_d, 0.6)), math.log(min(hi_d, 1.6)), B, P))
        anchor = (
            torch.stack(
                [
                    (u0 + bw / 2 - c[:, None, 0]) / f[:, None],
                    (v0 + bh / 2 - c[:, None, 1]) / f[:, None],
                    torch.ones_like(u0),
                ],
                -1,
            )
            * pd[..., None]
        )
        offset = (normal * anchor).sum(-1)  # plane: n . X = offset
        on_plane = r.rand(B, M) < share[:, None]
        which = (r.rand(B, M) * n_planes.clamp_min(1)[:, None]).long().clamp_max(P - 1)
        box = torch.stack([u0, v0, bw, bh], -1).gather(1, which[..., None].expand(B, M, 4))
        plane_uv = box[..., :2] + r.rand(B, M, 2) * box[..., 2:]
        uv = torch.where(on_plane[..., None], plane_uv, free_uv)
    rays = _normalized(uv, K0)
    if P > 0:
        nrm = normal.gather(1, which[..., None].expand(B, M, 3))
        z = offset.gather(1, which) / (rays * nrm).sum(-1)  # depth along the ray (its z is 1)
        depth = torch.where(on_plane, z, depth)
    valid = torch.isfinite(depth) & (depth >= lo_d) & (depth <= hi_d)
    depth = torch.where(valid, depth, torch.ones_like(depth))
    return rays * depth[..., None], valid


def _near_epipolar(
    r: _Rand,
    cfg: SyntheticConfig,
    R: torch.Tensor,
    t: torch.Tensor,
    K0: torch.Tensor,
    K1: torch.Tensor,
    kpts0: torch.Tensor,
    true1: torch.Tensor,
    wh1: torch.Tensor,
    candidates: int = 16,
) -> tuple[torch.Tensor, torch.Tensor]:
    """``kpts1 (B, N, 2)`` on the epipolar line of ``kpts0`` at least ``near_epipolar_min_shift_px``
    along it from ``true1`` (NaN rows: no exclusion), and ``ok (B, N)`` (a position exists);
    with ``near_epipolar_side == "behind"`` only where the triangulated point is behind a camera."""
    B, N = kpts0.shape[:2]
    F = torch.linalg.inv(K1).transpose(-1, -2) @ skew(t) @ R @ torch.linalg.inv(K0)
    l = torch.cat([kpts0, torch.ones_like(kpts0[..., :1])], -1) @ F.transpose(-1, -2)
    norm = l[..., :2].norm(dim=-1).clamp_min(1e-300)
    n, cc = l[..., :2] / norm[..., None], l[..., 2] / norm
    d = torch.stack([-n[..., 1], n[..., 0]], -1)
    centre = ((wh1 - 1.0) / 2.0)[:, None]
    o = centre - ((n * centre).sum(-1) + cc)[..., None] * n  # foot of the image centre on the line
    margin = cfg.near_epipolar_offset_px + 0.5
    inf = torch.full_like(cc, math.inf)
    s_lo, s_hi = -inf, inf
    for ax in (0, 1):
        top = (wh1[:, ax] - 1.0)[:, None]
        a = (margin - o[..., ax]) / d[..., ax]
        b = (top - margin - o[..., ax]) / d[..., ax]
        flat = d[..., ax].abs() < 1e-12
        inside = (o[..., ax] >= margin) & (o[..., ax] <= top - margin)
        a = torch.where(flat, torch.where(inside, -inf, inf), a)
        b = torch.where(flat, torch.where(inside, inf, -inf), b)
        s_lo, s_hi = torch.maximum(s_lo, torch.minimum(a, b)), torch.minimum(s_hi, torch.maximum(a, b))
    s_true = ((true1 - o) * d).sum(-1)
    s_true = torch.where(torch.isfinite(s_true), s_true, inf)  # no exclusion zone
    gap = cfg.near_epipolar_min_shift_px
    la = (torch.minimum(s_hi, s_true - gap) - s_lo).clamp_min(0.0).nan_to_num(nan=0.0, posinf=0.0)
    lb = (s_hi - torch.maximum(s_lo, s_true + gap)).clamp_min(0.0).nan_to_num(nan=0.0, posinf=0.0)
    k = 1 if cfg.near_epipolar_side == "any" else candidates
    u = r.rand(B, N, k) * (la + lb)[..., None]
    start_b = torch.where(torch.isfinite(s_true), torch.maximum(s_lo, s_true + gap), torch.zeros_like(s_true))
    s = torch.where(u < la[..., None], s_lo[..., None] + u, start_b[..., None] + (u - la[..., None]))
    has = (la + lb) > 0
    s = torch.where(has[..., None], s, torch.zeros_like(s))
    pos = o[:, :, None, :] + s[..., None] * d[:, :, None, :]  # (B, N, k, 2)
    ok = has[..., None].expand(B, N, k)
    if cfg.near_epipolar_side == "behind":
        # the line point at camera-0 depth lam: (lam a + t) projected, a = R x0; solve for lam
        ray = _normalized(kpts0, K0) @ R.transpose(-1, -2)  # (B, N, 3)
        x1 = _normalized(pos, K1)[..., :2]  # (B, N, k, 2)
        g = ray[:, :, None, :2] - x1 * ray[:, :, None, 2:]
        rr = x1 * t[:, None, None, 2:] - t[:, None, None, :2]
        lam = (g * rr).sum(-1) / (g * g).sum(-1)
        z1 = lam * ray[:, :, None, 2] + t[:, None, None, 2]
        ok = ok & torch.isfinite(lam) & ((lam < 0) | (z1 < 0))
        # keep clear of where the depth signs flip: the epipole and the vanishing point
        f1, c1 = K1[:, 0, 0], K1[:, :2, 2]
        epi = (t[:, :2] / t[:, 2:]) * f1[:, None] + c1  # (B, 2)
        van = ray[..., :2] / ray[..., 2:] * f1[:, None, None] + c1[:, None]  # (B, N, 2)
        for q in (epi[:, None, None, :], van[:, :, None, :]):
            ok = ok & ~((pos - q).norm(dim=-1) < 3.0)  # NaN / inf (no such point) passes
    first = ok.to(torch.uint8).argmax(-1, keepdim=True)
    pick = pos.gather(2, first[..., None].expand(B, N, 1, 2)).squeeze(2)
    off = r.uniform(-cfg.near_epipolar_offset_px, cfg.near_epipolar_offset_px, B, N)
    return pick + off[..., None] * n, ok.any(-1)


def _near_miss(
    r: _Rand,
    cfg: SyntheticConfig,
    R: torch.Tensor,
    t: torch.Tensor,
    K0: torch.Tensor,
    K1: torch.Tensor,
    kpts0: torch.Tensor,
    true1: torch.Tensor,
    wh1: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The true correspondence pushed off the epipolar line so that the first-order (Sampson)
    mean OTM displacement is ``near_miss_range`` x threshold; ``(kpts1 (B, N, 2), ok (B, N))``."""
    B, N = kpts0.shape[:2]
    E = skew(t) @ R
    x0, x1 = _normalized(kpts0, K0), _normalized(true1, K1)
    l1 = x0 @ E.transpose(-1, -2)  # E x0: line in view 1
    l0 = x1 @ E  # E^T x1: line in view 0
    g1 = l1[..., :2].norm(dim=-1).clamp_min(1e-300)
    g0 = l0[..., :2].norm(dim=-1)
    target = r.uniform(*cfg.near_miss_range, B, N) * cfg.inlier_threshold
    dist = 2.0 * target * (g0**2 + g1**2) / ((g0 + g1) * g1)  # normalized units of view 1
    sign = torch.where(r.rand(B, N) < 0.5, -1.0, 1.0)
    normal_px = l1[..., :2] / g1[..., None]
    step = (dist * K1[:, None, 0, 0])[..., None] * normal_px
    out, ok = torch.zeros_like(true1), torch.zeros(B, N, dtype=torch.bool, device=r.dev)
    for s in (sign, -sign):
        cand = true1 + s[..., None] * step
        good = ~ok & _inside(cand, wh1) & torch.isfinite(cand).all(-1)
        out = torch.where(good[..., None], cand, out)
        ok = ok | good
    return out, ok


# ----------------------------------------------------------------------------- public generation


def _check_args(batch_size: int, config: SyntheticConfig | Mapping[str, Any] | None) -> SyntheticConfig:
    if isinstance(batch_size, bool) or not isinstance(batch_size, (int, np.integer)) or batch_size < 1:
        raise ValueError(f"batch_size: expected a positive integer, got {batch_size!r}")
    if config is None or isinstance(config, Mapping):
        config = SyntheticConfig.from_dict(config)
    if not isinstance(config, SyntheticConfig):
        raise ValueError(f"config: expected a SyntheticConfig or a mapping, got {type(config).__name__}")
    return config


def _resolve_generator(
    device: torch.device | str | None, generator: torch.Generator | None, seed: int, index: int
) -> tuple[torch.device, torch.Generator]:
    """The device and the generator of :func:`generate_batch` (ValueError on a wrong type or a
    generator on another device type)."""
    if generator is not None and not isinstance(generator, torch.Generator):
        raise ValueError(f"generator: expected a torch.Generator, got {type(generator).__name__}")
    if device is None:
        device = generator.dev if generator is not None else torch.device("cpu")
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as exc:
        raise ValueError(f"device: expected a torch device (e.g. 'cpu', 'cuda:0'), got {device!r}") from exc
    if generator is None:
        generator = batch_generator(seed, index, dev)
    elif generator.dev.type != dev.type:
        raise ValueError(f"generator: lives on {generator.dev}, but device is {dev}")
    return dev, generator


def _draw_kinds(r: _Rand, cfg: SyntheticConfig, B: int, N: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(kind, needs_both, need)``: the kind code (:data:`GEN_KINDS`) of the ``(B, N)`` match
    slots (the first ``n_in`` are inliers, the others drawn from ``outlier_mix``), whether a slot
    needs a point visible in both views, and how many per pair."""
    n_in = torch.round(N * r.uniform(*cfg.inlier_ratio, B)).clamp(1, N).long()
    mix = torch.tensor([cfg.outlier_mix[k] for k in OUTLIER_KINDS], dtype=F64, device=r.dev)
    drawn = torch.multinomial(mix / mix.sum(), B * N, replacement=True, generator=r.g).view(B, N) + 1
    slot = torch.arange(N, device=r.dev)
    kind = torch.where(slot[None] < n_in[:, None], torch.zeros_like(drawn), drawn)
    needs_both = (kind == 0) | (kind == _CODE["repeated"]) | (kind == _CODE["near_miss"])
    return kind, needs_both, needs_both.sum(1)


def _draw_pose_and_scene(
    r: _Rand,
    cfg: SyntheticConfig,
    cams: tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor],
    N: int,
    need: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(R, t, X, valid, both)``: per pair a pose and ``M = OVERSAMPLE * N`` scene points
    (camera 0) with at least ``need`` visible in both views and ``N`` valid, redrawn (up to 20
    times) for the pairs whose overlap is too small; ValueError if some pair never gets one."""
    K0, wh0, K1, wh1 = cams
    B, dev = K0.shape[0], r.dev
    M = OVERSAMPLE * N
    R = torch.zeros(B, 3, 3, dtype=F64, device=dev)
    t = torch.zeros(B, 3, dtype=F64, device=dev)
    X = torch.zeros(B, M, 3, dtype=F64, device=dev)
    valid = torch.zeros(B, M, dtype=torch.bool, device=dev)
    both = torch.zeros_like(valid)
    todo = torch.ones(B, dtype=torch.bool, device=dev)
    for _ in range(20):
        Rn, tn = _poses(r, cfg, B)
        Xn, vn = _scene(r, cfg, K0, wh0, M)
        X1 = Xn @ Rn.transpose(-1, -2) + tn[:, None]
        bn = vn & (X1[..., 2] > 1e-9) & _inside(_project(X1, K1), wh1)
        take = todo & (bn.sum(1) >= need) & (vn.sum(1) >= N)
        R = torch.where(take[:, None, None], Rn, R)
        t = torch.where(take[:, None], tn, t)
        X = torch.where(take[:, None, None], Xn, X)
        valid = torch.where(take[:, None], vn, valid)
        both = torch.where(take[:, None], bn, both)
        todo = todo & ~take
        if not bool(todo.any()):
            return R, t, X, valid, both
    raise ValueError(
        "could not generate enough points visible in both views; the config gives "
        "(almost) no overlap (check max_rotation_deg, baseline_range, depth_range)"
    )


def _assign_points(
    r: _Rand, both: torch.Tensor, valid: torch.Tensor, needs_both: torch.Tensor, need: torch.Tensor
) -> torch.Tensor:
    """``(B, N)`` index of the scene point of each slot: a random point visible in both views
    where the slot needs one, else a random unused valid point."""
    B, M = both.shape
    dev = both.device
    two = torch.full((B, M), 2.0, dtype=F64, device=dev)
    order1 = torch.argsort(torch.where(both, r.rand(B, M), two), dim=1)
    rank_both = (needs_both.long().cumsum(1) - 1).clamp_min(0)
    sel_both = order1.gather(1, rank_both)
    first_need = torch.arange(M, device=dev)[None] < need[:, None]  # order1's first need[b] are taken
    used = torch.zeros(B, M, dtype=torch.bool, device=dev).scatter_(1, order1, first_need)
    order2 = torch.argsort(torch.where(valid & ~used, r.rand(B, M), two), dim=1)
    rank_other = ((~needs_both).long().cumsum(1) - 1).clamp_min(0)
    return torch.where(needs_both, sel_both, order2.gather(1, rank_other))


def _repeated_outliers(
    r: _Rand, cfg: SyntheticConfig, rep: torch.Tensor, uv0: torch.Tensor, uv1: torch.Tensor, wh1: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Repeated structures on the ``(B, N)`` slots ``rep``: compact groups in image 0, each
    group's true correspondences ``uv1`` shifted by one translation in image 1 (or the opposite
    one when it leaves the image). Returns ``(kpts1, good)``; ``good`` False: both leave it."""
    B, N = rep.shape
    n_rep = rep.sum(1)
    gsize = r.randint(cfg.repeated_group_size[0], cfg.repeated_group_size[1], B)
    n_groups = torch.minimum(torch.div(n_rep + gsize - 1, gsize, rounding_mode="floor").clamp_min(1), n_rep)
    G = int(n_groups.max().item())
    seed_slot = torch.argsort(
        torch.where(rep, r.rand(B, N), torch.full((B, N), 2.0, dtype=F64, device=rep.device)), dim=1
    )[:, :G]
    seed_ok = torch.arange(G, device=rep.device)[None] < n_groups[:, None]
    seeds = _gather(uv0, seed_slot)  # (B, G, 2)
    d2 = ((uv0[:, :, None] - seeds[:, None]) ** 2).sum(-1)
    group = torch.where(seed_ok[:, None], d2, torch.full_like(d2, math.inf)).argmin(-1)  # (B, N)
    length = r.uniform(*cfg.repeated_shift_px, B, G)
    ang = torch.where(
        r.rand(B, G) < 0.5, r.randint(0, 3, B, G).to(F64) * (math.pi / 2), r.uniform(0.0, 2 * math.pi, B, G)
    )
    shift = _gather(length[..., None] * torch.stack([torch.cos(ang), torch.sin(ang)], -1), group)
    k1 = uv1 + shift
    k1 = torch.where(_inside(k1, wh1)[..., None], k1, uv1 - shift)  # the repetition on the other side
    return k1, _inside(k1, wh1)


def _clustered_outliers(r: _Rand, cfg: SyntheticConfig, cl: torch.Tensor, wh1: torch.Tensor) -> torch.Tensor:
    """``(B, N, 2)`` px in image 1 (unclamped) for the slots ``cl``: consecutive groups of
    ``cluster_size`` slots matched into one blob around a uniform centre."""
    B, N = cl.shape
    kmax = N // cfg.cluster_size[0] + 1
    ends = r.randint(cfg.cluster_size[0], cfg.cluster_size[1], B, kmax).cumsum(1)
    rank = (cl.long().cumsum(1) - 1).clamp_min(0)
    group = torch.searchsorted(ends, rank, right=True).clamp_max(kmax - 1)
    centres = r.rand(B, kmax, 2) * (wh1 - 1.0)[:, None]
    radius = r.uniform(*cfg.cluster_radius_px, B, kmax)
    return _gather(centres, group) + _gather(radius, group)[..., None] * r.randn(B, N, 2)


def generate_batch(
    batch_size: int,
    config: SyntheticConfig | Mapping[str, Any] | None = None,
    *,
    seed: int = 0,
    index: int = 0,
    device: torch.device | str | None = None,
    generator: torch.Generator | None = None,
    num_matches: int | None = None,
    with_labels: bool = True,
) -> dict[str, Any]:
    """Generate ``batch_size`` synthetic pairs at once on ``device`` (see the module docstring
    for the keys, shapes and units).

    Args:
        batch_size: number of pairs B.
        config: the distribution (:class:`SyntheticConfig` or a mapping of its fields).
        seed, index: the batch is a pure function of ``(config, batch_size, seed, index)`` and
            the device type (:func:`batch_generator`); e.g. the training step as ``index``.
        device: where to generate (default: the generator's device, else CPU).
        generator: use this ``torch.Generator`` instead of one derived from ``(seed, index)``
            (it must live on ``device``).
        num_matches: N of every pair (default: drawn from ``config.num_matches``).
        with_labels: compute ``labels``, ``x_clean``, ``E`` and ``virtual`` (the OTM, the
            costly part); without, the batch holds the generated matches and poses only.

    Raises:
        ValueError: a wrong argument, or a config whose views (almost) never overlap.
    """
    cfg = _check_args(batch_size, config)
    B = int(batch_size)
    dev, generator = _resolve_generator(device, generator, seed, index)
    r = _Rand(generator, dev)

    K0, wh0 = _cameras(r, cfg, B)
    same = r.rand(B) < cfg.same_camera_prob
    K1, wh1 = _cameras(r, cfg, B)
    K1 = torch.where(same[:, None, None], K0, K1)
    wh1 = torch.where(same[:, None], wh0, wh1)
    if num_matches is None:
        N = int(r.randint(cfg.num_matches[0], cfg.num_matches[1], 1).item())
    elif isinstance(num_matches, bool) or not isinstance(num_matches, (int, np.integer)) or num_matches < 1:
        raise ValueError(f"num_matches: expected a positive integer, got {num_matches!r}")
    else:
        N = int(num_matches)

    kind, needs_both, need = _draw_kinds(r, cfg, B, N)
    R, t, X, valid, both = _draw_pose_and_scene(r, cfg, (K0, wh0, K1, wh1), N, need)
    pts = _gather(X, _assign_points(r, both, valid, needs_both, need))  # (B, N, 3)
    X1 = pts @ R.transpose(-1, -2) + t[:, None]
    uv0 = _project(pts, K0)
    uv1 = _project(X1, K1)
    lo0, hi0 = torch.zeros_like(uv0), (wh0 - 1.0)[:, None].expand_as(uv0)
    lo1, hi1 = torch.zeros_like(uv1), (wh1 - 1.0)[:, None].expand_as(uv1)

    kpts0 = uv0.clone()
    kpts1 = r.rand(B, N, 2) * (wh1 - 1.0)[:, None]  # the uniform outliers, and the fallback of the other kinds

    # inliers: both projections plus pixel noise
    sigma = r.uniform(*cfg.noise_sigma_px, B)
    if cfg.noise_dof is None:
        noise = r.randn(2, B, N, 2)
    else:
        noise = r.student_t(cfg.noise_dof, 2, B, N, 2)
    is_in = (kind == 0)[..., None]
    kpts0 = torch.where(is_in, torch.clamp(uv0 + sigma[:, None, None] * noise[0], lo0, hi0), kpts0)
    kpts1 = torch.where(is_in, torch.clamp(uv1 + sigma[:, None, None] * noise[1], lo1, hi1), kpts1)

    # repeated structures: compact groups in image 0, each shifted by one translation in image 1
    rep = kind == _CODE["repeated"]
    if bool(rep.any()):
        k1, good = _repeated_outliers(r, cfg, rep, uv0, uv1, wh1)
        kpts1 = torch.where((rep & good)[..., None], k1, kpts1)
        kind = torch.where(rep & ~good, _CODE["uniform"], kind)

    # near-miss: just beyond the inlier threshold
    nm = kind == _CODE["near_miss"]
    if bool(nm.any()):
        k1, ok = _near_miss(r, cfg, R, t, K0, K1, uv0, uv1, wh1)
        kpts1 = torch.where((nm & ok)[..., None], k1, kpts1)
        kind = torch.where(nm & ~ok, _CODE["uniform"], kind)

    # near-epipolar: on the true epipolar line, away from the true position
    ne = kind == _CODE["near_epipolar"]
    if bool(ne.any()):
        true1 = torch.where((X1[..., 2] > 1e-9)[..., None], uv1, torch.full_like(uv1, math.nan))
        k1, ok = _near_epipolar(r, cfg, R, t, K0, K1, uv0, true1, wh1)
        kpts1 = torch.where((ne & ok)[..., None], k1, kpts1)
        kind = torch.where(ne & ~ok, _CODE["uniform"], kind)

    # clustered: consecutive groups of cluster_size slots matched into one blob of image 1
    cl = kind == _CODE["clustered"]
    if bool(cl.any()):
        kpts1 = torch.where(cl[..., None], torch.clamp(_clustered_outliers(r, cfg, cl, wh1), lo1, hi1), kpts1)

    return _finish_batch(r, cfg, (seed, index), (kpts0, kpts1, pts, kind, sigma), (K0, K1, R, t, wh0, wh1), with_labels)


def _finish_batch(
    r: _Rand,
    cfg: SyntheticConfig,
    seed_index: tuple[int, int],
    matches: tuple[torch.Tensor, ...],
    geometry: tuple[torch.Tensor, ...],
    with_labels: bool,
) -> dict[str, Any]:
    """Side information (Lowe ratios, mutual flags), the shuffle of the matches, the unit ``t``
    and the labels: the batch dict of :func:`generate_batch`."""
    kpts0, kpts1, pts, kind, sigma = matches
    K0, K1, R, t, wh0, wh1 = geometry
    B, N = kind.shape
    dev = kind.device
    seed, index = seed_index
    gen_inlier = kind == 0
    ratios = torch.where(gen_inlier, r.beta(*cfg.ratio_beta_inlier, B, N), r.beta(*cfg.ratio_beta_outlier, B, N))
    ratios = ratios.clamp(1e-3, 1.0)
    p_mutual = torch.where(gen_inlier, cfg.mutual_prob_inlier, cfg.mutual_prob_outlier)
    mutual = r.rand(B, N) < p_mutual

    # shuffle the matches, normalize t
    perm = torch.argsort(r.rand(B, N), dim=1)
    kpts0, kpts1, pts = _gather(kpts0, perm), _gather(kpts1, perm), _gather(pts, perm)
    kind, ratios, mutual = kind.gather(1, perm), ratios.gather(1, perm), mutual.gather(1, perm)
    scale = t.norm(dim=-1)
    t = t / scale[:, None]
    k0f, k1f = kpts0.float(), kpts1.float()
    out: dict[str, Any] = {
        "name": [f"synthetic-torch/{seed}-{index}-{b}" for b in range(B)],
        "kpts0": k0f,
        "kpts1": k1f,
        "K0": K0,
        "K1": K1,
        "R": R,
        "t": t,
        "ratios": ratios.float(),
        "mutual": mutual,
        "image_size0": wh0.float(),
        "image_size1": wh1.float(),
        "mask": torch.ones(B, N, dtype=torch.bool, device=dev),
        "num_matches": torch.full((B,), N, dtype=torch.long, device=dev),
        "gen_inlier": kind == 0,
        "gen_kind": kind.to(torch.int8),
        "points3d": pts / scale[:, None, None],
        "noise_sigma_px": sigma,
    }
    x64 = _x64(out)
    out["x"] = x64.float()
    if with_labels:
        out.update(label_batch(x64, R, t, cfg.inlier_threshold))
    return out


def label_batch(x: torch.Tensor, R: torch.Tensor, t: torch.Tensor, threshold: float = 3e-3) -> dict[str, torch.Tensor]:
    """OTM ground truth (paper Sec. 3.1 and 4.1) of a batch, on ``x``'s device: ``E (B, 3, 3)`` f64 (unit norm),
    ``labels (B, N)`` bool, ``x_clean (B, N, 4)`` f32 and ``virtual (B, 400, 4)`` f32, from
    normalized matches ``x (B, N, 4)`` and ``T_0to1`` ``R (B, 3, 3)``, ``t (B, 3)`` (float64)."""
    E = essential_from_pose(R.double(), t.double())
    labels, x_clean = inlier_labels(E, x.double(), R.double(), t.double(), threshold=threshold)
    return {"E": E, "labels": labels, "x_clean": x_clean.float(), "virtual": virtual_points(E).float()}


class TorchSyntheticPairs:
    """An unbounded stream of synthetic batches made on the fly: batch ``index`` of ``B`` pairs
    is :func:`generate_batch` ``(B, config, seed=seed, index=index, device=device)``.

    Args:
        config: :class:`SyntheticConfig` or a mapping of its fields.
        seed: non-negative integer; the stream's identity.
    """

    def __init__(self, config: SyntheticConfig | Mapping[str, Any] | None = None, seed: int = 0) -> None:
        self.config = _check_args(1, config)
        batch_generator(seed, 0)  # validates the seed
        self.seed = int(seed)

    def batch(
        self, batch_size: int, index: int, device: torch.device | str = "cpu", max_matches: int = 0
    ) -> dict[str, Any]:
        """Batch ``index`` on ``device``; ``max_matches > 0`` keeps the first ``max_matches``
        matches of every pair (a uniformly random subset: the matches are shuffled)."""
        out = generate_batch(batch_size, self.config, seed=self.seed, index=index, device=device, with_labels=False)
        if max_matches and out["x"].shape[1] > max_matches:
            for k in ("kpts0", "kpts1", "ratios", "mutual", "mask", "gen_inlier", "gen_kind", "points3d", "x"):
                out[k] = out[k][:, :max_matches]
            out["num_matches"] = out["num_matches"].clamp_max(max_matches)
        out.update(label_batch(_x64(out), out["R"], out["t"], self.config.inlier_threshold))
        return out


def _x64(batch: Mapping[str, Any]) -> torch.Tensor:
    """Float64 normalized matches of the batch's float32 keypoints (as the labels use them)."""
    return torch.cat(
        [to_normalized(batch["kpts0"].double(), batch["K0"]), to_normalized(batch["kpts1"].double(), batch["K1"])], -1
    )
