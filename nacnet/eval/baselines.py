"""The classical baselines of the benchmark: :mod:`nacnet.geometry.classical`, re-exported.

The estimators (OpenCV RANSAC / LO-RANSAC / GC-RANSAC / MAGSAC++ and PoseLib LO-RANSAC of the
essential matrix, one ``estimate(method, kpts0, kpts1, K0, K1, ...)`` interface) live in
:mod:`nacnet.geometry.classical`, below the data layer that also uses them
(:mod:`nacnet.data.pose_check`); their contract, thresholds and failure reasons are documented
there. This module keeps the benchmark's import path: every name below is the same object.
"""

from __future__ import annotations

from nacnet.geometry.classical import (
    DEFAULT_THRESHOLDS_PX,
    DEFAULT_THRESHOLDS_PX_UNFILTERED,
    METHODS,
    MIN_MATCHES,
    RATIO_THRESHOLD,
    SWEEP_THRESHOLDS_PX,
    EstimatorResult,
    _camera_dict,  # noqa: F401 (used by nacnet.hybrid)
    _import_poselib,  # noqa: F401 (used by nacnet.api, nacnet.hybrid, nacnet.eval.benchmark)
    default_threshold_px,
    estimate,
    px_to_normalized_threshold,
    ratio_filter,
    sweep_thresholds,
)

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
