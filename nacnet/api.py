"""User API: relative pose of calibrated image pairs from pixel matches, with NACNet.

The public surface; the estimation core is :mod:`nacnet.inference` (below this module and
:mod:`nacnet.eval`), whose names are re-exported here. Three entry points share one core:

- :func:`estimate_relative_pose`: one pair, pixel keypoints ``(N, 2)`` and 3x3 intrinsics in,
  a PoseLib-style info dict out;
- :func:`estimate_relative_pose_batch`: many pairs at once (a list of ``(N_i, 2)`` arrays or
  padded ``(B, N, 2)`` tensors with a mask), one network call for the batch;
- :func:`estimate_from_normalized`: the core, on normalized matches ``x (B, N, 4)`` with a
  ``mask``; returns batched tensors (``checks=False``: the lineage's evaluation protocol).

Coordinates: keypoints in pixels (OpenCV convention, integer coordinates at pixel centres),
intrinsics ``K`` in pixels; the network sees normalized coordinates ``K^-1 [u, v, 1]``
(computed once, float64). The pose is ``T_0to1``: ``X1 = R X0 + t``, ``|t| = 1``, and
``E = [t]x R`` so that ``x1^T E x0 = 0`` for normalized points.

Pipeline (paper Sec. 3): NACNet under ``torch.inference_mode`` -> inliers = outlier probability
< 0.5 -> E from the last block's weighted eight-point on the denoised matches (Eq. 2-3) ->
(R, t) by the cheirality test of ``cv2.recoverPose`` on the inliers, in the original coordinates
(Sec. 4.1, :func:`nacnet.inference.pose_from_prediction`) -> the degeneracy checks. Beyond the
paper, by default (``refine=True``): the refinement of that linear pose on the matches the network
trusts (:mod:`nacnet.refine`) and the pose's quality score (:mod:`nacnet.quality`; a pose below
``min_quality`` fails with reason ``"untrusted: ..."``). ``refine=False`` gives the paper's
linear pose, kept in ``E_linear``, ``R_linear``, ``t_linear`` either way.

Result dict (one per pair; numpy; keys :data:`RESULT_KEYS`)::

    E (3, 3), R (3, 3), t (3,)  float64, the pose (E unit Frobenius norm); None unless success
    E_raw (3, 3)        the network's weighted eight-point output (not exactly essential);
                        None when not finite or when the network was not run (< 8 matches)
    inliers (N,) bool   outlier probability < 0.5 ("Large N" for the non-sampled matches)
    scores (N,) float32 inlier probability; confidence (N,) float32: eight-point weights
    kpts0_denoised, kpts1_denoised (N, 2) float32   denoised matches, pixels
    num_matches, num_inliers, num_cheirality (int)
    success (bool), reason (str: "" on success, else why), warning (str: "" or a caveat)
    E_linear, R_linear, t_linear   the weighted eight-point's pose before the refinement
    refined (bool), support (int: matches within 1 px Sampson of E), quality (float in [0, 1])

Modes: ``mode="nacnet"`` (default; alias ``"ransac-free"``) the pipeline above;
``mode="hybrid"`` (beyond the paper, :mod:`nacnet.hybrid`) the same network call, then the
matches the network trusts, in score order, go to PoseLib's LO-RANSAC (extra keys
:data:`nacnet.hybrid.HYBRID_KEYS`).

Input policies (bad input raises ``ValueError`` naming the argument and what was expected;
:mod:`nacnet.inference.validation`):

- keypoints: numpy, torch (any device) or nested lists, ``(N, 2)``; float16 / bfloat16 /
  integer input is converted to float64; bool, complex, object and string dtypes, ragged
  lists, other shapes, NaN / inf rows and ``len(kpts0) != len(kpts1)`` are errors;
- intrinsics: ``(3, 3)``, finite, upper triangular with last row ``(0, 0, 1)``, ``fx, fy > 0``
  (skew allowed), entries at most :data:`MAX_INTRINSIC` in magnitude; normalized keypoints
  beyond :data:`MAX_NORMALIZED` are an error (keypoints and K not in the same pixels);
- fewer than 8 matches: no error, ``success=False`` with a reason (the network is not run);
- side information (``ratios``, ``mutual``; read only by a model built with ``side_info``,
  beyond the paper, ``docs/usage.md``): ``ratios (N,)`` Lowe ratios ``d1 / d2`` in ``[0, 1]``
  (up to ``1 + RATIO_TOL`` is rounding, taken as 1), ``mutual (N,)`` bool or 0 / 1 flags; a
  model that reads a channel and is called without it raises ``ValueError``.

Degeneracy checks (``checks=True``; on the predicted inliers, normalized units): the table
:data:`nacnet.inference.checks.CHECKS`, evaluated in order, the first failed row giving the
reason: too few matches, non-finite E, fewer than ``min_inliers`` inliers, collinear inliers
(:data:`MIN_SPREAD`), E inconsistent with its inliers (:data:`INCONSISTENT_MIN`), pure rotation
and planar scene (a rotation / homography fits within :data:`DEGENERATE_RATIO` x the Sampson
distance + :data:`DEGENERATE_ABS`), rank < 8, too few inliers in front of both cameras. A pose
with a weak cheirality majority or fewer than :data:`FEW_INLIERS` inliers carries a
``warning``. With ``checks=False`` only the lineage's protocol applies (paper Sec. 4.1).

Large N: the network is a set function, so a pair is never cut into chunks. A pair with more
than ``max_matches`` (default :data:`MAX_MATCHES`) matches is subsampled (seeded by ``seed``,
per pair), with a ``warnings.warn``; each other match is scored ``1 / (1 + d^2 / tau^2)`` from
its Sampson distance ``d`` to the network's E (``tau``: the model's ``noise_scale``, the paper's
inlier threshold, Sec. 4.6), is an inlier iff ``d < tau``, is denoised by its first-order
(Sampson) correction when an inlier, and has confidence 0.

Thresholds and their calibration: ``docs/inference-notes.md``.
"""

from __future__ import annotations

from typing import Any

import torch

from nacnet.hybrid import apply_hybrid, resolve_mode
from nacnet.inference import (
    CPU_CHUNK_MATCHES,
    DEGENERATE_ABS,
    DEGENERATE_RATIO,
    FEW_INLIERS,
    INCONSISTENT_MIN,
    MAX_INTRINSIC,
    MAX_MATCHES,
    MAX_NORMALIZED,
    MIN_INLIERS,  # noqa: F401 - re-exported: a name of nacnet.api before the inference layer
    MIN_MATCHES,
    MIN_SPREAD,
    RANK_RTOL,  # noqa: F401 - re-exported (as MIN_INLIERS)
    RATIO_TOL,
    RESULT_KEYS,
    WEAK_CHEIRALITY,  # noqa: F401 - re-exported (as MIN_INLIERS)
    InferenceOptions,
    bounded_threads,
    check_intrinsics,
    check_keypoints,
    check_side_info,
    estimate_from_normalized,
    estimate_packed,
    estimate_pair,
    few_inliers_warning,
    get_default_model,
    inference_threads,
    pack_batch,
    resolve_model,
    single_pair_inputs,
    stack_intrinsics,
)
from nacnet.inference.forward import _forward_chunked  # noqa: F401 - re-exported (tests/test_quality.py)
from nacnet.inference.validation import _as_tensor, _side_info_needed
from nacnet.models.nacnet import NACNet

__all__ = [
    "MIN_MATCHES",
    "MAX_MATCHES",
    "MIN_SPREAD",
    "DEGENERATE_RATIO",
    "DEGENERATE_ABS",
    "INCONSISTENT_MIN",
    "FEW_INLIERS",
    "RESULT_KEYS",
    "estimate_relative_pose",
    "estimate_relative_pose_batch",
    "estimate_from_normalized",
    "get_default_model",
    "check_keypoints",
    "check_intrinsics",
    "CPU_CHUNK_MATCHES",
    "MAX_NORMALIZED",
    "MAX_INTRINSIC",
    "RATIO_TOL",
    "check_side_info",
    "inference_threads",
    "few_inliers_warning",
]


def _options(
    device: Any,
    precision: Any,
    max_matches: Any,
    seed: Any,
    min_inliers: Any,
    checks: Any,
    refine: Any,
    min_quality: Any,
) -> InferenceOptions:
    """The entry points' arguments resolved once (``NACNET_THREADS``, defaults); the CPU chunk
    size is this module's :data:`CPU_CHUNK_MATCHES`, read at the call."""
    return InferenceOptions.resolve(
        device=device,
        precision=precision,
        max_matches=max_matches,
        seed=seed,
        min_inliers=min_inliers,
        checks=checks,
        refine=refine,
        min_quality=min_quality,
        cpu_chunk_matches=CPU_CHUNK_MATCHES,
    )


def estimate_relative_pose(
    kpts0: Any,
    kpts1: Any,
    K0: Any,
    K1: Any,
    model: NACNet | None = None,
    device: str | torch.device | None = None,
    *,
    ratios: Any = None,
    mutual: Any = None,
    max_matches: int | None = MAX_MATCHES,
    seed: int = 0,
    min_inliers: int = MIN_INLIERS,
    checks: bool = True,
    precision: str | None = None,
    refine: bool = True,
    min_quality: float | None = None,
    mode: str = "nacnet",
    hybrid: Any = None,
) -> dict[str, Any]:
    """Relative pose of one calibrated pair from its pixel matches, with NACNet.

    Args:
        kpts0, kpts1: ``(N, 2)`` pixel keypoints of the N matches (view 0, view 1), OpenCV
            convention (integer coordinates at pixel centres); numpy, torch or nested lists.
            Integer / float16 input is converted; see "Input policies" above.
            Pass all (unfiltered) matches: the network was trained on them.
        K0, K1: ``(3, 3)`` intrinsics in pixels.
        model: a :class:`nacnet.NACNet` (e.g. from :func:`nacnet.load_pretrained`); None loads
            the shipped weights once per device.
        device: where to run (default: the model's device; with ``model=None``, CUDA if
            available). Must match the model's device when both are given.
        ratios: ``(N,)`` Lowe ratios ``d1 / d2`` of the matches (nearest / second-nearest
            descriptor distance, in ``[0, 1]``); mutual: ``(N,)`` bool mutual-nearest-neighbour
            flags. Needed by a side-information model (``model.conf["side_info"]``, e.g.
            ``["ratio", "mutual"]``), ignored by a 4-channel one; :func:`nacnet.match_images`
            returns both (``ratios=m["ratios"], mutual=m["mutual"]``).
        max_matches: the network sees at most this many matches (None: no cap); see "Large N".
        seed: seed of that subsampling.
        min_inliers: fewer predicted inliers (or inliers in front of both cameras) fail.
        checks: the degeneracy checks ("Degeneracy checks" above); False: the lineage's protocol only.
        precision: ``"fp32"``, ``"bf16"`` or ``"auto"`` for this call (None: the model's own
            setting, :meth:`nacnet.NACNet.set_precision`; the shipped model loads with
            ``"auto"``: bf16 where the CPU / GPU has bf16 matrix instructions). The pose and
            every check run in float64 either way; see ``docs/usage.md``, "Precision".
        refine: refine the network's linear pose (default, beyond the paper; :mod:`nacnet.refine`,
            ``docs/usage.md``, "Refinement"); False: the paper's raw output (the weighted
            eight-point's pose). With ``mode="hybrid"`` it sets the RANSAC-free pose the hybrid
            falls back to.
        min_quality: a pose with ``quality`` below this is returned as ``success=False``
            (reason ``"untrusted: ..."``); None: :data:`nacnet.quality.QUALITY_MIN`; 0: keep every
            pose that passes the checks. RANSAC-free poses only (``mode="nacnet"``, and the
            hybrid's fallback).
        mode: ``"nacnet"`` (default; alias ``"ransac-free"``: the network's RANSAC-free pose,
            refined unless ``refine=False``) or ``"hybrid"`` (beyond the paper: the network's
            inlier probabilities choose and order the matches for PoseLib's five-point
            LO-RANSAC, :mod:`nacnet.hybrid`; more accurate with the shipped weights today, see
            ``docs/usage.md``, "Hybrid mode"; falls back to the RANSAC-free pose with a warning
            where PoseLib finds no model).
        hybrid: options of the hybrid mode, a :class:`nacnet.hybrid.HybridOptions` or a dict of
            its fields (None: the defaults chosen on the validation scenes); only with
            ``mode="hybrid"``.
    Returns:
        dict with the keys :data:`RESULT_KEYS` ("Result dict" above): ``E, R, t`` (X1 = R X0 + t,
        ``|t| = 1``; None unless ``success``), ``inliers (N,)`` bool, ``scores (N,)``,
        ``kpts0_denoised, kpts1_denoised (N, 2)`` pixels, ``num_inliers``, ``success``,
        ``reason``, ...; with ``mode="hybrid"`` also :data:`nacnet.hybrid.HYBRID_KEYS`
        (``solver``: ``"poselib"``, ``"opencv"`` or ``"ransac-free (fallback)"``, ...).
    Raises:
        ValueError: malformed keypoints, intrinsics, ratios or mutual flags, bad options, or a
            side-information model called without the ``ratios`` / ``mutual`` it reads.
        FileNotFoundError: ``model=None`` and no shipped weights in this build.
    """
    opts = _options(device, precision, max_matches, seed, min_inliers, checks, refine, min_quality)
    hopts = resolve_mode(mode, hybrid, ratios)
    with bounded_threads(opts.threads):
        model, dev = resolve_model(model, opts)
        _side_info_needed(model, ratios, mutual)
        k0, k1, K0t, K1t, r, mu = single_pair_inputs(kpts0, kpts1, K0, K1, ratios, mutual, dev)
        res = estimate_pair(k0, k1, K0t, K1t, r, mu, model, opts)
        if hopts is not None:  # mode="hybrid": the network's ranking feeds PoseLib (nacnet.hybrid)
            res = apply_hybrid(res, k0, k1, K0t, K1t, r, hopts, opts.seed)
        return res


def estimate_relative_pose_batch(
    kpts0: Any,
    kpts1: Any,
    K0: Any,
    K1: Any,
    model: NACNet | None = None,
    device: str | torch.device | None = None,
    *,
    mask: Any = None,
    ratios: Any = None,
    mutual: Any = None,
    max_matches: int | None = MAX_MATCHES,
    seed: int = 0,
    min_inliers: int = MIN_INLIERS,
    checks: bool = True,
    precision: str | None = None,
    refine: bool = True,
    min_quality: float | None = None,
    mode: str = "nacnet",
    hybrid: Any = None,
) -> list[dict[str, Any]]:
    """Relative poses of many pairs at once (one network call on a GPU; on a CPU cache-sized chunks
    of pairs, :data:`CPU_CHUNK_MATCHES` matches per call, which is faster per pair than one call
    over a large batch). Validation, normalization, pose and checks run batched.

    Args:
        kpts0, kpts1: either lists of B arrays ``(N_i, 2)`` (numpy / torch / lists; the pairs may
            have different N_i), or padded ``(B, N, 2)`` arrays / tensors with ``mask``.
        K0, K1: ``(3, 3)`` shared by all pairs, ``(B, 3, 3)``, or a list of B ``(3, 3)``.
        mask: for padded input, ``(B, N)`` bool (True = real match); None: all real.
        ratios, mutual: side information as :func:`estimate_relative_pose` (needed by a
            side-information model, ignored by a 4-channel one): for list input lists of B
            ``(N_i,)`` arrays (``m["ratios"]``, ``m["mutual"]`` of each pair's
            :func:`nacnet.match_images`), for padded input ``(B, N)`` arrays (padding ignored).
        model, device, max_matches, seed, min_inliers, checks, precision, refine, min_quality, mode,
            hybrid: as :func:`estimate_relative_pose` (``mode="hybrid"``: one network call for the
            batch, then PoseLib per pair).
    Returns:
        a list of B result dicts as :func:`estimate_relative_pose` returns, in input order; each
        pair's result equals the single-pair call's up to float32 summation order. Per-match
        arrays have length ``N_i`` for list input and ``N`` (padding: not inliers, score 0,
        denoised = input) for padded input.
    """
    opts = _options(device, precision, max_matches, seed, min_inliers, checks, refine, min_quality)
    hopts = resolve_mode(mode, hybrid, ratios)
    with bounded_threads(opts.threads):
        model, dev = resolve_model(model, opts)
        _side_info_needed(model, ratios, mutual, "(a list of (N_i,) arrays, one per pair, or padded (B, N))")
        batch = pack_batch(kpts0, kpts1, mask, ratios, mutual, dev)
        if batch is None:
            return []
        B, N = batch.mask.shape
        K0t = stack_intrinsics(K0, "K0", B, dev)
        K1t = stack_intrinsics(K1, "K1", B, dev)
        out = estimate_packed(batch, K0t, K1t, model, opts)
        if hopts is not None:  # mode="hybrid": PoseLib per pair on the network's ranking (nacnet.hybrid)
            rp = None if batch.ratios is None else _as_tensor(batch.ratios, "ratios")
            for b in range(B):
                n_b = batch.trim[b] if batch.trim[b] is not None else N
                out[b] = apply_hybrid(
                    out[b],
                    batch.k0[b, :n_b],
                    batch.k1[b, :n_b],
                    K0t[b],
                    K1t[b],
                    None if rp is None else rp[b, :n_b],
                    hopts,
                    opts.seed,
                    real=None if batch.trim[b] is not None else batch.mask[b].cpu().numpy(),
                )
        return out
