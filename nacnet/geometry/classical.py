"""Classical robust estimators (OpenCV, PoseLib RANSAC of the essential matrix) behind one interface.

The baselines that nacnet is benchmarked against (:mod:`nacnet.eval.baselines` re-exports this
module) and the independent pose of the photo-set checks (:mod:`nacnet.data.pose_check`). Plain
NumPy / OpenCV / PoseLib on one pair (torch tensors are accepted, torch is not imported; no model, no
I/O), so every layer may use it.

Every method takes pixel matches ``kpts0, kpts1 (N, 2)`` (OpenCV convention: integer
coordinates at pixel centres) and intrinsics ``K0, K1 (3, 3)`` and returns the same
:class:`EstimatorResult` dict (PoseLib/pycolmap info-dict style)::

    result = estimate("opencv-magsac", kpts0, kpts1, K0, K1)       # default threshold
    if result["success"]:
        R, t = result["R"], result["t"]                            # X1 = R X0 + t, |t| = 1

Methods (:data:`METHODS`):

``opencv-ransac``
    ``cv2.findEssentialMat(..., method=cv2.RANSAC)``: plain RANSAC with Nister's five-point
    solver, no local optimisation.
``opencv-lo-ransac``
    ``cv2.USAC_DEFAULT``: OpenCV's USAC framework, MSAC score, inner + iterative local
    optimisation (LO-RANSAC).
``opencv-gc-ransac``
    ``cv2.USAC_ACCURATE``: the same USAC pipeline with graph-cut local optimisation
    (GC-RANSAC) in place of LO-RANSAC's.
``opencv-magsac``
    ``cv2.USAC_MAGSAC``: MAGSAC++ scoring and sigma-consensus++ local optimisation. Its
    threshold is the *maximum noise scale* sigma_max that MAGSAC++ marginalises over, not a
    hard inlier threshold; it has its own tuned default in :data:`DEFAULT_THRESHOLDS_PX`.
``poselib``
    ``poselib.estimate_relative_pose`` (PoseLib 2.x, pinned ``>=2.0.5,<3``: 3.0 changed the
    options): LO-RANSAC with the five-point solver, then non-linear refinement of (R, t) on
    the inliers (Cauchy loss); threshold ``max_epipolar_error`` in pixels.

OpenCV protocol (as ``../shared/data/baselines_dev.md``): ``findEssentialMat`` on
*normalized* coordinates ``K^-1 [u, v, 1]`` with an identity camera matrix, threshold
``threshold_px / mean(fx0, fy0, fx1, fy1)``, ``prob=0.999``, ``maxIters=1000``, then
``cv2.recoverPose`` (cheirality check) on the RANSAC inliers. When ``findEssentialMat``
returns several stacked solutions (a ``(3k, 3)`` array: it happens for ``cv2.RANSAC`` when
exactly 5 matches are given, the minimal solver then returns all its real roots), each
candidate's inliers (RANSAC mask and Sampson distance <= threshold) are passed to
``recoverPose`` and the candidate with most inliers in front of both cameras is kept (first one
on ties); its inlier set is returned. (The cheirality count alone does not separate candidates:
a wrong E can have every point in front of both cameras.) The returned ``E`` is ``[t]x R`` of
the recovered pose with unit Frobenius norm (the essential-manifold projection of OpenCV's
estimate, up to sign), so that ``E``, ``R`` and ``t`` always agree. ``inliers`` is the robust
estimator's inlier mask (for OpenCV the mask from ``findEssentialMat``, before the cheirality
check; the cheirality count is in ``info["num_cheirality"]``).

Determinism: each call is deterministic for a given input and ``seed``. ``cv2.setRNGSeed(seed)``
is called before each OpenCV estimation, but OpenCV 4.x ignores the global RNG here:
``cv2.RANSAC`` seeds its own generator with a fixed constant (``RNG((uint64)-1)``) and the
``USAC_*`` flags use a fixed random state 0, so the OpenCV output does not depend on ``seed``
(``docs/baselines.md``). PoseLib's ``RansacOptions.seed``
(present in 2.0.5) is set to ``seed``, and does change its output. OpenCV runs with 1 thread
during the call (``num_threads=1``, the baselines_dev protocol, so timings are single-core and
comparable); the previous thread count is restored afterwards.

``opencv-gc-ransac`` (``USAC_ACCURATE``) returns the same essential matrix as ``opencv-lo-ransac``
(``USAC_DEFAULT``) with the OpenCV 4.x builds used here, at a higher cost, so it is not an
independent baseline (the measurements: ``docs/baselines.md``).

Failures never raise: fewer than 5 matches, a degenerate configuration (the 9-column epipolar
constraint matrix has rank < 5, e.g. all matches identical or on one line through both
images), no model found, a ``cv2.error``, or fewer than 5 matches passing the cheirality check
give ``success=False``, ``E = R = t = None``, an all-False ``inliers`` and a ``reason``. With a
(near) zero baseline OpenCV fails the cheirality check, while PoseLib returns a pose whose ``t``
is arbitrary (the translation is undefined; this is not detected). Bad arguments (wrong shapes
or types, non-finite keypoints or intrinsics, unknown method or option, non-positive
threshold) raise ``ValueError``; ``method="poselib"`` without PoseLib 2.x raises ``ImportError``.

Input filtering is the caller's job: the classical methods are normally given ratio-test
filtered matches (:func:`ratio_filter`, ratio < 0.8), and :data:`DEFAULT_THRESHOLDS_PX` is tuned
for that input (:data:`DEFAULT_THRESHOLDS_PX_UNFILTERED` for all matches).
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from typing import Any, TypedDict

import cv2
import numpy as np

__all__ = [
    "METHODS",
    "DEFAULT_THRESHOLDS_PX",
    "DEFAULT_THRESHOLDS_PX_UNFILTERED",
    "SWEEP_THRESHOLDS_PX",
    "RATIO_THRESHOLD",
    "MIN_MATCHES",
    "EstimatorResult",
    "estimate",
    "sweep_thresholds",
    "default_threshold_px",
    "px_to_normalized_threshold",
    "ratio_filter",
]

METHODS: tuple[str, ...] = (
    "opencv-ransac",
    "opencv-lo-ransac",
    "opencv-gc-ransac",
    "opencv-magsac",
    "poselib",
)

# OpenCV flag names per method, resolved with getattr(cv2, ...) at call time.
_OPENCV_FLAGS: dict[str, str] = {
    "opencv-ransac": "RANSAC",
    "opencv-lo-ransac": "USAC_DEFAULT",
    "opencv-gc-ransac": "USAC_ACCURATE",
    "opencv-magsac": "USAC_MAGSAC",
}

# Default thresholds in pixels, tuned by mean mAP@5 over the six development sets (instantngp_fox,
# lund_door, middlebury_dino, astrovision_vesta, strecha_castlep30, strecha_herzjesusp25), sweep
# 0.5 / 1 / 2 px; source: ../shared/data/baselines_dev.md, "Tuned thresholds" line
# (tools/baselines.py --tune, 2026-12-13, OpenCV 4.14.0, PoseLib 2.0.5).
# For ratio-test filtered input (ratio < 0.8, the default input of the classical methods):
DEFAULT_THRESHOLDS_PX: dict[str, float] = {
    "opencv-ransac": 0.5,
    "opencv-lo-ransac": 0.5,
    "opencv-gc-ransac": 0.5,
    "opencv-magsac": 0.5,  # MAGSAC++: maximum noise scale sigma_max, not an inlier threshold
    "poselib": 0.5,
}
# For unfiltered input (all SIFT-2000 nearest-neighbour matches), same source:
DEFAULT_THRESHOLDS_PX_UNFILTERED: dict[str, float] = {
    "opencv-ransac": 0.5,
    "opencv-lo-ransac": 1.0,
    "opencv-gc-ransac": 1.0,
    "opencv-magsac": 0.5,
    "poselib": 0.5,
}
# Thresholds (px) for the benchmark's --sweep.
SWEEP_THRESHOLDS_PX: tuple[float, ...] = (0.25, 0.5, 1.0, 2.0, 4.0)
# Lowe ratio-test threshold used to filter the classical methods' input (ratio < 0.8).
RATIO_THRESHOLD: float = 0.8
# Minimal number of matches (five-point solver).
MIN_MATCHES: int = 5

# Options accepted by estimate(**opts), per backend, with their defaults.
_OPENCV_OPTS: dict[str, Any] = {
    "prob": 0.999,  # RANSAC confidence
    "max_iters": 1000,  # maximum RANSAC iterations (baselines_dev protocol)
    "num_threads": 1,  # OpenCV threads during the call; None leaves OpenCV's setting alone
}
_POSELIB_OPTS: dict[str, Any] = {
    "max_iters": None,  # RansacOptions.max_iterations; None keeps PoseLib's default (100000)
    "ransac_opt": None,  # extra RansacOptions entries (dict), applied last
    "bundle_opt": None,  # BundleOptions entries (dict)
    "image_size0": None,  # (width, height) for the camera dict; None: from the principal point
    "image_size1": None,
}

_POSELIB_INSTALL_HINT = (
    'the "poselib" baseline needs PoseLib 2.x: pip install "poselib>=2.0.5,<3" (or pip install "nacnet[baselines]")'
)


class EstimatorResult(TypedDict):
    """Result of :func:`estimate` (a plain dict with these keys).

    - ``E`` (3, 3) float64 or None: ``[t]x R``, unit Frobenius norm, ``x1^T E x0 = 0`` for
      normalized points; None when ``success`` is False.
    - ``R`` (3, 3) float64 or None, ``t`` (3,) float64 or None: ``T_0to1``, X1 = R X0 + t,
      ``|t| = 1``; None when ``success`` is False.
    - ``inliers`` (N,) bool: the estimator's inlier mask (all False on failure).
    - ``num_inliers`` int: ``inliers.sum()``.
    - ``success`` bool; ``reason`` str: ``""`` on success, else why it failed.
    - ``time_s`` float: wall time of the estimation call(s) only (robust estimation + pose
      recovery; not input validation or conversion), 0.0 when nothing was run.
    - ``method`` str, ``threshold_px`` float (used), ``threshold_norm`` float (px / mean focal).
    - ``info`` dict: method-specific statistics (OpenCV: ``num_candidates``,
      ``num_ransac_inliers``, ``num_cheirality``; PoseLib: its info dict without ``inliers``).
    """

    E: np.ndarray | None
    R: np.ndarray | None
    t: np.ndarray | None
    inliers: np.ndarray
    num_inliers: int
    success: bool
    reason: str
    time_s: float
    method: str
    threshold_px: float
    threshold_norm: float
    info: dict[str, Any]


# ----------------------------------------------------------------------------------------------
# Helpers


def _as_float_array(a: Any, name: str) -> np.ndarray:
    """Numpy float64 copy of an array-like (numpy, list, torch tensor)."""
    if hasattr(a, "detach") and hasattr(a, "cpu"):  # torch tensor, without importing torch
        a = a.detach().cpu().numpy()
    try:
        arr = np.asarray(a)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: expected a numeric array, got {type(a).__name__}") from exc
    if arr.dtype == object or not (np.issubdtype(arr.dtype, np.number) or arr.dtype == bool):
        raise ValueError(f"{name}: expected a numeric array, got dtype {arr.dtype}")
    return arr.astype(np.float64, copy=True)


def _check_intrinsics(K: Any, name: str) -> np.ndarray:
    K = _as_float_array(K, name)
    if K.shape != (3, 3):
        raise ValueError(f"{name}: expected a (3, 3) intrinsic matrix, got shape {K.shape}")
    if not np.isfinite(K).all():
        raise ValueError(f"{name}: intrinsics contain NaN or inf")
    if not np.allclose(K[2], [0.0, 0.0, 1.0]) or abs(K[1, 0]) > 1e-12:
        raise ValueError(
            f"{name}: expected an upper-triangular pinhole matrix with last row [0, 0, 1], got {K.tolist()}"
        )
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError(f"{name}: focal lengths must be positive, got fx={K[0, 0]}, fy={K[1, 1]}")
    return K


def _check_keypoints(kpts0: Any, kpts1: Any) -> tuple[np.ndarray, np.ndarray]:
    k0 = _as_float_array(kpts0, "kpts0")
    k1 = _as_float_array(kpts1, "kpts1")
    for name, k in (("kpts0", k0), ("kpts1", k1)):
        if k.ndim != 2 or k.shape[1] != 2:
            raise ValueError(f"{name}: expected pixel keypoints of shape (N, 2), got {k.shape}")
    if k0.shape[0] != k1.shape[0]:
        raise ValueError(f"kpts0 and kpts1 must hold the same number of matches, got {k0.shape[0]} and {k1.shape[0]}")
    if not (np.isfinite(k0).all() and np.isfinite(k1).all()):
        raise ValueError("kpts0/kpts1 contain NaN or inf; remove those matches first")
    return k0, k1


def _check_threshold(threshold_px: Any) -> float:
    try:
        th = float(threshold_px)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"threshold_px: expected a positive number of pixels, got {threshold_px!r}") from exc
    if not np.isfinite(th) or th <= 0:
        raise ValueError(f"threshold_px: expected a positive finite number of pixels, got {threshold_px!r}")
    return th


def _check_method(method: Any) -> str:
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; expected one of {', '.join(METHODS)}")
    return method


def _normalize(kpts: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(N, 2) pixels -> (N, 2) normalized coordinates K^-1 [u, v, 1] (float64)."""
    h = np.concatenate([kpts, np.ones((len(kpts), 1))], axis=1)
    x = np.linalg.solve(K, h.T).T
    return x[:, :2] / x[:, 2:]


def _mean_focal(K0: np.ndarray, K1: np.ndarray) -> float:
    return float(np.mean([K0[0, 0], K0[1, 1], K1[0, 0], K1[1, 1]]))


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _essential(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    E = _skew(t) @ R
    return E / np.linalg.norm(E)


def _is_degenerate(x0: np.ndarray, x1: np.ndarray) -> bool:
    """True when the epipolar constraint rows ``x1^T E x0 = 0`` have rank < 5 (no isolated E)."""
    h0 = np.concatenate([x0, np.ones((len(x0), 1))], axis=1)
    h1 = np.concatenate([x1, np.ones((len(x1), 1))], axis=1)
    A = (h1[:, :, None] * h0[:, None, :]).reshape(len(x0), 9)
    s = np.linalg.svd(A, compute_uv=False)  # accurate to ~1e-16 s[0]; exact degeneracy gives that
    return bool(s[4] <= 1e-9 * s[0])


def _sampson_inliers(E: np.ndarray, x0: np.ndarray, x1: np.ndarray, threshold: float) -> np.ndarray:
    """(N,) bool: Sampson distance of ``x1^T E x0 = 0`` (normalized units) <= threshold."""
    h0 = np.concatenate([x0, np.ones((len(x0), 1))], axis=1)
    h1 = np.concatenate([x1, np.ones((len(x1), 1))], axis=1)
    Ex0, Etx1 = h0 @ E.T, h1 @ E
    num = np.einsum("ij,ij->i", h1, Ex0) ** 2
    den = Ex0[:, 0] ** 2 + Ex0[:, 1] ** 2 + Etx1[:, 0] ** 2 + Etx1[:, 1] ** 2
    with np.errstate(divide="ignore", invalid="ignore"):
        return num <= threshold**2 * den


def _unit_pose(R: Any, t: Any) -> tuple[np.ndarray, np.ndarray] | None:
    """Float64 (R, unit t) if finite and |t| > 0, else None."""
    R = np.asarray(R, dtype=np.float64).reshape(3, 3)
    t = np.asarray(t, dtype=np.float64).reshape(3)
    n = np.linalg.norm(t)
    if not (np.isfinite(R).all() and np.isfinite(t).all()) or n < 1e-12:
        return None
    return R, t / n


def _result(
    method: str,
    n: int,
    threshold_px: float,
    threshold_norm: float,
    *,
    R: np.ndarray | None = None,
    t: np.ndarray | None = None,
    inliers: np.ndarray | None = None,
    reason: str = "",
    time_s: float = 0.0,
    info: dict[str, Any] | None = None,
) -> EstimatorResult:
    success = R is not None and not reason
    if inliers is None or not success:  # no model, no inliers (the raw count stays in info)
        inliers = np.zeros(n, dtype=bool)
    return EstimatorResult(
        E=_essential(R, t) if success else None,
        R=R if success else None,
        t=t if success else None,
        inliers=inliers,
        num_inliers=int(inliers.sum()),
        success=bool(success),
        reason=reason if not success else "",
        time_s=float(time_s),
        method=method,
        threshold_px=float(threshold_px),
        threshold_norm=float(threshold_norm),
        info=info or {},
    )


def _resolve_opts(method: str, opts: Mapping[str, Any]) -> dict[str, Any]:
    defaults = _POSELIB_OPTS if method == "poselib" else _OPENCV_OPTS
    unknown = sorted(set(opts) - set(defaults))
    if unknown:
        raise ValueError(f"unknown option(s) {unknown} for method {method!r}; accepted: {sorted(defaults)}")
    resolved = {**defaults, **opts}

    def positive_int(key: str, allow_none: bool) -> None:
        v = resolved[key]
        if v is None and allow_none:
            return
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
            raise ValueError(f"{key}: expected a positive integer{' or None' if allow_none else ''}, got {v!r}")

    if method == "poselib":
        positive_int("max_iters", allow_none=True)
        for key in ("ransac_opt", "bundle_opt"):
            if resolved[key] is not None and not isinstance(resolved[key], Mapping):
                raise ValueError(f"{key}: expected a dict of PoseLib options, got {type(resolved[key]).__name__}")
    else:
        positive_int("max_iters", allow_none=False)
        positive_int("num_threads", allow_none=True)
        try:
            prob = float(resolved["prob"])
        except (TypeError, ValueError):
            prob = float("nan")
        if not 0.0 < prob < 1.0:
            raise ValueError(f"prob: expected a probability in (0, 1), got {resolved['prob']!r}")
    return resolved


# ----------------------------------------------------------------------------------------------
# Public helpers


def px_to_normalized_threshold(threshold_px: float, K0: Any, K1: Any) -> float:
    """Convert a pixel threshold to normalized units: ``threshold_px / mean(fx0, fy0, fx1, fy1)``.

    Args:
        threshold_px: threshold in pixels (> 0).
        K0, K1: (3, 3) intrinsics in pixels.
    """
    th = _check_threshold(threshold_px)
    return th / _mean_focal(_check_intrinsics(K0, "K0"), _check_intrinsics(K1, "K1"))


def default_threshold_px(method: str, ratio_filtered: bool = True) -> float:
    """Tuned default threshold (px) of ``method`` for ratio-filtered (default) or unfiltered input."""
    _check_method(method)
    table = DEFAULT_THRESHOLDS_PX if ratio_filtered else DEFAULT_THRESHOLDS_PX_UNFILTERED
    return table[method]


def ratio_filter(ratios: Any, threshold: float = RATIO_THRESHOLD) -> np.ndarray:
    """Lowe ratio-test mask: ``ratios < threshold`` (strict), as the classical methods' input.

    Args:
        ratios: (N,) ratio of the best to the second-best descriptor distance per match
            (numpy or torch). NaN ratios fail the test.
        threshold: in (0, 1].

    Returns:
        (N,) bool numpy mask, True = keep the match.
    """
    r = _as_float_array(ratios, "ratios")
    if r.ndim != 1:
        raise ValueError(f"ratios: expected shape (N,), got {r.shape}")
    th = float(threshold)
    if not (0.0 < th <= 1.0):
        raise ValueError(f"threshold: expected a ratio in (0, 1], got {threshold!r}")
    with np.errstate(invalid="ignore"):
        return r < th


# ----------------------------------------------------------------------------------------------
# Backends


def _estimate_opencv(
    method: str,
    x0: np.ndarray,
    x1: np.ndarray,
    threshold_px: float,
    threshold_norm: float,
    seed: int,
    opts: dict[str, Any],
) -> EstimatorResult:
    n = len(x0)
    flag = getattr(cv2, _OPENCV_FLAGS[method])
    prob, max_iters, num_threads = float(opts["prob"]), opts["max_iters"], opts["num_threads"]
    eye = np.eye(3)
    p0 = np.ascontiguousarray(x0)
    p1 = np.ascontiguousarray(x1)
    fail = dict(method=method, n=n, threshold_px=threshold_px, threshold_norm=threshold_norm)
    prev_threads = cv2.getNumThreads()
    if num_threads is not None:
        cv2.setNumThreads(int(num_threads))
    try:
        cv2.setRNGSeed(seed)
        start = time.perf_counter()
        E_all, mask = cv2.findEssentialMat(
            p0, p1, eye, method=flag, prob=prob, threshold=threshold_norm, maxIters=int(max_iters)
        )
        if E_all is None or E_all.ndim != 2 or E_all.shape[0] < 3 or E_all.shape[1] != 3:
            return _result(**fail, reason="no essential matrix found", time_s=time.perf_counter() - start)
        inliers = np.zeros(n, dtype=bool) if mask is None else mask.reshape(-1).astype(bool)
        if not inliers.any():
            return _result(**fail, reason="no inliers", time_s=time.perf_counter() - start)
        candidates = [E_all[i : i + 3] for i in range(0, E_all.shape[0] - 2, 3)]
        best = None  # (num_cheirality, R, t, inlier mask)
        for E in candidates:
            if not np.isfinite(E).all():
                continue
            # One candidate: OpenCV's own mask. Several (they all fit the minimal sample): each
            # candidate's own threshold inliers, so that the cheirality count compares fits.
            cand_inliers = inliers if len(candidates) == 1 else inliers & _sampson_inliers(E, x0, x1, threshold_norm)
            mask_in = cand_inliers.astype(np.uint8).reshape(-1, 1)
            count, R, t, _ = cv2.recoverPose(E, p0, p1, eye, mask=mask_in)
            if best is None or count > best[0]:
                best = (int(count), R, t, cand_inliers)
        if best is not None:
            inliers = best[3]
        time_s = time.perf_counter() - start
    except cv2.error as exc:
        msg = str(exc).strip().splitlines()
        return _result(**fail, reason=f"OpenCV error: {msg[-1] if msg else exc}")
    finally:
        if num_threads is not None:
            cv2.setNumThreads(prev_threads)

    info = {
        "num_candidates": len(candidates),
        "num_ransac_inliers": int(inliers.sum()),
        "num_cheirality": 0 if best is None else best[0],
    }
    if best is None:
        return _result(**fail, inliers=inliers, reason="non-finite essential matrix", time_s=time_s, info=info)
    if best[0] < MIN_MATCHES:
        return _result(
            **fail,
            inliers=inliers,
            time_s=time_s,
            info=info,
            reason=f"only {best[0]} inlier(s) pass the cheirality check (need {MIN_MATCHES})",
        )
    pose = _unit_pose(best[1], best[2])
    if pose is None:
        return _result(**fail, inliers=inliers, reason="non-finite pose", time_s=time_s, info=info)
    return _result(**fail, R=pose[0], t=pose[1], inliers=inliers, time_s=time_s, info=info)


def _import_poselib() -> Any:
    try:
        import poselib  # lazy: PoseLib is optional (nacnet[baselines])
    except ImportError as exc:
        raise ImportError(_POSELIB_INSTALL_HINT) from exc
    version = getattr(poselib, "__version__", "")
    if version and not version.startswith("2."):
        raise ImportError(f"found PoseLib {version}; {_POSELIB_INSTALL_HINT}")
    return poselib


def _camera_dict(K: np.ndarray, size: Sequence[float] | None, name: str) -> dict[str, Any]:
    if abs(K[0, 1]) > 1e-12:
        raise ValueError(f"PoseLib's PINHOLE model has no skew, got K[0, 1] = {K[0, 1]}")
    if size is None:  # only informational for PINHOLE relative pose (checked: no effect)
        width, height = int(round(2 * K[0, 2] + 1)), int(round(2 * K[1, 2] + 1))
    else:
        try:
            width, height = (int(v) for v in size)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{name}: expected (width, height) in pixels, got {size!r}") from exc
    return {"model": "PINHOLE", "width": width, "height": height, "params": [K[0, 0], K[1, 1], K[0, 2], K[1, 2]]}


def _prepare_poselib(
    K0: np.ndarray, K1: np.ndarray, threshold_px: float, seed: int, opts: dict[str, Any]
) -> tuple[Any, dict[str, Any], dict[str, Any], dict[str, Any], dict[str, Any]]:
    """Import PoseLib and build (module, camera0, camera1, ransac_opt, bundle_opt); validates."""
    poselib = _import_poselib()
    cam0 = _camera_dict(K0, opts["image_size0"], "image_size0")
    cam1 = _camera_dict(K1, opts["image_size1"], "image_size1")
    ransac_opt: dict[str, Any] = {"max_epipolar_error": threshold_px, "seed": seed}
    if opts["max_iters"] is not None:
        m = int(opts["max_iters"])
        ransac_opt["max_iterations"] = m
        ransac_opt["min_iterations"] = min(m, int(poselib.RansacOptions()["min_iterations"]))
    extra_ransac = dict(opts["ransac_opt"] or {})
    bundle_opt = dict(opts["bundle_opt"] or {})
    for key, given, known in (
        ("ransac_opt", extra_ransac, set(poselib.RansacOptions())),
        ("bundle_opt", bundle_opt, set(poselib.BundleOptions())),
    ):
        bad = sorted(set(given) - known)
        if bad:
            raise ValueError(f"{key}: unknown PoseLib option(s) {bad}; accepted: {sorted(known)}")
    ransac_opt.update(extra_ransac)
    return poselib, cam0, cam1, ransac_opt, bundle_opt


def _estimate_poselib(
    k0: np.ndarray,
    k1: np.ndarray,
    prepared: tuple[Any, dict[str, Any], dict[str, Any], dict[str, Any], dict[str, Any]],
    threshold_px: float,
    threshold_norm: float,
) -> EstimatorResult:
    poselib, cam0, cam1, ransac_opt, bundle_opt = prepared
    n = len(k0)
    fail = dict(method="poselib", n=n, threshold_px=threshold_px, threshold_norm=threshold_norm)
    start = time.perf_counter()
    try:
        pose, info = poselib.estimate_relative_pose(k0, k1, cam0, cam1, ransac_opt, bundle_opt)
    except (RuntimeError, ValueError) as exc:
        return _result(**fail, reason=f"PoseLib error: {exc}", time_s=time.perf_counter() - start)
    time_s = time.perf_counter() - start
    inliers = np.asarray(info.get("inliers", np.zeros(n, dtype=bool)), dtype=bool).reshape(-1)
    if inliers.shape != (n,):
        inliers = np.zeros(n, dtype=bool)
    info = {k: v for k, v in info.items() if k != "inliers"}
    if inliers.sum() < MIN_MATCHES:
        return _result(
            **fail,
            inliers=inliers,
            time_s=time_s,
            info=info,
            reason=f"no model with at least {MIN_MATCHES} inliers found",
        )
    unit = _unit_pose(pose.R, pose.t)
    if unit is None:
        return _result(**fail, inliers=inliers, reason="non-finite or zero-translation pose", time_s=time_s, info=info)
    return _result(**fail, R=unit[0], t=unit[1], inliers=inliers, time_s=time_s, info=info)


# ----------------------------------------------------------------------------------------------
# Public API


def estimate(
    method: str,
    kpts0: Any,
    kpts1: Any,
    K0: Any,
    K1: Any,
    threshold_px: float | None = None,
    seed: int = 0,
    **opts: Any,
) -> EstimatorResult:
    """Estimate the relative pose of a calibrated pair with a classical robust estimator.

    Args:
        method: one of :data:`METHODS`.
        kpts0, kpts1: (N, 2) pixel keypoints of the N matches (view 0, view 1), OpenCV
            convention; numpy, list or torch (CPU or not). Filter them first if wanted
            (:func:`ratio_filter`); this function uses all N.
        K0, K1: (3, 3) intrinsics in pixels.
        threshold_px: inlier threshold in pixels (MAGSAC++: maximum noise scale); None uses
            :data:`DEFAULT_THRESHOLDS_PX` (tuned for ratio-filtered input). OpenCV methods use
            ``threshold_px / mean(fx0, fy0, fx1, fy1)`` on normalized coordinates; PoseLib takes
            pixels directly (``max_epipolar_error``).
        seed: random seed (non-negative int); see the module docstring on determinism.
        **opts: OpenCV methods: ``prob`` (0.999), ``max_iters`` (1000), ``num_threads`` (1;
            None leaves OpenCV's thread count alone). ``poselib``: ``max_iters`` (None: PoseLib's
            default 100000), ``ransac_opt`` / ``bundle_opt`` (dicts of PoseLib 2.x options),
            ``image_size0`` / ``image_size1`` ((width, height)). Unknown keys raise ValueError.

    Returns:
        :class:`EstimatorResult` dict: ``E, R, t`` (X1 = R X0 + t, |t| = 1; None on failure),
        ``inliers (N,) bool``, ``num_inliers``, ``success``, ``reason``, ``time_s``, ``method``,
        ``threshold_px``, ``threshold_norm``, ``info``.

    Raises:
        ValueError: wrong shapes/types, non-finite keypoints or intrinsics, unknown method or
            option, non-positive threshold.
        ImportError: ``method="poselib"`` without PoseLib 2.x installed.
    """
    _check_method(method)
    k0, k1 = _check_keypoints(kpts0, kpts1)
    K0 = _check_intrinsics(K0, "K0")
    K1 = _check_intrinsics(K1, "K1")
    th_px = DEFAULT_THRESHOLDS_PX[method] if threshold_px is None else _check_threshold(threshold_px)
    th_norm = th_px / _mean_focal(K0, K1)
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= seed < 2**31:
        raise ValueError(f"seed: expected an integer in [0, 2**31), got {seed!r}")
    seed = int(seed)
    resolved = _resolve_opts(method, opts)
    # PoseLib: import and option checks first, so that they are errors even for degenerate input
    prepared = _prepare_poselib(K0, K1, th_px, seed, resolved) if method == "poselib" else None

    n = len(k0)
    if n < MIN_MATCHES:
        return _result(method, n, th_px, th_norm, reason=f"need at least {MIN_MATCHES} matches, got {n}")
    x0 = _normalize(k0, K0)
    x1 = _normalize(k1, K1)
    if _is_degenerate(x0, x1):
        return _result(
            method,
            n,
            th_px,
            th_norm,
            reason="degenerate configuration: the epipolar constraints of the matches have rank < 5",
        )
    if method == "poselib":
        return _estimate_poselib(k0, k1, prepared, th_px, th_norm)
    return _estimate_opencv(method, x0, x1, th_px, th_norm, seed, resolved)


def sweep_thresholds(
    method: str,
    kpts0: Any,
    kpts1: Any,
    K0: Any,
    K1: Any,
    thresholds_px: Sequence[float] = SWEEP_THRESHOLDS_PX,
    seed: int = 0,
    **opts: Any,
) -> dict[float, EstimatorResult]:
    """Run :func:`estimate` once per threshold (px); returns ``{threshold_px: result}``.

    Same arguments as :func:`estimate`, with ``thresholds_px`` (default
    :data:`SWEEP_THRESHOLDS_PX` = 0.25, 0.5, 1, 2, 4 px) in place of ``threshold_px``.
    """
    if isinstance(thresholds_px, (str, bytes)) or not isinstance(thresholds_px, Sequence) or not thresholds_px:
        raise ValueError(f"thresholds_px: expected a non-empty sequence of pixel thresholds, got {thresholds_px!r}")
    return {
        float(th): estimate(method, kpts0, kpts1, K0, K1, threshold_px=th, seed=seed, **opts) for th in thresholds_px
    }
