"""The estimation core shared by every entry point: NACNet on normalized matches, then the pose,
the checks, the refinement and the quality score, batched (paper Sec. 3).

:func:`estimate_normalized` takes an :class:`~nacnet.inference.options.InferenceOptions` and
runs, in order: input checks -> subsample (:func:`_network`) -> forward -> solve (pose from E by
the cheirality test on the predicted inliers, paper Sec. 4.1) -> rescore (Sampson scores of the
matches the network did not see) -> checks (:data:`nacnet.inference.checks.CHECKS`) -> refine
(:mod:`nacnet.refine`) -> quality (:mod:`nacnet.quality`) -> result. :func:`estimate_from_normalized`
is the same with the options as keyword arguments (the public signature of :mod:`nacnet.api`).
"""

from __future__ import annotations

import math
from typing import Any

import torch

from nacnet.geometry import essential_from_pose
from nacnet.inference.checks import (
    PairStats,
    degeneracy_stats,
    failure_reason,
    pose_warning,
    subsample_note,
    untrusted_reason,
)
from nacnet.inference.forward import _compact, _forward_chunked, _score_unsampled, _side_batch, _subsample_order
from nacnet.inference.options import MAX_MATCHES, MIN_MATCHES, InferenceOptions, check_refine
from nacnet.inference.protocol import MIN_INLIERS, OUTLIER_PROB_THRESHOLD, pose_from_prediction
from nacnet.inference.threads import bounded_threads
from nacnet.inference.validation import _check_magnitude
from nacnet.models.nacnet import NACNet
from nacnet.quality import quality_features, quality_score
from nacnet.refine import refine_poses, select_trusted
from nacnet.timing import stage

__all__ = ["estimate_from_normalized", "estimate_normalized"]

_pose_from_prediction = stage("pose: decompose E + cheirality")(pose_from_prediction)


def _check_inputs(x: Any, model: Any) -> None:
    """ValueError for a non-NACNet model or an ``x`` that is not a floating ``(B, N, 4)`` tensor."""
    if not isinstance(model, NACNet):
        raise ValueError(f"model: expected a nacnet.NACNet, got {type(model).__name__}")
    if not torch.is_tensor(x) or x.dim() != 3 or x.shape[-1] != 4 or not x.is_floating_point():
        raise ValueError(
            f"x: expected a floating (B, N, 4) tensor of normalized matches, got "
            f"{tuple(x.shape) if torch.is_tensor(x) else type(x).__name__}"
        )


def _prepare(x: torch.Tensor, model: NACNet, mask: Any) -> tuple[torch.Tensor, torch.Tensor]:
    """``x`` on the model's device and its ``(B, N)`` bool mask (None: all real); ValueError for
    a wrong mask or NaN / inf / huge values at real matches."""
    dev = next(model.parameters()).device
    B, N, _ = x.shape
    x = x.to(dev)
    if mask is None:
        mask = torch.ones(B, N, dtype=torch.bool, device=dev)
    else:
        if not torch.is_tensor(mask) or tuple(mask.shape) != (B, N):
            raise ValueError(
                f"mask: expected a (B, N) = {(B, N)} bool tensor, got "
                f"{tuple(mask.shape) if torch.is_tensor(mask) else type(mask).__name__}"
            )
        mask = mask.to(dev).bool()
    if not bool(torch.isfinite(torch.where(mask[..., None], x, torch.zeros_like(x))).all()):
        raise ValueError("x: normalized matches contain NaN or inf")
    _check_magnitude(x, mask, "x: normalized matches")
    return x, mask


def _network(
    x: torch.Tensor, mask: torch.Tensor, model: NACNet, side: dict[str, torch.Tensor], opts: InferenceOptions
) -> dict[str, Any]:
    """Subsample (``opts.max_matches``, seeded per pair), then the forward pass: the network's
    input ``xs``, ``ms`` (``(B, M, 4)``, ``(B, M)``), the column ``order`` (None: no subsample),
    its outputs ``pred`` and ``E_raw`` (float64) and the predicted inliers ``inl_s``."""
    B = x.shape[0]
    pdtype = next(model.parameters()).dtype
    order, M = _subsample_order(mask, opts.max_matches, opts.seed)
    if order is None:
        xs, ms = x, mask
    else:
        xs = torch.gather(x, 1, order[..., None].expand(B, M, 4))
        ms = torch.arange(M, device=x.device)[None] < mask.sum(1).clamp(max=opts.max_matches)[:, None]
        side = {k: torch.gather(v, 1, order) for k, v in side.items()}
    pred = _forward_chunked(model, xs.to(pdtype), ms, side, opts.cpu_chunk_matches)
    inl_s = (pred["prob_outlier"] < OUTLIER_PROB_THRESHOLD) & ms
    return {"order": order, "M": M, "xs": xs, "ms": ms, "pred": pred, "E_raw": pred["E"].double(), "inl_s": inl_s}


def _rescore(x: torch.Tensor, mask: torch.Tensor, net: dict[str, Any], tau: float) -> dict[str, torch.Tensor]:
    """Per-match outputs over all N columns: the network's where it ran; elsewhere (a subsampled
    pair's other matches) the Sampson scores of :func:`_score_unsampled`, confidence 0."""
    ms, xs, pred, order = net["ms"], net["xs"], net["pred"], net["order"]
    p_out = pred["prob_outlier"]
    scores_s = torch.where(ms, 1.0 - p_out, torch.zeros_like(p_out)).float()
    conf_s = torch.where(ms, pred["confidence"], torch.zeros_like(p_out)).float()
    xd_s = torch.where(ms[..., None], pred["x_denoised"].to(x.dtype), xs)
    if order is None:
        return {"inliers": net["inl_s"], "scores": scores_s, "confidence": conf_s, "x_denoised": xd_s, "sampled": mask}
    B, N = mask.shape
    M = net["M"]
    scores, inliers, corr = _score_unsampled(x.double(), mask, net["E_raw"], tau)
    xd = torch.where(inliers[..., None], corr.to(x.dtype), x)
    conf = torch.zeros(B, N, dtype=torch.float32, device=x.device)
    sampled = torch.zeros(B, N, dtype=torch.bool, device=x.device)
    # the network's outputs where it ran; order is a permutation per row, so the scatter
    # indices are unique (columns past a pair's count point at its padding)
    for dst, src in ((scores, scores_s), (conf, conf_s)):
        dst.scatter_(1, order, torch.where(ms, src, dst.gather(1, order)))
    inliers = inliers.scatter(1, order, torch.where(ms, net["inl_s"], inliers.gather(1, order)))
    sampled = sampled.scatter(1, order, ms)
    o4 = order[..., None].expand(B, M, 4)
    xd = xd.scatter(1, o4, torch.where(ms[..., None], xd_s, xd.gather(1, o4)))
    return {"inliers": inliers, "scores": scores, "confidence": conf, "x_denoised": xd, "sampled": sampled}


def _reasons(
    count: torch.Tensor,
    pose: dict[str, torch.Tensor],
    E_raw: torch.Tensor,
    stats: dict[str, torch.Tensor] | None,
    focal: torch.Tensor | None,
    subsampled: bool,
    opts: InferenceOptions,
) -> tuple[list[str], list[str]]:
    """Per pair, the failure reason (the first failed row of ``CHECKS``; "" on success) and the
    warning on a pose that passed (plus the subsample note)."""
    B = count.shape[0]
    counts = count.tolist()
    n_in, n_good = pose["num_inliers"].tolist(), pose["num_cheirality"].tolist()
    finite = torch.isfinite(E_raw).all(-1).all(-1).tolist()
    succ = (pose["success"] & (count >= MIN_MATCHES)).tolist()
    st = {k: v.tolist() for k, v in stats.items()} if stats is not None else None
    foc = focal.tolist() if focal is not None else [None] * B
    reasons: list[str] = []
    warns: list[str] = []
    for b in range(B):
        p = PairStats(
            n=counts[b],
            n_in=n_in[b],
            n_good=n_good[b],
            finite=finite[b],
            protocol_ok=succ[b],
            min_inliers=opts.min_inliers,
            focal=foc[b],
            stats=None if st is None else {k: v[b] for k, v in st.items()},
        )
        reason = failure_reason(p)
        warn = "" if reason else pose_warning(p)
        if subsampled and opts.max_matches is not None and p.n > opts.max_matches:
            note = subsample_note(opts.max_matches, p.n, opts.seed)
            warn = f"{warn}; {note}" if warn else note
        reasons.append(reason)
        warns.append(warn)
    return reasons, warns


def _nan_where(drop: torch.Tensor, *vs: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """Each ``v (B, ...)`` with NaN in the rows where ``drop (B,)`` is True."""
    return tuple(torch.where(drop.view(-1, *[1] * (v.dim() - 1)), torch.full_like(v, math.nan), v) for v in vs)


def _refine(
    x64: torch.Tensor,
    mask: torch.Tensor,
    pose: dict[str, torch.Tensor],
    ok: torch.Tensor,
    per_match: dict[str, torch.Tensor],
    focal: torch.Tensor | None,
    warns: list[str],
    opts: InferenceOptions,
) -> dict[str, torch.Tensor]:
    """The linear pose (NaN where not ``ok``) and, with ``opts.refine``, its refinement on the
    matches the network trusts (beyond the paper); fallbacks are appended to ``warns``."""
    B = ok.shape[0]
    nan = torch.full_like(pose["R"], math.nan)
    eye = torch.eye(3, dtype=pose["R"].dtype, device=ok.device)
    R_lin = torch.where(ok[:, None, None], pose["R"], nan)
    t_lin = torch.where(ok[:, None], pose["t"], torch.full_like(pose["t"], math.nan))
    if opts.refine:
        sel = select_trusted(per_match["confidence"], per_match["inliers"], per_match["sampled"])
        ref = refine_poses(
            x64,
            torch.where(ok[:, None, None], R_lin, eye),
            torch.where(ok[:, None], t_lin, 1.0),
            sel,
            ok,
            mask,
            focal,
            min_support=opts.min_inliers,
        )
        R = torch.where(ok[:, None, None], ref["R"], nan)
        t = torch.where(ok[:, None], ref["t"], torch.full_like(t_lin, math.nan))
        refined = ref["refined"] & ok
        for b, fb in enumerate(ref["fallback"]):
            if fb and ok[b]:
                warns[b] = f"{warns[b]}; {fb}" if warns[b] else fb
    else:
        R, t, refined = R_lin, t_lin, torch.zeros(B, dtype=torch.bool, device=ok.device)

    def _E(Rm: torch.Tensor, tv: torch.Tensor) -> torch.Tensor:
        Em = essential_from_pose(
            torch.where(ok[:, None, None], Rm, eye), torch.where(ok[:, None], tv, torch.ones_like(tv))
        )
        return torch.where(ok[:, None, None], Em, nan)

    return {
        "R": R,
        "t": t,
        "E": _E(R, t),
        "R_lin": R_lin,
        "t_lin": t_lin,
        "E_lin": _E(R_lin, t_lin),
        "refined": refined,
    }


def _quality(
    x64: torch.Tensor,
    mask: torch.Tensor,
    per_match: dict[str, torch.Tensor],
    poses: dict[str, torch.Tensor],
    net: dict[str, Any],
    n_chei: torch.Tensor,
    ok: torch.Tensor,
    focal: torch.Tensor | None,
) -> tuple[dict[str, torch.Tensor], torch.Tensor, torch.Tensor]:
    """:mod:`nacnet.quality`'s features and score of each returned pose, and its support."""
    feats = quality_features(
        x64,
        mask,
        per_match["sampled"],
        per_match["inliers"].sum(1),
        n_chei,
        per_match["scores"],
        per_match["confidence"],
        poses["E"],
        net["E_raw"],
        net["pred"]["E_prev"].double(),
        poses["R_lin"],
        poses["t_lin"],
        poses["R"],
        poses["t"],
        focal,
    )
    quality = quality_score(feats, ok)
    support = torch.where(ok, torch.expm1(feats["log_support"]).round().long(), 0)
    return feats, quality, support


def _untrust(
    reasons: list[str],
    quality: torch.Tensor,
    support: torch.Tensor,
    n_in: torch.Tensor,
    ok: torch.Tensor,
    poses: dict[str, torch.Tensor],
    opts: InferenceOptions,
) -> torch.Tensor:
    """With ``checks``, fail the poses whose quality is below ``opts.min_quality`` (their reason
    set, their pose NaN, in place in ``reasons`` / ``poses``); returns the new ``ok``."""
    if not (opts.checks and opts.min_quality > 0):
        return ok
    q_l = quality.tolist()
    low = [b for b in range(len(reasons)) if not reasons[b] and q_l[b] < opts.min_quality]
    for b in low:
        reasons[b] = untrusted_reason(q_l[b], opts.min_quality, int(support[b]), int(n_in[b]))
    if not low:
        return ok
    gone = torch.zeros(len(reasons), dtype=torch.bool, device=ok.device)
    gone[low] = True
    ok = ok & ~gone
    for k in ("R", "t", "E", "R_lin", "t_lin", "E_lin"):
        (poses[k],) = _nan_where(gone, poses[k])
    poses["refined"] = poses["refined"] & ok
    return ok


def estimate_normalized(
    x: torch.Tensor,
    model: NACNet,
    options: InferenceOptions,
    mask: torch.Tensor | None = None,
    *,
    focal: torch.Tensor | None = None,
    ratios: Any = None,
    mutual: Any = None,
) -> dict[str, Any]:
    """:func:`estimate_from_normalized` with its settings in ``options`` (resolved once by
    :meth:`InferenceOptions.resolve`; ``options.device`` and ``options.precision`` are not read
    here: ``model`` is already the model to run). Same arguments, result and errors."""
    with bounded_threads(options.threads), torch.inference_mode():
        _check_inputs(x, model)
        x, mask = _prepare(x, model, mask)
        side = _side_batch(model, ratios, mutual, mask, next(model.parameters()).dtype)
        count = mask.sum(1)
        net = _network(x, mask, model, side, options)
        # pose and checks only look at the predicted inliers: compact them first (the cheirality
        # test triangulates every column it is given, 4 candidates x a 4x4 eigen-solve per match)
        x_in, m_in = _compact(net["xs"].double(), net["inl_s"])
        pose = _pose_from_prediction(net["E_raw"], x_in, m_in, options.min_inliers)
        per_match = _rescore(x, mask, net, float(model.conf["noise_scale"]))
        stats = degeneracy_stats(x_in, m_in, net["E_raw"]) if options.checks else None
        reasons, warns = _reasons(count, pose, net["E_raw"], stats, focal, net["order"] is not None, options)
        ok = torch.tensor([not r for r in reasons], dtype=torch.bool, device=x.device)
        x64 = x.double()
        poses = _refine(x64, mask, pose, ok, per_match, focal, warns, options)
        n_chei = torch.where(ok, pose["num_cheirality"], 0)
        feats, quality, support = _quality(x64, mask, per_match, poses, net, n_chei, ok, focal)
        ok = _untrust(reasons, quality, support, pose["num_inliers"], ok, poses, options)
        return {
            "E": poses["E"],
            "R": poses["R"],
            "t": poses["t"],
            "E_raw": net["E_raw"],
            "E_linear": poses["E_lin"],
            "R_linear": poses["R_lin"],
            "t_linear": poses["t_lin"],
            "refined": poses["refined"],
            "support": support,
            "quality": quality,
            "quality_features": feats,
            "inliers": per_match["inliers"],
            "scores": per_match["scores"],
            "confidence": per_match["confidence"],
            "x_denoised": per_match["x_denoised"],
            "sampled": per_match["sampled"],
            "num_matches": count,
            "num_inliers": per_match["inliers"].sum(1),
            "num_cheirality": torch.where(ok, pose["num_cheirality"], 0),
            "success": ok,
            "reason": reasons,
            "warning": warns,
        }


def estimate_from_normalized(
    x: torch.Tensor,
    model: NACNet,
    mask: torch.Tensor | None = None,
    *,
    max_matches: int | None = MAX_MATCHES,
    seed: int = 0,
    min_inliers: int = MIN_INLIERS,
    checks: bool = True,
    focal: torch.Tensor | None = None,
    ratios: Any = None,
    mutual: Any = None,
    refine: bool = True,
    min_quality: float | None = None,
) -> dict[str, Any]:
    """The core shared by every entry point: NACNet on normalized matches, then pose and checks.

    Runs the network once for the whole batch under ``torch.inference_mode`` on the model's
    device (on a CPU in cache-sized chunks of pairs), with :func:`nacnet.inference.inference_threads`
    torch threads; no Python loop over matches (and none over pairs except to write the reasons).
    Pipeline (paper Sec. 3): inliers = outlier probability < 0.5; E from the last block's weighted
    eight-point (Eq. 2-3); (R, t) by the cheirality test on the inliers in the original
    coordinates (Sec. 4.1); the checks of :data:`nacnet.inference.checks.CHECKS`.

    Args:
        x: ``(B, N, 4)`` normalized matches ``(p, q, p~, q~)`` (view 0 first; ``K^-1 [u, v, 1]``),
            any float dtype; moved to the model's device and dtype.
        model: a :class:`nacnet.NACNet`.
        mask: ``(B, N)`` bool, True for real matches (None: all real).
        max_matches: the network sees at most this many matches per pair (None: no cap); larger
            pairs are subsampled (:mod:`nacnet.api`, "Large N").
        seed: seed of the subsampling.
        min_inliers: fewer predicted inliers than this (or fewer in front of both cameras, with
            ``checks``) is a failure.
        checks: run the degeneracy checks (False: the lineage's protocol only, as the benchmark
            needs).
        focal: ``(B,)`` mean focal length in pixels, only to quote pixel equivalents in reasons.
        ratios, mutual: ``(B, N)`` side information (Lowe ratios in ``[0, 1]``, bool flags; values
            at padding are ignored), needed by a model with ``side_info`` (else ValueError),
            ignored by a 4-channel model (but validated when given).
        refine: refine the linear pose on the matches the network trusts
            (:func:`nacnet.refine.refine_poses`, beyond the paper); False: the paper's output
            (the weighted eight-point's pose).
        min_quality: with ``checks``, a pose whose ``quality`` (:mod:`nacnet.quality`) is below
            this fails (reason ``"untrusted: ..."``); None: :data:`nacnet.quality.QUALITY_MIN`;
            0 keeps every pose. Not applied with ``checks=False``.
    Returns:
        dict of batched tensors on the model's device (``B`` pairs, ``N`` columns as the input):
        ``E, R (B, 3, 3)``, ``t (B, 3)`` (float64; NaN where ``success`` is False; ``E = [t]x R``,
        ``T_0to1``: X1 = R X0 + t, ``|t| = 1``), ``E_raw (B, 3, 3)`` (network output),
        ``inliers (B, N)`` bool, ``scores (B, N)``, ``confidence (B, N)``, ``x_denoised (B, N, 4)``
        (equal to ``x`` on padding), ``sampled (B, N)`` bool (seen by the network),
        ``num_matches``, ``num_inliers``, ``num_cheirality`` ``(B,)`` int64, ``success (B,)``
        bool; ``E_linear, R_linear, t_linear`` (the weighted eight-point's pose, NaN where
        ``success`` is False), ``refined (B,)`` bool (the returned pose is the refined one),
        ``support (B,)`` int64 (matches within 1 px Sampson of E, NaN-pose rows 0),
        ``quality (B,)`` float64 in ``[0, 1]`` (0 without a pose), ``quality_features`` (dict of
        ``(B,)``); and lists of B strings ``reason`` and ``warning``.
    Raises:
        ValueError: a bad option, model, ``x``, ``mask`` or side information (the message names it).
    """
    check_refine(refine, min_quality)
    _check_inputs(x, model)
    opts = InferenceOptions.resolve(
        max_matches=max_matches,
        seed=seed,
        min_inliers=min_inliers,
        checks=checks,
        refine=refine,
        min_quality=min_quality,
    )
    return estimate_normalized(x, model, opts, mask, focal=focal, ratios=ratios, mutual=mutual)
