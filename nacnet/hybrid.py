"""Hybrid mode: the network's per-match inlier probability chooses and orders the matches for
PoseLib's five-point LO-RANSAC (or OpenCV USAC).

Beyond the paper's RANSAC-free estimator (which stays the default): the paper's appendix already
runs RANSAC on its predicted inliers; here the network's inlier probability ``s_i = 1 - p_out``
(the ``scores`` of :func:`nacnet.estimate_relative_pose`) feeds PoseLib 2.x
``estimate_relative_pose`` (five-point minimal solver, LO-RANSAC, then non-linear refinement of
``(R, t)`` on the inliers with a Cauchy loss), which is more accurate today than the RANSAC-free
pose of the shipped weights (numbers: ``benchmarks/RESULTS.md``, issue 24).

Steps, on one pair (:func:`estimate_from_scores`, pure numpy + PoseLib; usable with the ONNX
outputs, ``scores = 1 / (1 + exp(logits))``):

1. selection (:func:`select_matches`, :class:`HybridOptions` ``selection``):
   ``"top"``: the ``fraction`` of the matches with the highest scores (ties at the cut are all
   kept, so a constant score keeps every match); ``"prob"``: the matches with
   ``score > min_prob``; ``"union"``: those plus every match that passes the Lowe ratio test
   (``ratio < ratio_max``; needs ``ratios``); ``"all"``: every match. At least
   ``min_selected`` matches are kept (the best-scored ones, ties included) when the rule
   keeps fewer;
2. order: the selected matches sorted by decreasing score (stable: ties keep the input order);
   with ``prosac=True`` PoseLib samples progressively in that order (PROSAC,
   ``RansacOptions.progressive_sampling``), else uniformly;
3. solver: ``"poselib"`` (``max_epipolar_error = threshold_px``, ``seed``) or ``"opencv"``
   (``cv2.USAC_DEFAULT`` LO-RANSAC through :func:`nacnet.geometry.classical.estimate`, method
   ``opencv-lo-ransac``, on the ordered selection; PROSAC ordering is not used there);
4. the pose: ``E = [t]x R`` (unit Frobenius norm) of the solver's ``(R, t)``; inliers = the
   solver's inlier mask mapped back to all N matches (matches left out by the selection are not
   inliers); ``num_cheirality`` = inliers triangulated in front of both cameras (midpoint depths).

:func:`apply_hybrid` turns a RANSAC-free result dict (:mod:`nacnet.api`) into the hybrid one:
same keys, the solver's pose and inliers, and ``solver`` / ``mode`` / ``num_selected`` /
``ransac_iterations`` / ``time_ransac_s``; where the solver finds no model it returns the
RANSAC-free pose unchanged (refined, as the API's default mode ``"nacnet"``, unless
``refine=False``) with ``solver = "ransac-free (fallback)"`` and a warning (also
``warnings.warn``). Keys that describe the network's own pose stay those of the RANSAC-free
pose: ``E_raw``, ``E_linear`` / ``R_linear`` / ``t_linear``, ``quality`` and ``support``
(:mod:`nacnet.quality` scores the network's pose, not the solver's); ``refined`` is False
when the solver's pose is returned; ``scores``, ``confidence`` and the denoised keypoints are
the network's.

Coordinates: keypoints in pixels (OpenCV convention, integer coordinates at pixel centres);
intrinsics ``(3, 3)`` pixels; pose ``T_0to1``: X1 = R X0 + t, ``|t| = 1``; ``E = [t]x R`` so
that ``x1^T E x0 = 0`` for normalized points ``K^-1 [u, v, 1]``.
"""

from __future__ import annotations

import dataclasses
import time
import warnings
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from nacnet.timing import stage

__all__ = [
    "MODES",
    "SELECTIONS",
    "SOLVERS",
    "HYBRID_KEYS",
    "HybridOptions",
    "check_mode",
    "resolve_mode",
    "resolve_options",
    "select_matches",
    "estimate_from_scores",
    "apply_hybrid",
]

MODES: tuple[str, ...] = ("nacnet", "hybrid")
MODE_ALIASES: dict[str, str] = {"ransac-free": "nacnet"}  # the name of the default mode
SELECTIONS: tuple[str, ...] = ("top", "prob", "union", "all")
SOLVERS: tuple[str, ...] = ("poselib", "opencv")
# keys the hybrid mode adds to the result dict of nacnet.api (RESULT_KEYS)
HYBRID_KEYS: tuple[str, ...] = ("mode", "solver", "num_selected", "ransac_iterations", "time_ransac_s")
MIN_POSE_MATCHES = 5  # the five-point solver


@dataclass(frozen=True)
class HybridOptions:
    """Settings of the hybrid mode (module docstring); the defaults are the rule chosen on the
    validation scenes (``benchmarks/hybrid.py``, ``benchmarks/RESULTS.md``, "Issue 24"): the
    matches with inlier probability > 0.5 (the network's own predicted inliers; at least the
    best 50), in score order, uniform sampling (PROSAC measured no better and slower), PoseLib
    at 0.5 px with its default 100000 iterations cap. Best mAP@5 of the 29 rows on the 127
    validation pairs (92.9 %, PoseLib alone on ratio-test matches 92.1 %); the differences
    between the leading rules are one or two pairs.

    - ``selection``: ``"top"``, ``"prob"``, ``"union"`` or ``"all"`` (:data:`SELECTIONS`).
    - ``fraction``: share of the matches ``"top"`` keeps, in (0, 1].
    - ``min_prob``: inlier-probability threshold of ``"prob"`` / ``"union"``, in [0, 1).
    - ``ratio_max``: Lowe ratio test of ``"union"`` (``ratio < ratio_max``), in (0, 1].
    - ``prosac``: PROSAC (progressive) sampling in score order (PoseLib only).
    - ``solver``: ``"poselib"`` or ``"opencv"`` (:data:`SOLVERS`).
    - ``threshold_px``: inlier threshold in pixels (PoseLib ``max_epipolar_error``; OpenCV
      ``threshold_px / mean focal`` on normalized coordinates).
    - ``max_iters``: RANSAC iterations cap (None: PoseLib's default 100000, OpenCV 1000).
    - ``min_selected``: keep at least this many matches (best scores first).
    """

    selection: str = "prob"
    fraction: float = 0.5
    min_prob: float = 0.5
    ratio_max: float = 0.8
    prosac: bool = False
    solver: str = "poselib"
    threshold_px: float = 0.5
    max_iters: int | None = None
    min_selected: int = 50

    def __post_init__(self) -> None:
        def num(name: str, lo: float, hi: float, lo_open: bool, hi_open: bool) -> None:
            v = getattr(self, name)
            ok = isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool) and np.isfinite(v)
            ok = ok and (v > lo if lo_open else v >= lo) and (v < hi if hi_open else v <= hi)
            if not ok:
                span = f"{'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}"
                raise ValueError(f"hybrid option {name}: expected a number in {span}, got {v!r}")
            object.__setattr__(self, name, float(v))

        if self.selection not in SELECTIONS:
            raise ValueError(
                f"hybrid option selection: expected one of {', '.join(SELECTIONS)}, got {self.selection!r}"
            )
        if self.solver not in SOLVERS:
            raise ValueError(f"hybrid option solver: expected one of {', '.join(SOLVERS)}, got {self.solver!r}")
        num("fraction", 0.0, 1.0, True, False)
        num("min_prob", 0.0, 1.0, False, True)
        num("ratio_max", 0.0, 1.0, True, False)
        num("threshold_px", 0.0, np.inf, True, True)
        if not isinstance(self.prosac, (bool, np.bool_)):
            raise ValueError(f"hybrid option prosac: expected True or False, got {self.prosac!r}")
        for name, allow_none in (("max_iters", True), ("min_selected", False)):
            v = getattr(self, name)
            if v is None and allow_none:
                continue
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(
                    f"hybrid option {name}: expected a positive integer{' or None' if allow_none else ''}, got {v!r}"
                )

    @property
    def label(self) -> str:
        """Short name of the rule, e.g. ``top0.5+prosac`` (benchmark rows)."""
        sel = {
            "top": f"top{self.fraction:g}",
            "prob": f"p>{self.min_prob:g}",
            "union": f"p>{self.min_prob:g}|ratio<{self.ratio_max:g}",
            "all": "all",
        }[self.selection]
        return (
            f"{sel}{'+prosac' if self.prosac and self.solver == 'poselib' else ''}"
            + ("" if self.solver == "poselib" else f"/{self.solver}")
            + ("" if self.max_iters is None else f", max {self.max_iters} it")
        )


def check_mode(mode: Any) -> str:
    """``mode`` of the estimation entry points -> its canonical name: ``"nacnet"`` (default: the
    network's RANSAC-free pose, refined unless ``refine=False``; alias ``"ransac-free"``) or
    ``"hybrid"``; ValueError otherwise."""
    if isinstance(mode, str) and mode in MODE_ALIASES:
        return MODE_ALIASES[mode]
    if not isinstance(mode, str) or mode not in MODES:
        raise ValueError(
            f"mode: expected one of {', '.join(repr(m) for m in MODES)} (or 'ransac-free', "
            f"the same as 'nacnet'), got {mode!r}"
        )
    return mode


def resolve_options(options: HybridOptions | Mapping[str, Any] | None) -> HybridOptions:
    """A :class:`HybridOptions` from None (defaults), an instance, or a dict of its fields."""
    if options is None:
        return HybridOptions()
    if isinstance(options, HybridOptions):
        return options
    if isinstance(options, Mapping):
        names = {f.name for f in dataclasses.fields(HybridOptions)}
        bad = sorted(set(options) - names)
        if bad:
            raise ValueError(f"hybrid options: unknown key(s) {bad}; accepted: {sorted(names)}")
        return HybridOptions(**options)
    raise ValueError(
        f"hybrid: expected a nacnet.hybrid.HybridOptions, a dict of its fields or None, got {type(options).__name__}"
    )


def resolve_mode(mode: Any, hybrid: Any, ratios: Any) -> HybridOptions | None:
    """The ``mode`` / ``hybrid`` arguments of the entry points -> None (``"nacnet"``, RANSAC-free)
    or the hybrid options; ValueError for an unknown mode, bad options, options without
    ``mode="hybrid"``, or the ``"union"`` selection without ``ratios``; ImportError (with the
    install hint) when the PoseLib solver is chosen and PoseLib is missing, before any work."""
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
        from nacnet.geometry.classical import _import_poselib  # lazy: keeps `nacnet --help` torch-free

        _import_poselib()
    return opts


# ----------------------------------------------------------------------------------------------
# selection


def _top_with_ties(scores: np.ndarray, k: int) -> np.ndarray:
    """Mask of the ``k`` highest scores, plus every match tied with the k-th."""
    n = len(scores)
    if k >= n:
        return np.ones(n, dtype=bool)
    kth = np.partition(scores, n - k)[n - k]
    return scores >= kth


def select_matches(scores: np.ndarray, ratios: np.ndarray | None, options: HybridOptions) -> np.ndarray:
    """Indices of the matches given to the solver, in decreasing score order (stable).

    Args:
        scores: ``(N,)`` inlier probabilities (any real values: only their order and, for
            ``"prob"`` / ``"union"``, the threshold matter).
        ratios: ``(N,)`` Lowe ratios (needed by ``"union"``), or None.
        options: the rule (:class:`HybridOptions`).
    Returns:
        ``(M,)`` int64 indices into the N matches.
    """
    scores = np.asarray(scores, dtype=np.float64)
    n = len(scores)
    sel = options.selection
    if sel == "all":
        keep = np.ones(n, dtype=bool)
    elif sel == "top":
        keep = _top_with_ties(scores, int(np.ceil(options.fraction * n)))
    else:
        keep = scores > options.min_prob
        if sel == "union":
            if ratios is None:
                raise ValueError("hybrid selection 'union' needs the Lowe ratios of the matches (ratios=...)")
            keep |= np.asarray(ratios, dtype=np.float64) < options.ratio_max
    if keep.sum() < options.min_selected:
        keep |= _top_with_ties(scores, options.min_selected)
    idx = np.flatnonzero(keep)
    return idx[np.argsort(-scores[idx], kind="stable")]  # decreasing score, ties in input order


# ----------------------------------------------------------------------------------------------
# solver


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _normalize(k: np.ndarray, K: np.ndarray) -> np.ndarray:
    h = np.concatenate([k, np.ones((len(k), 1))], 1)
    x = np.linalg.solve(K, h.T).T
    return x[:, :2] / x[:, 2:]


def count_in_front(R: np.ndarray, t: np.ndarray, x0: np.ndarray, x1: np.ndarray) -> int:
    """Matches (normalized ``(M, 2)`` each) whose midpoint triangulation under ``X1 = R X0 + t``
    has positive depth in both cameras: solve ``d1 b1 - d0 R b0 = t`` in least squares."""
    if len(x0) == 0:
        return 0
    b0 = np.concatenate([x0, np.ones((len(x0), 1))], 1) @ R.T  # R b0
    b1 = np.concatenate([x1, np.ones((len(x1), 1))], 1)
    # normal equations of [-R b0, b1] [d0, d1]^T = t
    a = (b0 * b0).sum(1)
    b = -(b0 * b1).sum(1)
    c = (b1 * b1).sum(1)
    r0 = -(b0 @ t)
    r1 = b1 @ t
    det = a * c - b * b
    with np.errstate(divide="ignore", invalid="ignore"):
        d0 = (c * r0 - b * r1) / det
        d1 = (a * r1 - b * r0) / det
    return int(((d0 > 0) & (d1 > 0) & (np.abs(det) > 1e-15)).sum())


def _poselib_cameras(
    K0: np.ndarray, K1: np.ndarray, k0: np.ndarray, k1: np.ndarray
) -> tuple[np.ndarray, np.ndarray, dict[str, Any], dict[str, Any]]:
    """Pixel points and PoseLib PINHOLE cameras. Without skew: the real cameras (as the
    ``poselib`` baseline); with skew (PINHOLE has none): the normalized points seen by a
    skew-free virtual camera of the mean focal length."""
    from nacnet.geometry.classical import _camera_dict  # lazy: keeps `nacnet --help` torch-free

    if abs(K0[0, 1]) <= 1e-12 and abs(K1[0, 1]) <= 1e-12:
        return k0, k1, _camera_dict(K0, None, "image_size0"), _camera_dict(K1, None, "image_size1")
    f = 0.25 * (K0[0, 0] + K0[1, 1] + K1[0, 0] + K1[1, 1])
    cam = {"model": "PINHOLE", "width": 1, "height": 1, "params": [f, f, 0.0, 0.0]}
    return f * _normalize(k0, K0), f * _normalize(k1, K1), cam, dict(cam)


def _run_poselib(
    k0: np.ndarray, k1: np.ndarray, K0: np.ndarray, K1: np.ndarray, options: HybridOptions, seed: int
) -> tuple[np.ndarray | None, np.ndarray | None, np.ndarray, int | None, str]:
    """(R, t, inlier mask (M,), iterations, reason) of PoseLib on the ordered selection."""
    from nacnet.geometry.classical import _import_poselib  # lazy: keeps `nacnet --help` torch-free

    poselib = _import_poselib()
    p0, p1, cam0, cam1 = _poselib_cameras(K0, K1, k0, k1)
    ransac = {
        "max_epipolar_error": options.threshold_px,
        "seed": int(seed) % 2**32,
        "progressive_sampling": bool(options.prosac),
    }
    if options.max_iters is not None:
        m = int(options.max_iters)
        ransac.update(
            max_iterations=m,
            max_prosac_iterations=m,
            min_iterations=min(m, int(poselib.RansacOptions()["min_iterations"])),
        )
    m = len(k0)
    try:
        pose, info = poselib.estimate_relative_pose(
            np.ascontiguousarray(p0), np.ascontiguousarray(p1), cam0, cam1, ransac, {}
        )
    except (RuntimeError, ValueError) as exc:
        return None, None, np.zeros(m, dtype=bool), None, f"PoseLib error: {exc}"
    inl = np.asarray(info.get("inliers", np.zeros(m, dtype=bool)), dtype=bool).reshape(-1)
    if inl.shape != (m,):
        inl = np.zeros(m, dtype=bool)
    iters = int(info["iterations"]) if "iterations" in info else None
    R = np.asarray(pose.R, dtype=np.float64)
    t = np.asarray(pose.t, dtype=np.float64).reshape(3)
    if inl.sum() < MIN_POSE_MATCHES:
        return None, None, inl, iters, f"PoseLib found no model with at least {MIN_POSE_MATCHES} inliers"
    if not (np.isfinite(R).all() and np.isfinite(t).all()) or np.linalg.norm(t) < 1e-12:
        return None, None, inl, iters, "PoseLib returned a non-finite or zero-translation pose"
    return R, t / np.linalg.norm(t), inl, iters, ""


def _run_opencv(
    k0: np.ndarray, k1: np.ndarray, K0: np.ndarray, K1: np.ndarray, options: HybridOptions, seed: int
) -> tuple[np.ndarray | None, np.ndarray | None, np.ndarray, int | None, str]:
    from nacnet.geometry.classical import estimate  # lazy: keeps `nacnet --help` torch-free

    opts = {} if options.max_iters is None else {"max_iters": int(options.max_iters)}
    res = estimate(
        "opencv-lo-ransac", k0, k1, K0, K1, threshold_px=options.threshold_px, seed=int(seed) % 2**31, **opts
    )
    if not res["success"]:
        return None, None, res["inliers"], None, f"OpenCV USAC: {res['reason']}"
    return res["R"], res["t"], res["inliers"], None, ""


def _as_pixels(a: Any, name: str) -> np.ndarray:
    if hasattr(a, "detach"):
        a = a.detach().cpu().numpy()
    return np.asarray(a, dtype=np.float64)


def estimate_from_scores(
    kpts0: Any,
    kpts1: Any,
    K0: Any,
    K1: Any,
    scores: Any,
    *,
    ratios: Any = None,
    options: HybridOptions | Mapping[str, Any] | None = None,
    seed: int = 0,
) -> dict[str, Any]:
    """Relative pose from pixel matches and per-match scores: select, order, robust solver.

    The hybrid mode without the network: for scores from elsewhere (the ONNX file's outputs,
    ``scores = 1 / (1 + exp(logits))``; another model's). Inputs are validated with the same
    rules and messages as :func:`nacnet.estimate_relative_pose`.

    Args:
        kpts0, kpts1: ``(N, 2)`` pixel keypoints (OpenCV convention).
        K0, K1: ``(3, 3)`` intrinsics in pixels.
        scores: ``(N,)`` per-match scores, higher = more likely an inlier (finite).
        ratios: ``(N,)`` Lowe ratios in [0, 1] (needed by the ``"union"`` selection).
        options: :class:`HybridOptions` (or a dict of its fields; None: the defaults).
        seed: seed of PoseLib's RANSAC (non-negative integer).
    Returns:
        dict: ``E (3, 3)``, ``R (3, 3)``, ``t (3,)`` (None unless ``success``; X1 = R X0 + t,
        ``|t| = 1``, ``E = [t]x R``), ``inliers (N,)`` bool, ``selected (N,)`` bool,
        ``num_inliers``, ``num_selected``, ``num_cheirality``, ``success``, ``reason``,
        ``solver``, ``ransac_iterations`` (PoseLib's count; None for OpenCV), ``time_ransac_s``.
    Raises:
        ValueError: malformed keypoints, intrinsics, scores, ratios or options.
    """
    import torch  # lazy (as the next): `import nacnet.hybrid` stays free of torch, the CLI reads MODES first

    from nacnet.inference import check_intrinsics, check_keypoints, check_side_info

    opts = resolve_options(options)
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= seed < 2**63:
        raise ValueError(f"seed: expected a non-negative integer, got {seed!r}")
    k0t, k1t = check_keypoints(kpts0, kpts1, torch.device("cpu"))
    n = k0t.shape[0]
    r, _ = check_side_info(ratios, None, n, torch.device("cpu"))
    K0n = check_intrinsics(K0, "K0", torch.device("cpu")).numpy()
    K1n = check_intrinsics(K1, "K1", torch.device("cpu")).numpy()
    if K0n.shape != (3, 3) or K1n.shape != (3, 3):
        raise ValueError("K0, K1: expected (3, 3) matrices for a single pair")
    s = _as_pixels(scores, "scores")
    if s.ndim != 1 or s.shape[0] != n:
        raise ValueError(f"scores: expected ({n},) per-match scores, one per match like kpts0, got shape {s.shape}")
    if not np.isfinite(s).all():
        raise ValueError("scores: expected finite per-match scores, got NaN or inf")
    k0, k1 = k0t.numpy(), k1t.numpy()
    return _solve(k0, k1, K0n, K1n, s, None if r is None else r.numpy(), opts, int(seed))


def _solve(
    k0: np.ndarray,
    k1: np.ndarray,
    K0: np.ndarray,
    K1: np.ndarray,
    scores: np.ndarray,
    ratios: np.ndarray | None,
    opts: HybridOptions,
    seed: int,
) -> dict[str, Any]:
    """:func:`estimate_from_scores` on validated numpy inputs."""
    n = len(k0)
    out: dict[str, Any] = {
        "E": None,
        "R": None,
        "t": None,
        "inliers": np.zeros(n, dtype=bool),
        "selected": np.zeros(n, dtype=bool),
        "num_inliers": 0,
        "num_selected": 0,
        "num_cheirality": 0,
        "success": False,
        "reason": "",
        "solver": opts.solver,
        "ransac_iterations": None,
        "time_ransac_s": 0.0,
    }
    if n < MIN_POSE_MATCHES:
        out["reason"] = f"only {n} match(es); the five-point solver needs at least {MIN_POSE_MATCHES}"
        return out
    idx = select_matches(scores, ratios, opts)
    out["selected"][idx] = True
    out["num_selected"] = int(len(idx))
    run = _run_poselib if opts.solver == "poselib" else _run_opencv
    start = time.perf_counter()
    R, t, inl, iters, reason = run(k0[idx], k1[idx], K0, K1, opts, seed)
    out["time_ransac_s"] = time.perf_counter() - start
    out["ransac_iterations"] = iters
    if R is None:
        out["reason"] = reason
        return out
    inliers = np.zeros(n, dtype=bool)
    inliers[idx[inl]] = True
    E = _skew(t) @ R
    out.update(
        E=E / np.linalg.norm(E),
        R=R,
        t=t,
        inliers=inliers,
        num_inliers=int(inliers.sum()),
        success=True,
        num_cheirality=count_in_front(R, t, _normalize(k0[inliers], K0), _normalize(k1[inliers], K1)),
    )
    return out


@stage("hybrid: PoseLib LO-RANSAC")  # nacnet.timing (--verbose)
def apply_hybrid(
    result: dict[str, Any],
    kpts0: Any,
    kpts1: Any,
    K0: Any,
    K1: Any,
    ratios: Any,
    options: HybridOptions,
    seed: int,
    real: np.ndarray | None = None,
    stacklevel: int = 3,
) -> dict[str, Any]:
    """The hybrid result of one pair from its RANSAC-free ``result`` (:mod:`nacnet.api` dict,
    whose ``scores`` are the network's inlier probabilities) and its validated inputs (pixels
    ``(N, 2)``, ``(3, 3)`` intrinsics, ``(N,)`` ratios or None; numpy or torch, any device).
    ``real``: ``(N,)`` bool, the real matches of a padded pair (None: all).

    Returns the same keys as ``result`` plus :data:`HYBRID_KEYS`; the solver's pose, inliers and
    counts where it finds a model, else the RANSAC-free pose with a warning. A pair the network
    did not run on (fewer than 8 matches) is returned as it is (``solver = "none"``).
    """
    from nacnet.inference import FEW_INLIERS, MIN_MATCHES, few_inliers_warning  # lazy: see estimate_from_scores

    res = dict(result)
    res.update(mode="hybrid", solver="none", num_selected=0, ransac_iterations=None, time_ransac_s=0.0)
    if res["num_matches"] < MIN_MATCHES:
        return res
    k0, k1, K0, K1 = (_as_pixels(v, "") for v in (kpts0, kpts1, K0, K1))
    r = None if ratios is None else _as_pixels(ratios, "").clip(0.0, 1.0)
    sc = np.asarray(res["scores"], dtype=np.float64)
    idx = np.arange(len(k0)) if real is None else np.flatnonzero(np.asarray(real, dtype=bool))
    h = _solve(k0[idx], k1[idx], K0, K1, sc[idx], None if r is None else r[idx], options, seed)
    if real is not None:  # back to the padded columns
        inl = np.zeros(len(k0), dtype=bool)
        inl[idx[h["inliers"]]] = True
        h["inliers"] = inl
    res.update(
        num_selected=h["num_selected"], ransac_iterations=h["ransac_iterations"], time_ransac_s=h["time_ransac_s"]
    )
    if h["success"]:
        warn = ""
        if h["num_inliers"] < FEW_INLIERS:
            warn = few_inliers_warning(h["num_inliers"])
        if result["reason"].startswith("degenerate"):
            note = f"the RANSAC-free checks flagged the network's inliers: {result['reason']}"
            warn = f"{warn}; {note}" if warn else note
        res.update(
            E=h["E"],
            R=h["R"],
            t=h["t"],
            inliers=h["inliers"],
            num_inliers=h["num_inliers"],
            num_cheirality=h["num_cheirality"],
            success=True,
            reason="",
            warning=warn,
            solver=options.solver,
            refined=False,
        )
        return res
    note = f"hybrid: {h['reason']} on the {h['num_selected']} selected matches; returning the RANSAC-free pose" + (
        "" if result["success"] else f" (which failed too: {result['reason']})"
    )
    warnings.warn(note, UserWarning, stacklevel=stacklevel)
    res["warning"] = f"{result['warning']}; {note}" if result.get("warning") else note
    res["solver"] = "ransac-free (fallback)"
    return res
