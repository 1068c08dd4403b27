"""User API: relative pose of calibrated image pairs from pixel matches, with NACNet.

Three entry points share one core:

- :func:`estimate_relative_pose`: one pair, pixel keypoints ``(N, 2)`` and 3x3 intrinsics in,
  a PoseLib-style info dict out;
- :func:`estimate_relative_pose_batch`: many pairs at once (a list of ``(N_i, 2)`` arrays or
  padded ``(B, N, 2)`` tensors with a mask), one network call for the whole batch, on the GPU
  when the model is there;
- :func:`estimate_from_normalized`: the core, on normalized matches ``x (B, N, 4)`` with a
  ``mask``; returns batched tensors. The CLI, the demo and the benchmark's ``nacnet`` method go
  through it (pass ``checks=False`` there to follow the lineage's evaluation protocol exactly).

Pipeline (paper Sec. 3): pixels -> normalized ``K^-1 [u, v, 1]`` (once, float64) -> NACNet (under
``torch.inference_mode``) -> inliers = outlier probability < 0.5 -> E from the last block's
weighted eight-point on the denoised matches -> (R, t) by the cheirality test of
``cv2.recoverPose`` on the inliers, in the *original* coordinates
(:func:`nacnet.eval.protocol.pose_from_prediction`) -> the degeneracy checks below. Beyond the
paper, by default (``refine=True``): the refinement of that linear pose on the matches the network
trusts (:mod:`nacnet.refine`: PoseLib's robust Levenberg-Marquardt on the Sampson error, no
sampling), and the pose's quality score (:mod:`nacnet.quality`); a pose whose quality is below
``min_quality`` fails with reason ``"untrusted: ..."``. ``refine=False`` gives the paper's raw
output (the linear pose), which is kept in ``E_linear``, ``R_linear``, ``t_linear`` either way.

Result dict (one per pair; numpy)::

    E (3, 3) float64   [t]x R of the recovered pose, unit Frobenius norm (the essential-manifold
                       projection of the network's E, up to sign); x1^T E x0 = 0 for
                       normalized points. None when success is False.
    R (3, 3) float64   T_0to1 rotation: X1 = R X0 + t. None when success is False.
    t (3,) float64     unit translation of T_0to1. None when success is False.
    E_raw (3, 3)       the network's weighted eight-point output (not exactly essential);
                       None when not finite or when the network was not run (< 8 matches).
    inliers (N,) bool  outlier probability < 0.5 (see "Large N" for non-sampled matches).
    scores (N,) float32        inlier probability.
    confidence (N,) float32    weights of the weighted eight-point (sum to 1 over the sampled
                               matches; 0 for matches the network did not see).
    kpts0_denoised, kpts1_denoised (N, 2) float32   denoised matches, pixels.
    num_matches, num_inliers, num_cheirality (int)  matches, inliers, inliers in front of both
                               cameras under the returned pose (sampled matches only).
    success (bool), reason (str: "" on success, else why), warning (str: "" or a caveat about a
                               finite pose, e.g. subsampling or a weak cheirality majority).
    E_linear, R_linear, t_linear   the weighted eight-point's pose (the paper's output) before the
                               refinement; equal to E, R, t with refine=False or when the
                               refinement fell back (then ``warning`` says why). None when
                               success is False.
    refined (bool)             E, R, t are the refined pose.
    support (int)              matches among all N within 1 px Sampson distance (normalized by the
                               pair's mean focal length) of the returned E.
    quality (float)            in [0, 1]: :mod:`nacnet.quality`'s score of the returned pose
                               (calibrated on the training scenes; 0 without a pose). ``success``
                               requires ``quality >= min_quality`` (checks=True).

Modes (``mode=`` of :func:`estimate_relative_pose` and :func:`estimate_relative_pose_batch`):
``"nacnet"`` (default; alias ``"ransac-free"``) the pipeline above, RANSAC-free;
``"hybrid"`` (beyond the paper, :mod:`nacnet.hybrid`) the same network call, then the matches
the network trusts (inlier probability > 0.5 by default), in score order, go to PoseLib's
five-point LO-RANSAC, whose pose and inliers are returned (the RANSAC-free pose with a warning
where PoseLib finds no model), with the extra keys :data:`nacnet.hybrid.HYBRID_KEYS`.

Input policies (bad input raises ``ValueError`` naming the argument and what was expected):

- keypoints: numpy arrays, torch tensors (any device) or nested lists, shape ``(N, 2)``; float16,
  bfloat16 and integer dtypes are converted (to float64; integers are pixel centres);
  bool, complex, object and string dtypes, ragged lists, shapes ``(N, 3)``, ``(2, N)``, 1-D, and
  NaN / inf rows are errors; ``len(kpts0) != len(kpts1)`` is an error.
- intrinsics: ``(3, 3)``, finite, upper triangular with last row ``(0, 0, 1)``, ``fx, fy > 0``
  (skew allowed), entries at most :data:`MAX_INTRINSIC` (1e8) in magnitude; otherwise an error
  (singular, negative focal, NaN...). Normalized keypoints ``K^-1 [u, v, 1]`` beyond
  :data:`MAX_NORMALIZED` (1e6; a real camera gives order 1) are an error (keypoints and K not
  in the same pixels).
- fewer than 8 matches (including 0): no error, ``success=False`` with a reason (the weighted
  eight-point solver needs 8); the network is not run.
- side information (``ratios``, ``mutual``; optional, read only by a model built with
  ``NACNet(side_info=[...])``, beyond the paper, see ``docs/usage.md``): ``ratios (N,)`` the Lowe
  ratio ``d1 / d2`` of each match (its nearest and second-nearest descriptor distances), real,
  finite, in ``[0, 1]``: 0 is accepted (a descriptor identical to its nearest neighbour, which
  :func:`nacnet.match_images` reports for duplicated descriptors), values up to
  ``1 + RATIO_TOL`` are rounding and taken as 1; negative values and larger ones are an error
  (``d1 <= d2``, so such input is something else: ``d2 / d1``, raw distances, a score).
  ``mutual (N,)`` mutual-nearest-neighbour flags, bool or 0 / 1. One entry per match, like
  ``kpts0``; :func:`nacnet.match_images` returns both (``m["ratios"]``, ``m["mutual"]``). A model
  that reads a channel and is called without it raises ``ValueError`` naming the argument; a
  4-channel model ignores them (given ones are still validated).

Degeneracy checks (``checks=True``; cheap, on the predicted inliers, normalized units; each gives
``success=False`` with the reason quoted, in this order):

1. the network's E is not finite: ``"the solver returned a non-finite E"``;
2. fewer than ``min_inliers`` (5) predicted inliers (the lineage's failure rule);
3. spread: in either view the inliers lie on a line or at one point (standard deviation across
   their best-fit line < :data:`MIN_SPREAD`, 1e-3 ~ 1 px at f = 1000 px): ``"degenerate: ... collinear"``;
4. consistency: the median Sampson distance of the inliers to E exceeds :data:`INCONSISTENT_MIN`
   (1e-2, ~3x the label threshold): E does not fit its own inliers (typical of pure noise);
5. pure rotation: the best rotation mapping the view-0 bearings of the inliers onto the view-1
   ones (Kabsch) fits about as well as E: median residual <= :data:`DEGENERATE_RATIO` (3) x the
   inliers' median Sampson distance to E + :data:`DEGENERATE_ABS` (1e-4): the translation is not
   observable;
6. planar: the same test for the best homography (algebraic DLT, transfer error in view 1): the
   eight-point solver cannot determine E from a plane. (Calibration of 3: on synthetic scenes
   with 0-1 px noise the ratio is 2.2-2.7 for pure rotations and planes and >= 29 for general
   scenes; on the 596 development pairs that OpenCV MAGSAC++ solves, with its E and inliers,
   9 pairs have a ratio <= 3, 7 of them with a MAGSAC++ pose error > 4 deg. With the shipped
   ``nacnet-cpu-v1`` (the first shipped weights) on 284 development pairs, checks 4-8 failed 100 pairs, all with a protocol
   pose error >= 12.8 deg, and left mAP@5 unchanged on each set.)
7. rank: the inliers' epipolar constraints have rank < 8 (exact duplicates of < 8 distinct
   matches): E is not determined;
8. cheirality: fewer than ``min_inliers`` inliers in front of both cameras.

A pose that passes but with fewer than half of its inliers in front of both cameras carries a
``warning``; so does one with fewer than :data:`FEW_INLIERS` (30) inliers: an E fits a few
random matches well enough to pass the checks (measured with ``nacnet-cpu-v2`` on uniform
noise: 20 of 300 sets of 30-300 matches passed, all with 8-23 "inliers"; 0 of 60 sets of 500
or 2000 matches), so such a pose cannot be told from noise. Real pairs of 2000 SIFT matches
keep hundreds of inliers (at least 443 on the held-out scenes). With ``checks=False`` only the lineage's protocol applies (rules 1, 2 and at least
one inlier in front: :func:`nacnet.eval.protocol.pose_from_prediction`).

Large N: the network is a set function (per-pair means), so a pair is never cut into chunks.
A pair with more than ``max_matches`` (default :data:`MAX_MATCHES` = 8192) matches is
subsampled: the network runs on a random subset of ``max_matches`` (seeded by ``seed``, drawn
per pair so that a pair's subset does not depend on its batch), with a ``warnings.warn``; the
pose is recovered from the subset's inliers. Each other match gets
``score = 1 / (1 + d^2 / tau^2)`` from its Sampson distance ``d`` (normalized units) to the
network's E, ``tau`` = the model's ``noise_scale`` (3e-3, the paper's inlier threshold, Sec. 4.6), so it is an
inlier iff ``d < tau``; its denoised position is its first-order (Sampson) correction onto E when
it is an inlier, else itself; its confidence is 0. Memory stays bounded by ``max_matches``.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from nacnet.eval.protocol import MIN_INLIERS, OUTLIER_PROB_THRESHOLD, pose_from_prediction
from nacnet.geometry import dlt_rows, essential_from_pose, sampson_distance, to_normalized, to_pixels
from nacnet.models.nacnet import NACNet, with_precision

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
]

MIN_MATCHES = 8  # the weighted eight-point solver
MAX_MATCHES = 8192  # matches the network sees per pair (more are subsampled, see module docstring)
MIN_SPREAD = 1e-3  # normalized: std of the inliers across their best-fit line, per view
MAX_NORMALIZED = 1e6  # largest |normalized coordinate| accepted (a real camera: order 1; 1e6 ~ 89.99994 deg)
MAX_INTRINSIC = 1e8  # largest |entry| of K (pixels) accepted
DEGENERATE_RATIO = 3.0  # a rotation / homography that fits nearly as well as E (median residuals) ...
DEGENERATE_ABS = 1e-4  # ... plus this (normalized, ~0.1 px at f = 1000 px) explains the inliers
RANK_RTOL = 1e-12  # second-smallest / largest eigenvalue of the inliers' DLT moment matrix
INCONSISTENT_MIN = 1e-2  # normalized: median Sampson distance of the inliers to E
WEAK_CHEIRALITY = 0.5  # warn when fewer than this share of the inliers is in front
FEW_INLIERS = 30  # warn below this many inliers: an eight-point fit to so few can fit pure noise


def few_inliers_warning(n: int) -> str:
    """The warning on a pose resting on ``n < FEW_INLIERS`` inliers (also the hybrid mode's)."""
    return (
        f"only {n} inliers: too few to tell a geometry from noise (an E can fit up to ~{FEW_INLIERS} random "
        "matches); verify the pose"
    )


RATIO_TOL = 1e-6  # Lowe ratios in (1, 1 + RATIO_TOL] are float rounding of d1 / d2 <= 1: taken as 1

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

_MODEL_CACHE: dict[str, NACNet] = {}

# ----------------------------------------------------------------------------------------------
# threads (docs/usage.md, "Threads on a shared machine")

_STARTUP_THREADS = torch.get_num_threads()  # torch's setting when nacnet.api was imported
_THREADS_ACTIVE = False  # inside a nacnet estimation call (nested calls keep the outer setting)


def inference_threads() -> int:
    """Torch intra-op threads that nacnet's estimation calls run with (0: torch's own setting).

    - ``NACNET_THREADS`` in the environment: that number (0 = leave torch's setting alone);
    - else, if the caller chose a thread count (``torch.set_num_threads`` after importing nacnet,
      or ``OMP_NUM_THREADS`` / ``MKL_NUM_THREADS`` set): that choice (0);
    - else 1. One pair is too little work for OpenMP threads to pay off on a CPU, and on a
      machine where another process is busy, OpenMP's spin-waiting threads made a call up to
      10x slower (benchmarks/RESULTS.md, "Threads").
    The setting is applied for the duration of the call only and restored afterwards, so a
    caller's ``torch.set_num_threads`` is never changed."""
    import os

    env = os.environ.get("NACNET_THREADS", "").strip()
    if env:
        try:
            n = int(env)
        except ValueError:
            raise ValueError(
                f"NACNET_THREADS: expected a number of threads (0 = torch's setting), got {env!r}"
            ) from None
        if n < 0:
            raise ValueError(f"NACNET_THREADS: expected >= 0, got {n}")
        return n
    if (
        torch.get_num_threads() != _STARTUP_THREADS
        or os.environ.get("OMP_NUM_THREADS")
        or os.environ.get("MKL_NUM_THREADS")
    ):
        return 0
    return 1


def _bounded_threads(fn):
    """Run ``fn`` with :func:`inference_threads` torch threads, restoring the caller's count."""
    import functools

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any):
        global _THREADS_ACTIVE
        if _THREADS_ACTIVE:
            return fn(*args, **kwargs)
        n = inference_threads()
        before = torch.get_num_threads()
        change = n > 0 and n != before
        _THREADS_ACTIVE = True
        try:
            if change:
                torch.set_num_threads(n)
            return fn(*args, **kwargs)
        finally:
            _THREADS_ACTIVE = False
            if change:
                torch.set_num_threads(before)

    return wrapper


# ----------------------------------------------------------------------------------------------
# models and devices


def get_default_model(device: str | torch.device | None = None) -> NACNet:
    """The shipped model (:func:`nacnet.load_pretrained` with the default name), loaded once per
    device and cached. Raises ``FileNotFoundError`` with instructions when this build ships no
    weights."""
    from nacnet.pretrained import DEFAULT_WEIGHTS, WEIGHTS_DIR, list_pretrained, load_pretrained

    dev = _parse_device(device) if device is not None else torch.device("cuda" if torch.cuda.is_available() else "cpu")
    key = str(dev)
    if key not in _MODEL_CACHE:
        if not (WEIGHTS_DIR / f"{DEFAULT_WEIGHTS}.pt").exists():
            avail = ", ".join(list_pretrained()) or "none"
            raise FileNotFoundError(
                f"model=None needs the shipped weights {DEFAULT_WEIGHTS!r}, which are not installed in "
                f"this build ({WEIGHTS_DIR} holds: {avail}); pass model=nacnet.load_pretrained(PATH) "
                "(CLI: --weights PATH)"
            )
        _MODEL_CACHE[key] = load_pretrained(DEFAULT_WEIGHTS, dev)
    return _MODEL_CACHE[key]


def _parse_device(device: str | torch.device) -> torch.device:
    try:
        return torch.device(device)
    except (RuntimeError, TypeError, ValueError) as exc:
        raise ValueError(
            f"device: expected e.g. 'cpu', 'cuda' or 'cuda:1', got {device!r} ({str(exc).splitlines()[0][:80]})"
        ) from None


def _model_device(model: NACNet) -> torch.device:
    try:
        return next(model.parameters()).device
    except StopIteration:  # pragma: no cover - a NACNet always has parameters
        return torch.device("cpu")


def _resolve_model(
    model: NACNet | None, device: str | torch.device | None, precision: str | None = None
) -> tuple[NACNet, torch.device]:
    """The model to run (``precision`` given: a shallow copy in that precision, sharing the
    weights; the caller's model is not changed) and its device."""
    if model is None:
        model = get_default_model(device)
        return with_precision(model, precision), _model_device(model)
    model = getattr(model, "module", model)  # DDP / DataParallel wrappers
    if not isinstance(model, NACNet):
        raise ValueError(f"model: expected a nacnet.NACNet (or None for the shipped one), got {type(model).__name__}")
    mdev = _model_device(model)
    if device is not None:
        dev = _parse_device(device)
        if dev.type != mdev.type or (dev.index is not None and mdev.index is not None and dev.index != mdev.index):
            raise ValueError(
                f"device={str(dev)!r} but the model is on {str(mdev)!r}; move the model "
                "(model.to(device)) or leave device=None"
            )
    return with_precision(model, precision), mdev


# ----------------------------------------------------------------------------------------------
# input validation


def _as_tensor(a: Any, name: str, device: torch.device | None = None) -> torch.Tensor:
    """float64 tensor from numpy / torch / nested lists, with the dtype policy of the module."""
    if torch.is_tensor(a):
        t = a.detach()
        if t.dtype == torch.bool or t.is_complex():
            raise ValueError(f"{name}: expected real numbers (float or int), got a {t.dtype} tensor")
    else:
        try:
            arr = np.asarray(a)
        except (TypeError, ValueError) as exc:  # ragged nested lists, unconvertible objects
            raise ValueError(
                f"{name}: expected a numeric array, got {type(a).__name__} that numpy cannot "
                f"convert to one ({str(exc).splitlines()[0][:120]})"
            ) from None
        if arr.dtype.kind not in "iuf":
            raise ValueError(
                f"{name}: expected real numbers (float or int), got dtype {arr.dtype}"
                + (" (object arrays are not accepted; convert with .astype(float))" if arr.dtype == object else "")
            )
        t = torch.from_numpy(np.ascontiguousarray(arr, dtype=np.float64))  # any int / float width
    t = t.to(device=device if device is not None else t.device, dtype=torch.float64)
    return t


def check_keypoints(kpts0: Any, kpts1: Any, device: torch.device | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Validate and convert one pair's pixel keypoints: ``(N, 2)`` each -> float64 tensors.

    Policies: see the module docstring (int / float16 converted, lists accepted, bool / object /
    complex / strings, wrong shapes, NaN / inf and different lengths raise ``ValueError``).
    """
    out = []
    for name, k in (("kpts0", kpts0), ("kpts1", kpts1)):
        t = _as_tensor(k, name, device)
        if t.numel() == 0 and t.dim() == 1:  # [] or np.zeros(0): no matches
            t = t.reshape(0, 2)
        if t.dim() != 2 or t.shape[1] != 2:
            hint = ""
            if t.dim() == 2 and t.shape[0] == 2:
                hint = "; it looks transposed (2, N): pass kpts.T"
            elif t.dim() == 2 and t.shape[1] == 3:
                hint = "; homogeneous (N, 3)? pass kpts[:, :2] / kpts[:, 2:]"
            elif t.dim() == 1:
                hint = "; a flat array? reshape it to (-1, 2)"
            raise ValueError(f"{name}: expected pixel keypoints of shape (N, 2), got {tuple(t.shape)}{hint}")
        bad = ~torch.isfinite(t).all(1)
        if bool(bad.any()):
            idx = torch.nonzero(bad).flatten()
            raise ValueError(
                f"{name}: {idx.numel()} keypoint(s) with NaN or inf (first at index {int(idx[0])}); "
                "remove those matches from both arrays"
            )
        out.append(t)
    if out[0].shape[0] != out[1].shape[0]:
        raise ValueError(
            f"kpts0 and kpts1 must hold the same number of matches, got {out[0].shape[0]} and {out[1].shape[0]}"
        )
    return out[0], out[1]


def check_intrinsics(K: Any, name: str, device: torch.device | None = None) -> torch.Tensor:
    """Validate intrinsics ``(3, 3)`` (or a stack ``(B, 3, 3)``) -> float64 tensor.

    Must be finite, upper triangular with last row ``(0, 0, 1)`` and positive focal lengths
    (skew allowed); raises ``ValueError`` saying what is wrong otherwise.
    """
    t = _as_tensor(K, name, device)
    if t.dim() < 2 or tuple(t.shape[-2:]) != (3, 3):
        raise ValueError(
            f"{name}: expected a (3, 3) intrinsic matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]] "
            f"in pixels, got shape {tuple(t.shape)}"
        )
    if not bool(torch.isfinite(t).all()):
        raise ValueError(f"{name}: intrinsics contain NaN or inf")
    if bool((t.abs() > MAX_INTRINSIC).any()):
        raise ValueError(
            f"{name}: entries up to {t.abs().max().item():.3g}; expected pixel intrinsics with |K| <= {MAX_INTRINSIC:g}"
        )
    last = torch.tensor([0.0, 0.0, 1.0], dtype=t.dtype, device=t.device)
    if bool(((t[..., 2, :] - last).abs() > 1e-9).any()) or bool((t[..., 1, 0].abs() > 1e-9).any()):
        raise ValueError(
            f"{name}: expected an upper-triangular pinhole matrix with last row (0, 0, 1), got "
            f"{t.reshape(-1, 3, 3)[0].tolist()}"
        )
    fx, fy = t[..., 0, 0], t[..., 1, 1]
    if bool(((fx <= 0) | (fy <= 0)).any()):
        i = int(torch.nonzero(((fx <= 0) | (fy <= 0)).flatten())[0])
        raise ValueError(
            f"{name}: focal lengths must be positive (a singular or mirrored K is not a camera), "
            f"got fx={fx.flatten()[i].item()}, fy={fy.flatten()[i].item()}"
        )
    return t


def _as_flags(a: Any, name: str, device: torch.device | None = None) -> torch.Tensor:
    """bool tensor from bool / 0-1 numeric numpy, torch or nested lists (other values: ValueError)."""
    if torch.is_tensor(a):
        t = a.detach()
        if t.is_complex():
            raise ValueError(f"{name}: expected bool flags (True / False or 0 / 1), got a {t.dtype} tensor")
    else:
        try:
            arr = np.asarray(a)
        except (TypeError, ValueError) as exc:
            raise ValueError(
                f"{name}: expected an array of bool flags, got {type(a).__name__} that numpy cannot "
                f"convert to one ({str(exc).splitlines()[0][:120]})"
            ) from None
        if arr.dtype.kind not in "biuf":
            raise ValueError(f"{name}: expected bool flags (True / False or 0 / 1), got dtype {arr.dtype}")
        t = torch.from_numpy(np.ascontiguousarray(arr))
    if t.dtype != torch.bool:
        bad = ~((t == 0) | (t == 1))
        if bool(bad.any()):
            i = int(torch.nonzero(bad.flatten())[0])
            raise ValueError(
                f"{name}: expected bool flags (True / False or 0 / 1), got {t.flatten()[i].item()!r} at index {i}"
            )
        t = t != 0
    return t.to(device if device is not None else t.device)


def _check_ratio_values(r: torch.Tensor, real: torch.Tensor | None, name: str) -> torch.Tensor:
    """``r`` (float64) with the values of the module docstring's policy at the ``real`` entries
    (None: all), clamped to ``[0, 1]``; ValueError naming the first bad entry otherwise."""
    v = r if real is None else torch.where(real, r, torch.ones_like(r))
    for bad, what in (
        (~torch.isfinite(v), "NaN or inf"),
        (v < 0, "a negative value"),
        (v > 1.0 + RATIO_TOL, "a value above 1"),
    ):
        if bool(bad.any()):
            idx = torch.nonzero(bad)[0].tolist()
            at = f"index {idx[0]}" if len(idx) == 1 else f"pair {idx[0]}, match {idx[1]}"
            raise ValueError(
                f"{name}: {int(bad.sum())} Lowe ratio(s) with {what} (first at {at}: "
                f"{v[tuple(idx)].item()!r}); expected d1 / d2 of the nearest and second-nearest "
                "descriptor distances, finite, in [0, 1]"
                + (" (is it d2 / d1, or raw distances?)" if what == "a value above 1" else "")
            )
    return v.clamp(0.0, 1.0)


def check_side_info(
    ratios: Any, mutual: Any, n: int, device: torch.device | None = None
) -> tuple[torch.Tensor | None, torch.Tensor | None]:
    """Validate one pair's side information (module docstring): ``ratios (N,)`` Lowe ratios ->
    float64 in ``[0, 1]``, ``mutual (N,)`` flags -> bool; ``None`` stays ``None``. ``n`` is the
    pair's number of matches (``len(kpts0)``).

    Raises:
        ValueError: wrong shape or length, NaN / inf, ratios outside ``[0, 1]``, flags other
            than bool / 0 / 1.
    """
    r = m = None
    if ratios is not None:
        r = _as_tensor(ratios, "ratios", device)
        if r.dim() != 1 or r.shape[0] != n:
            raise ValueError(
                f"ratios: expected ({n},) Lowe ratios, one per match like kpts0, got shape {tuple(r.shape)}"
            )
        r = _check_ratio_values(r, None, "ratios")
    if mutual is not None:
        m = _as_flags(mutual, "mutual", device)
        if m.dim() != 1 or m.shape[0] != n:
            raise ValueError(
                f"mutual: expected ({n},) bool mutual-nearest-neighbour flags, one per match like "
                f"kpts0, got shape {tuple(m.shape)}"
            )
    return r, m


def _side_info_needed(model: NACNet, ratios: Any, mutual: Any, shape: str = "(N,)") -> None:
    """ValueError when ``model`` reads side information that the call does not pass (``shape``:
    how the message writes the expected shape)."""
    from nacnet.models.nacnet import SIDE_INFO_KEYS

    names = list(model.conf.get("side_info", []))
    given = {"ratios": ratios, "mutual": mutual}
    missing = [SIDE_INFO_KEYS[k] for k in names if given.get(SIDE_INFO_KEYS[k]) is None]
    if missing:
        what = {
            "ratios": f"ratios= {shape} Lowe ratios d1 / d2 (nearest / second-nearest descriptor distance) "
            "of the matches",
            "mutual": f"mutual= {shape} bool mutual-nearest-neighbour flags of the matches",
        }
        raise ValueError(
            f"this model reads side information {names} (it was built with side_info={names}) and "
            f"needs {' and '.join(what[k] for k in missing)}; nacnet.match_images returns them: "
            "m['ratios'], m['mutual'] (pass ratios=m['ratios'], mutual=m['mutual'])"
        )


def _check_refine(refine: Any, min_quality: Any) -> None:
    if not isinstance(refine, (bool, np.bool_)):
        raise ValueError(f"refine: expected True or False, got {refine!r}")
    if min_quality is not None and (
        isinstance(min_quality, bool)
        or not isinstance(min_quality, (int, float, np.floating))
        or not 0.0 <= float(min_quality) <= 1.0
    ):
        raise ValueError(f"min_quality: expected a number in [0, 1] or None, got {min_quality!r}")


def _check_options(max_matches: Any, seed: Any, min_inliers: Any) -> None:
    if max_matches is not None and (
        isinstance(max_matches, bool) or not isinstance(max_matches, (int, np.integer)) or max_matches < MIN_MATCHES
    ):
        raise ValueError(f"max_matches: expected an integer >= {MIN_MATCHES} or None, got {max_matches!r}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= seed < 2**63:
        raise ValueError(f"seed: expected a non-negative integer, got {seed!r}")
    if isinstance(min_inliers, bool) or not isinstance(min_inliers, (int, np.integer)) or min_inliers < 1:
        raise ValueError(f"min_inliers: expected a positive integer, got {min_inliers!r}")


# ----------------------------------------------------------------------------------------------
# the core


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


CPU_CHUNK_MATCHES = 4096  # CPU: pairs per network call so that B x N stays about this (cache-sized)
_PRED_KEYS = ("E", "prob_outlier", "confidence", "x_denoised", "E_prev")


def _forward_chunked(
    model: NACNet, x: torch.Tensor, mask: torch.Tensor, side: dict[str, torch.Tensor] | None = None
) -> dict[str, torch.Tensor]:
    """The model on ``x (B, N, 4)`` with ``mask (B, N)`` (and the side-information tensors
    ``side``: batch-dict key -> ``(B, N)``, for a model that reads them), in chunks of pairs on the CPU.

    The network is per pair (its means never mix pairs), so chunking over pairs changes nothing
    but speed: on a CPU a whole batch of large pairs does not fit the caches and its
    memory-bound layers (softplus, LayerNorm) run slower per pair than one pair at a time. Each
    chunk is trimmed to its last real column, and passes ``mask=None`` when it has no padding.
    On other devices the batch runs in one call. Returns the ``(B, ...)`` outputs of
    :data:`_PRED_KEYS` (zero at padding).
    """
    B, N = mask.shape
    if x.device.type != "cpu":
        step = B
    else:
        step = max(1, CPU_CHUNK_MATCHES // max(N, 1))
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


def _side_batch(
    model: NACNet, ratios: Any, mutual: Any, mask: torch.Tensor, dtype: torch.dtype
) -> dict[str, torch.Tensor]:
    """The side-information tensors the model reads, as its batch-dict entries ``(B, N)`` on the
    mask's device (``ratios`` in ``dtype``, padding 1; ``mutual`` bool, padding False); given
    channels are validated (shape ``(B, N)``, values at real matches) even when not read."""
    from nacnet.models.nacnet import SIDE_INFO_KEYS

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


def _check_magnitude(x: torch.Tensor, mask: torch.Tensor, what: str) -> None:
    """ValueError when a real match of ``x (B, N, 4)`` exceeds :data:`MAX_NORMALIZED` in magnitude
    (the float32 network and the float64 checks overflow long before a real camera gets there)."""
    mag = torch.where(mask[..., None], x, torch.zeros_like(x)).abs().amax(dim=(1, 2)) if x.numel() else None
    if mag is not None and bool((mag > MAX_NORMALIZED).any()):
        b = int(torch.argmax(mag))
        where = f" (pair {b})" if x.shape[0] > 1 else ""
        raise ValueError(
            f"{what} reach {mag[b].item():.3g} in magnitude{where}; expected at most "
            f"{MAX_NORMALIZED:g} (order 1 for a real camera): are the keypoints and K in pixels of "
            "the same image?"
        )


def _masked_median(v: torch.Tensor, m: torch.Tensor) -> torch.Tensor:
    """Median of ``v (B, N)`` over ``m`` per row (NaN for an empty row)."""
    return torch.nanmedian(torch.where(m, v, torch.full_like(v, math.nan)), dim=1).values


def _degeneracy_stats(x: torch.Tensor, inl: torch.Tensor, E: torch.Tensor) -> dict[str, torch.Tensor]:
    """Per-pair statistics of the inliers ``inl (B, N)`` of ``x (B, N, 4)`` (float64), see the
    module docstring: spread per view, pure-rotation and homography median residuals, DLT rank
    ratio and the median Sampson distance to ``E``."""
    w = inl.to(x.dtype)
    cnt = w.sum(1).clamp_min(1.0)
    stats: dict[str, torch.Tensor] = {}
    # spread: smallest std of the 2-D points of each view (closed-form 2x2 eigenvalue)
    for v, sl in ((0, slice(0, 2)), (1, slice(2, 4))):
        p = x[..., sl]
        mu = (p * w[..., None]).sum(1) / cnt[:, None]
        d = (p - mu[:, None]) * w[..., None]
        a = (d[..., 0] ** 2).sum(1) / cnt
        c = (d[..., 1] ** 2).sum(1) / cnt
        b = (d[..., 0] * d[..., 1]).sum(1) / cnt
        lmin = 0.5 * (a + c) - torch.sqrt((0.5 * (a - c)) ** 2 + b**2)
        stats[f"spread{v}"] = lmin.clamp_min(0.0).sqrt()
    ones = torch.ones_like(x[..., :1])
    h0 = torch.cat([x[..., :2], ones], -1)
    h1 = torch.cat([x[..., 2:], ones], -1)
    # pure rotation: Kabsch fit of the bearings, residual ~ normalized image distance
    b0 = h0 / h0.norm(dim=-1, keepdim=True)
    b1 = h1 / h1.norm(dim=-1, keepdim=True)
    C = (b1 * w[..., None]).transpose(1, 2) @ b0  # (B, 3, 3)
    U, _, Vh = torch.linalg.svd(C)
    dfix = torch.ones(x.shape[0], 3, dtype=x.dtype, device=x.device)
    dfix[:, 2] = torch.sign(torch.linalg.det(U @ Vh))
    Rrot = U @ torch.diag_embed(dfix) @ Vh
    res_rot = (b1 - b0 @ Rrot.transpose(1, 2)).norm(dim=-1)
    stats["rotation"] = _masked_median(res_rot, inl)
    # homography: algebraic DLT on the inliers, transfer error in view 1
    p, q, pt, qt = x.unbind(-1)
    z, o = torch.zeros_like(p), torch.ones_like(p)
    r1 = torch.stack([z, z, z, -p, -q, -o, qt * p, qt * q, qt], -1)
    r2 = torch.stack([p, q, o, z, z, z, -pt * p, -pt * q, -pt], -1)
    Mh = (r1 * w[..., None]).transpose(1, 2) @ r1 + (r2 * w[..., None]).transpose(1, 2) @ r2
    H = torch.linalg.eigh(Mh / cnt[:, None, None])[1][..., 0].reshape(-1, 3, 3)
    y = h0 @ H.transpose(1, 2)
    den = y[..., 2:]
    ok = den.abs() > 1e-12
    pred = y[..., :2] / torch.where(ok, den, torch.ones_like(den))
    res_h = torch.where(ok[..., 0], (pred - x[..., 2:]).norm(dim=-1), torch.full_like(p, math.inf))
    stats["homography"] = _masked_median(res_h, inl)
    # rank of the epipolar constraints of the inliers
    rows = dlt_rows(x)
    Me = (rows * w[..., None]).transpose(1, 2) @ rows / cnt[:, None, None]
    ev = torch.linalg.eigvalsh(Me)
    stats["rank_ratio"] = ev[:, 1].clamp_min(0.0) / ev[:, -1].clamp_min(1e-300)
    # consistency of E with its inliers
    E64 = torch.where(torch.isfinite(E), E, torch.zeros_like(E)).to(x.dtype)
    stats["sampson"] = _masked_median(sampson_distance(E64, x).clamp_min(0.0).sqrt(), inl)
    return stats


def _fmt(v: float, focal: float | None) -> str:
    """A normalized length, with its pixel equivalent when the focal length is known."""
    return f"{v:.2e} normalized ({v * focal:.2f} px)" if focal else f"{v:.2e} normalized"


@torch.inference_mode()
@_bounded_threads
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
    device; no Python loop over matches (and none over pairs except to write the reasons).

    Args:
        x: ``(B, N, 4)`` normalized matches ``(p, q, p~, q~)`` (view 0 first; ``K^-1 [u, v, 1]``),
            any float dtype; moved to the model's device and dtype.
        model: a :class:`nacnet.NACNet`.
        mask: ``(B, N)`` bool, True for real matches (None: all real).
        max_matches: the network sees at most this many matches per pair (None: no cap); larger
            pairs are subsampled as described in the module docstring.
        seed: seed of the subsampling.
        min_inliers: fewer predicted inliers than this (or fewer in front of both cameras, with
            ``checks``) is a failure.
        checks: run the degeneracy checks of the module docstring (False: the lineage's protocol
            only, as the benchmark needs).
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
        ``E, R (B, 3, 3)``, ``t (B, 3)`` (float64; NaN where ``success`` is False; ``E = [t]x R``),
        ``E_raw (B, 3, 3)`` (network output), ``inliers (B, N)`` bool, ``scores (B, N)``,
        ``confidence (B, N)``, ``x_denoised (B, N, 4)`` (equal to ``x`` on padding),
        ``sampled (B, N)`` bool (seen by the network), ``num_matches``, ``num_inliers``,
        ``num_cheirality`` ``(B,)`` int64, ``success (B,)`` bool; ``E_linear, R_linear,
        t_linear`` (the weighted eight-point's pose, NaN where ``success`` is False),
        ``refined (B,)`` bool (the returned pose is the refined one), ``support (B,)`` int64
        (matches within 1 px Sampson of E, NaN-pose rows 0), ``quality (B,)`` float64 in
        ``[0, 1]`` (0 without a pose), ``quality_features`` (dict of ``(B,)``); and lists of B
        strings ``reason`` and ``warning``.
    """
    from nacnet.quality import QUALITY_MIN, quality_features, quality_score
    from nacnet.refine import refine_poses, select_trusted

    _check_refine(refine, min_quality)
    if min_quality is None:
        min_quality = QUALITY_MIN
    if not isinstance(model, NACNet):
        raise ValueError(f"model: expected a nacnet.NACNet, got {type(model).__name__}")
    if not torch.is_tensor(x) or x.dim() != 3 or x.shape[-1] != 4 or not x.is_floating_point():
        raise ValueError(
            f"x: expected a floating (B, N, 4) tensor of normalized matches, got "
            f"{tuple(x.shape) if torch.is_tensor(x) else type(x).__name__}"
        )
    _check_options(max_matches, seed, min_inliers)
    dev = _model_device(model)
    pdtype = next(model.parameters()).dtype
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
    side = _side_batch(model, ratios, mutual, mask, pdtype)
    count = mask.sum(1)

    order, M = _subsample_order(mask, max_matches, seed)
    if order is None:
        xs, ms = x, mask
    else:
        xs = torch.gather(x, 1, order[..., None].expand(B, M, 4))
        ms = torch.arange(M, device=dev)[None] < count.clamp(max=max_matches)[:, None]
        side = {k: torch.gather(v, 1, order) for k, v in side.items()}
    pred = _forward_chunked(model, xs.to(pdtype), ms, side)
    E_raw = pred["E"].double()
    p_out = pred["prob_outlier"]
    inl_s = (p_out < OUTLIER_PROB_THRESHOLD) & ms
    xs64 = xs.double()
    # pose and checks only look at the predicted inliers: compact them first (the cheirality
    # test triangulates every column it is given, 4 candidates x a 4x4 eigen-solve per match)
    x_in, m_in = _compact(xs64, inl_s)
    pose = pose_from_prediction(E_raw, x_in, m_in, min_inliers)

    scores_s = torch.where(ms, 1.0 - p_out, torch.zeros_like(p_out)).float()
    conf_s = torch.where(ms, pred["confidence"], torch.zeros_like(p_out)).float()
    xd_s = torch.where(ms[..., None], pred["x_denoised"].to(x.dtype), xs)
    if order is None:
        inliers, scores, conf, xd = inl_s, scores_s, conf_s, xd_s
        sampled = mask
    else:
        x64 = x.double()
        tau = float(model.conf["noise_scale"])
        E0 = torch.where(torch.isfinite(E_raw), E_raw, torch.zeros_like(E_raw))
        d2 = sampson_distance(E0, x64)  # (B, N) squared, normalized units
        scores = torch.where(mask, 1.0 / (1.0 + d2 / tau**2), torch.zeros_like(d2)).float()
        inliers = mask & (d2 < tau**2)
        # first-order (Sampson) correction onto E for the non-sampled inliers
        ones = torch.ones_like(x64[..., :1])
        l1 = torch.cat([x64[..., :2], ones], -1) @ E0.transpose(1, 2)
        l0 = torch.cat([x64[..., 2:], ones], -1) @ E0
        r = (torch.cat([x64[..., 2:], ones], -1) * l1).sum(-1)
        den = (l1[..., :2].square().sum(-1) + l0[..., :2].square().sum(-1)).clamp_min(1e-300)
        corr = x64 - (r / den)[..., None] * torch.cat([l0[..., :2], l1[..., :2]], -1)
        xd = torch.where(inliers[..., None], corr.to(x.dtype), x)
        conf = torch.zeros(B, N, dtype=torch.float32, device=dev)
        sampled = torch.zeros(B, N, dtype=torch.bool, device=dev)
        # the network's outputs where it ran; order is a permutation per row, so the scatter
        # indices are unique (columns past a pair's count point at its padding)
        for dst, src in ((scores, scores_s), (conf, conf_s)):
            dst.scatter_(1, order, torch.where(ms, src, dst.gather(1, order)))
        inliers = inliers.scatter(1, order, torch.where(ms, inl_s, inliers.gather(1, order)))
        sampled = sampled.scatter(1, order, ms)
        o4 = order[..., None].expand(B, M, 4)
        xd = xd.scatter(1, o4, torch.where(ms[..., None], xd_s, xd.gather(1, o4)))

    success = pose["success"] & (count >= MIN_MATCHES)
    n_in_s = pose["num_inliers"]
    n_good = pose["num_cheirality"]
    finite_E = torch.isfinite(E_raw).all(-1).all(-1)
    stats = _degeneracy_stats(x_in, m_in, E_raw) if checks else None

    counts = count.tolist()
    n_in_l, n_good_l, fin_l = n_in_s.tolist(), n_good.tolist(), finite_E.tolist()
    succ_l = success.tolist()
    st = {k: v.tolist() for k, v in stats.items()} if stats is not None else None
    foc = focal.tolist() if focal is not None else [None] * B
    reasons: list[str] = []
    warns: list[str] = []
    for b in range(B):
        n, f = counts[b], foc[b]
        reason, warn = "", ""
        if n < MIN_MATCHES:
            reason = f"only {n} match(es); the eight-point solver needs at least {MIN_MATCHES}"
        elif not fin_l[b]:
            reason = "the solver returned a non-finite E"
        elif n_in_l[b] < min_inliers:
            reason = (
                f"only {n_in_l[b]} predicted inlier(s) (outlier probability < {OUTLIER_PROB_THRESHOLD}); "
                f"need at least {min_inliers}"
            )
        elif st is not None:
            sp = min(st["spread0"][b], st["spread1"][b])
            if sp < MIN_SPREAD:
                view = 0 if st["spread0"][b] <= st["spread1"][b] else 1
                reason = (
                    f"degenerate: the {n_in_l[b]} inliers are collinear or coincide in view {view} "
                    f"(spread across their best-fit line {_fmt(sp, f)})"
                )
            elif not st["sampson"][b] <= INCONSISTENT_MIN:
                reason = (
                    f"E does not fit its own inliers (median Sampson distance {_fmt(st['sampson'][b], f)}); "
                    "the matches look like noise"
                )
            elif st["rotation"][b] <= DEGENERATE_RATIO * st["sampson"][b] + DEGENERATE_ABS:
                reason = (
                    f"degenerate: pure rotation (zero baseline): one rotation explains the inliers about as "
                    f"well as E (median residual {_fmt(st['rotation'][b], f)} vs "
                    f"{_fmt(st['sampson'][b], f)}); the translation is not observable"
                )
            elif st["homography"][b] <= DEGENERATE_RATIO * st["sampson"][b] + DEGENERATE_ABS:
                reason = (
                    f"degenerate: planar scene: one homography explains the inliers about as well as E "
                    f"(median transfer error {_fmt(st['homography'][b], f)} vs {_fmt(st['sampson'][b], f)}); "
                    "the eight-point solver cannot determine E from a plane"
                )
            elif st["rank_ratio"][b] < RANK_RTOL:
                reason = (
                    "degenerate: the inliers give fewer than 8 independent epipolar constraints "
                    "(duplicated or too few distinct matches); E is not determined"
                )
            elif n_good_l[b] < min_inliers:
                reason = f"only {n_good_l[b]} inlier(s) in front of both cameras; need at least {min_inliers}"
        if not reason and not succ_l[b]:
            reason = "no inlier in front of both cameras (cheirality test)"
        if not reason:
            if n_good_l[b] < WEAK_CHEIRALITY * n_in_l[b]:
                warn = (
                    f"only {n_good_l[b]} of {n_in_l[b]} inliers are in front of both cameras; "
                    "the pose may be unreliable"
                )
            if n_in_l[b] < FEW_INLIERS:
                few = few_inliers_warning(n_in_l[b])
                warn = f"{warn}; {few}" if warn else few
        if order is not None and max_matches is not None and n > max_matches:
            note = (
                f"the network ran on a random subset of {max_matches} of the {n} matches (seed {seed}); "
                "the others are scored by their Sampson distance to its E"
            )
            warn = f"{warn}; {note}" if warn else note
        reasons.append(reason)
        warns.append(warn)
    ok = torch.tensor([not r for r in reasons], dtype=torch.bool, device=dev)
    nan = torch.full_like(pose["R"], math.nan)
    eye = torch.eye(3, dtype=pose["R"].dtype, device=dev)
    R_lin = torch.where(ok[:, None, None], pose["R"], nan)
    t_lin = torch.where(ok[:, None], pose["t"], torch.full_like(pose["t"], math.nan))
    x64 = x.double()
    if refine:  # beyond the paper: nacnet.refine, on the matches the network trusts
        sel = select_trusted(conf, inliers, sampled)
        ref = refine_poses(
            x64,
            torch.where(ok[:, None, None], R_lin, eye),
            torch.where(ok[:, None], t_lin, 1.0),
            sel,
            ok,
            mask,
            focal,
            min_support=min_inliers,
        )
        R = torch.where(ok[:, None, None], ref["R"], nan)
        t = torch.where(ok[:, None], ref["t"], torch.full_like(t_lin, math.nan))
        refined = ref["refined"] & ok
        for b, fb in enumerate(ref["fallback"]):
            if fb and ok[b]:
                warns[b] = f"{warns[b]}; {fb}" if warns[b] else fb
    else:
        R, t, refined = R_lin, t_lin, torch.zeros(B, dtype=torch.bool, device=dev)

    def _E(Rm: torch.Tensor, tv: torch.Tensor) -> torch.Tensor:
        Em = essential_from_pose(
            torch.where(ok[:, None, None], Rm, eye), torch.where(ok[:, None], tv, torch.ones_like(tv))
        )
        return torch.where(ok[:, None, None], Em, nan)

    E, E_lin = _E(R, t), _E(R_lin, t_lin)
    n_chei = torch.where(ok, n_good, 0)
    feats = quality_features(
        x64,
        mask,
        sampled,
        inliers.sum(1),
        n_chei,
        scores,
        conf,
        E,
        E_raw,
        pred["E_prev"].double(),
        R_lin,
        t_lin,
        R,
        t,
        focal,
    )
    quality = quality_score(feats, ok)
    support = torch.where(ok, torch.expm1(feats["log_support"]).round().long(), 0)
    if checks and min_quality > 0:
        q_l = quality.tolist()
        low = [b for b in range(B) if not reasons[b] and q_l[b] < min_quality]
        for b in low:
            reasons[b] = (
                f"untrusted: quality {q_l[b]:.2f} < {min_quality:g} (support {int(support[b])} of "
                f"{int(n_in_s[b])} predicted inliers within 1 px, nacnet.quality); the pose is likely "
                "wrong (min_quality=0 returns it anyway)"
            )
        if low:
            gone = torch.zeros(B, dtype=torch.bool, device=dev)
            gone[low] = True
            ok = ok & ~gone
            R, t, E = (
                torch.where(gone.view(-1, *[1] * (v.dim() - 1)), torch.full_like(v, math.nan), v) for v in (R, t, E)
            )
            R_lin, t_lin, E_lin = (
                torch.where(gone.view(-1, *[1] * (v.dim() - 1)), torch.full_like(v, math.nan), v)
                for v in (R_lin, t_lin, E_lin)
            )
            refined = refined & ok
    return {
        "E": E,
        "R": R,
        "t": t,
        "E_raw": E_raw,
        "E_linear": E_lin,
        "R_linear": R_lin,
        "t_linear": t_lin,
        "refined": refined,
        "support": support,
        "quality": quality,
        "quality_features": feats,
        "inliers": inliers,
        "scores": scores,
        "confidence": conf,
        "x_denoised": xd,
        "sampled": sampled,
        "num_matches": count,
        "num_inliers": inliers.sum(1),
        "num_cheirality": torch.where(ok, n_good, 0),
        "success": ok,
        "reason": reasons,
        "warning": warns,
    }


# ----------------------------------------------------------------------------------------------
# public entry points


def _warn_subsampled(counts: Sequence[int], max_matches: int | None, seed: int) -> None:
    if max_matches is None:
        return
    big = [n for n in counts if n > max_matches]
    if big:
        warnings.warn(
            f"{len(big)} pair(s) have more than max_matches={max_matches} matches (up to {max(big)}): the network "
            f"runs on a random subset of {max_matches} per pair (seed {seed}); the other matches are scored by "
            "their Sampson distance to the estimated E",
            UserWarning,
            stacklevel=3,
        )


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


def _run(
    k0: torch.Tensor,
    k1: torch.Tensor,
    K0: torch.Tensor,
    K1: torch.Tensor,
    mask: torch.Tensor,
    model: NACNet,
    max_matches: int | None,
    seed: int,
    min_inliers: int,
    checks: bool,
    ratios: torch.Tensor | None = None,
    mutual: torch.Tensor | None = None,
    refine: bool = True,
    min_quality: float | None = None,
) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """Normalize once, run the core, map the denoised matches back to pixels, copy to the host."""
    x = torch.cat([to_normalized(k0, K0), to_normalized(k1, K1)], -1)  # (B, N, 4) float64
    _check_magnitude(x, mask, "kpts / K: the normalized keypoints K^-1 [u, v, 1]")
    focal = 0.25 * (K0[:, 0, 0] + K0[:, 1, 1] + K1[:, 0, 0] + K1[:, 1, 1])
    core = estimate_from_normalized(
        x,
        model,
        mask,
        max_matches=max_matches,
        seed=seed,
        min_inliers=min_inliers,
        checks=checks,
        focal=focal,
        ratios=ratios,
        mutual=mutual,
        refine=refine,
        min_quality=min_quality,
    )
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


@_bounded_threads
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
            Integer / float16 input is converted; see the module docstring for the policies.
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
        checks: degeneracy checks (module docstring); False: the lineage's protocol only.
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
        dict with the keys :data:`RESULT_KEYS` (module docstring): ``E, R, t`` (X1 = R X0 + t,
        ``|t| = 1``; None unless ``success``), ``inliers (N,)`` bool, ``scores (N,)``,
        ``kpts0_denoised, kpts1_denoised (N, 2)`` pixels, ``num_inliers``, ``success``,
        ``reason``, ...; with ``mode="hybrid"`` also :data:`nacnet.hybrid.HYBRID_KEYS`
        (``solver``: ``"poselib"``, ``"opencv"`` or ``"ransac-free (fallback)"``, ...).
    Raises:
        ValueError: malformed keypoints, intrinsics, ratios or mutual flags, bad options, or a
            side-information model called without the ``ratios`` / ``mutual`` it reads.
        FileNotFoundError: ``model=None`` and no shipped weights in this build.
    """
    _check_options(max_matches, seed, min_inliers)
    _check_refine(refine, min_quality)
    hopts = _check_mode(mode, hybrid, ratios)
    model, dev = _resolve_model(model, device, precision)
    _side_info_needed(model, ratios, mutual)
    k0, k1 = check_keypoints(kpts0, kpts1, dev)
    r, mu = check_side_info(ratios, mutual, k0.shape[0], dev)
    K0t = check_intrinsics(K0, "K0", dev)
    K1t = check_intrinsics(K1, "K1", dev)
    if K0t.dim() != 2 or K1t.dim() != 2:
        raise ValueError(
            "K0, K1: expected (3, 3) matrices for a single pair (use estimate_relative_pose_batch for stacks)"
        )
    n = k0.shape[0]
    if n < MIN_MATCHES:  # nothing to run the network on (but the same magnitude rule as below)
        if n:
            x = torch.cat([to_normalized(k0.double(), K0t.double()), to_normalized(k1.double(), K1t.double())], -1)
            _check_magnitude(
                x[None],
                torch.ones(1, n, dtype=torch.bool, device=dev),
                "kpts / K: the normalized keypoints K^-1 [u, v, 1]",
            )
        res = _too_few(k0, k1)
    else:
        _warn_subsampled([n], max_matches, seed)
        mask = torch.ones(1, n, dtype=torch.bool, device=dev)
        core, host = _run(
            k0[None],
            k1[None],
            K0t[None],
            K1t[None],
            mask,
            model,
            max_matches,
            seed,
            min_inliers,
            checks,
            None if r is None else r[None],
            None if mu is None else mu[None],
            refine,
            min_quality,
        )
        res = _to_result(core, 0, None, host)
    if hopts is not None:  # mode="hybrid": the network's ranking feeds PoseLib (nacnet.hybrid)
        from nacnet.hybrid import apply_hybrid

        res = apply_hybrid(res, k0, k1, K0t, K1t, r, hopts, seed)
    return res


def _check_mode(mode: Any, hybrid: Any, ratios: Any) -> Any:
    """``mode`` / ``hybrid`` arguments -> None (``"nacnet"``, RANSAC-free) or the hybrid options;
    ValueError for an unknown mode, bad options, options without ``mode="hybrid"``, or the
    ``"union"`` selection without ``ratios``."""
    from nacnet.hybrid import check_mode, resolve_options

    if check_mode(mode) != "hybrid":
        if hybrid is not None:
            raise ValueError(f"hybrid: options of the hybrid mode given, but mode is {mode!r}; pass mode='hybrid'")
        return None
    opts = resolve_options(hybrid)
    if opts.selection == "union" and ratios is None:
        raise ValueError(
            "ratios: the hybrid selection 'union' adds the matches that pass the Lowe ratio test and "
            "needs ratios= (nacnet.match_images returns them: m['ratios'])"
        )
    if opts.solver == "poselib":
        from nacnet.eval.baselines import _import_poselib

        _import_poselib()  # ImportError with the install hint, before any work
    return opts


def _too_few(k0: torch.Tensor, k1: torch.Tensor) -> dict[str, Any]:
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


def _stack_intrinsics(K: Any, name: str, B: int, dev: torch.device) -> torch.Tensor:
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


@_bounded_threads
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
    _check_options(max_matches, seed, min_inliers)
    _check_refine(refine, min_quality)
    hopts = _check_mode(mode, hybrid, ratios)
    model, dev = _resolve_model(model, device, precision)
    _side_info_needed(model, ratios, mutual, "(a list of (N_i,) arrays, one per pair, or padded (B, N))")
    r_pad = mu_pad = None
    if isinstance(kpts0, (list, tuple)):  # one array per pair (a nested list is read the same way)
        if not isinstance(kpts1, (list, tuple)) or len(kpts1) != len(kpts0):
            raise ValueError(
                f"kpts1: expected a list of {len(kpts0)} arrays like kpts0, got "
                f"{len(kpts1) if isinstance(kpts1, (list, tuple)) else type(kpts1).__name__}"
            )
        if len(kpts0) == 0:
            return []
        if mask is not None:
            raise ValueError("mask: only for padded (B, N, 2) input, not for lists of arrays")
        pairs = []
        for name, v in (("ratios", ratios), ("mutual", mutual)):
            if v is not None and (not isinstance(v, (list, tuple)) or len(v) != len(kpts0)):
                raise ValueError(
                    f"{name}: expected a list of {len(kpts0)} (N_i,) arrays like kpts0, got "
                    f"{f'{len(v)} items' if isinstance(v, (list, tuple)) else type(v).__name__}"
                )
        sides = []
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
        for i, (a, b) in enumerate(pairs):
            k0[i, : ns[i]] = a
            k1[i, : ns[i]] = b
            m[i, : ns[i]] = True
        if ratios is not None:
            r_pad = torch.ones(B, N, dtype=torch.float64, device=dev)
            for i, (r, _) in enumerate(sides):
                r_pad[i, : ns[i]] = r
        if mutual is not None:
            mu_pad = torch.zeros(B, N, dtype=torch.bool, device=dev)
            for i, (_, mu) in enumerate(sides):
                mu_pad[i, : ns[i]] = mu
        trim: list[int | None] = list(ns)
    else:
        k0 = _as_tensor(kpts0, "kpts0", dev)
        k1 = _as_tensor(kpts1, "kpts1", dev)
        for name, k in (("kpts0", k0), ("kpts1", k1)):
            if k.dim() != 3 or k.shape[-1] != 2:
                raise ValueError(
                    f"{name}: expected a list of (N_i, 2) arrays or a padded (B, N, 2) array, "
                    f"got shape {tuple(k.shape)}"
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
        trim = [None] * B
        if B == 0:
            return []
        r_pad, mu_pad = ratios, mutual  # (B, N): checked (shape, values at real matches) by the core
    K0t = _stack_intrinsics(K0, "K0", B, dev)
    K1t = _stack_intrinsics(K1, "K1", B, dev)
    _warn_subsampled(m.sum(1).tolist(), max_matches, seed)
    core, host = _run(
        k0, k1, K0t, K1t, m, model, max_matches, seed, min_inliers, checks, r_pad, mu_pad, refine, min_quality
    )
    out = [_to_result(core, b, trim[b], host) for b in range(B)]
    if hopts is not None:  # mode="hybrid": PoseLib per pair on the network's ranking (nacnet.hybrid)
        from nacnet.hybrid import apply_hybrid

        rp = None if r_pad is None else _as_tensor(r_pad, "ratios")
        for b in range(B):
            n_b = trim[b] if trim[b] is not None else N
            out[b] = apply_hybrid(
                out[b],
                k0[b, :n_b],
                k1[b, :n_b],
                K0t[b],
                K1t[b],
                None if rp is None else rp[b, :n_b],
                hopts,
                seed,
                real=None if trim[b] is not None else m[b].cpu().numpy(),
            )
    return out


# ----------------------------------------------------------------------------------------------
# per-stage timing (nacnet.timing: `nacnet estimate --verbose`, benchmarks/inference_speed.py);
# free while no nacnet.timing.record() is open


def _timed_stages() -> None:
    from nacnet.timing import stage

    g = globals()
    for name, label in (
        ("check_keypoints", "input checks"),
        ("check_intrinsics", "input checks"),
        ("check_side_info", "input checks"),
        ("_check_magnitude", "input checks"),
        ("_side_batch", "side features"),
        ("pose_from_prediction", "pose: decompose E + cheirality"),
        ("sampson_distance", "Sampson distances"),
        ("_degeneracy_stats", "degeneracy checks"),
        ("_to_result", "result building"),
    ):
        if name in g:  # a renamed function loses its mark, not the import (tests/test_timing.py checks the stages)
            g[name] = stage(label)(g[name])
    # nacnet.refine.refine_poses and nacnet.hybrid.apply_hybrid carry their own stage marks


_timed_stages()
