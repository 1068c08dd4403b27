"""The inference layer: the estimation core below :mod:`nacnet.api` and :mod:`nacnet.eval`.

- :mod:`~nacnet.inference.options`: :class:`InferenceOptions`, every runtime setting of a call,
  resolved once (``"auto"``, ``NACNET_THREADS``);
- :mod:`~nacnet.inference.validation`: input checks (keypoints, intrinsics, side information);
- :mod:`~nacnet.inference.models`: which model runs, where, in which precision;
- :mod:`~nacnet.inference.forward`: subsampling, the chunked forward pass, the side batch;
- :mod:`~nacnet.inference.protocol`: the lineage's pose from a prediction (paper Sec. 4.1);
- :mod:`~nacnet.inference.checks`: the degeneracy checks and their reasons, as a table;
- :mod:`~nacnet.inference.core`: :func:`estimate_normalized` (options object) and
  :func:`estimate_from_normalized` (keyword arguments);
- :mod:`~nacnet.inference.pixels`, :mod:`~nacnet.inference.batch`: pixel input, one pair or many;
- :mod:`~nacnet.inference.threads`: the thread policy of the calls.

Users call :mod:`nacnet.api`; the benchmark, the commands and the hybrid mode use this layer.
"""

from __future__ import annotations

from nacnet.inference.batch import PackedBatch, estimate_packed, pack_batch, stack_intrinsics
from nacnet.inference.checks import (
    CHECKS,
    DEGENERATE_ABS,
    DEGENERATE_RATIO,
    FEW_INLIERS,
    INCONSISTENT_MIN,
    MIN_SPREAD,
    RANK_RTOL,
    WEAK_CHEIRALITY,
    Check,
    PairStats,
    failure_reason,
    few_inliers_warning,
)
from nacnet.inference.core import estimate_from_normalized, estimate_normalized
from nacnet.inference.models import default_device, get_default_model, load_model, model_device, resolve_model
from nacnet.inference.options import (
    CPU_CHUNK_MATCHES,
    MAX_MATCHES,
    MIN_MATCHES,
    InferenceOptions,
    check_options,
    check_refine,
    parse_device,
)
from nacnet.inference.pixels import RESULT_KEYS, estimate_pair, single_pair_inputs
from nacnet.inference.protocol import MIN_INLIERS, OUTLIER_PROB_THRESHOLD, pose_from_prediction
from nacnet.inference.threads import bounded_threads, inference_threads
from nacnet.inference.validation import (
    MAX_INTRINSIC,
    MAX_NORMALIZED,
    RATIO_TOL,
    check_intrinsics,
    check_keypoints,
    check_side_info,
)

__all__ = [
    "CHECKS",
    "CPU_CHUNK_MATCHES",
    "DEGENERATE_ABS",
    "DEGENERATE_RATIO",
    "FEW_INLIERS",
    "INCONSISTENT_MIN",
    "MAX_INTRINSIC",
    "MAX_MATCHES",
    "MAX_NORMALIZED",
    "MIN_INLIERS",
    "MIN_MATCHES",
    "MIN_SPREAD",
    "OUTLIER_PROB_THRESHOLD",
    "RANK_RTOL",
    "RATIO_TOL",
    "RESULT_KEYS",
    "WEAK_CHEIRALITY",
    "Check",
    "InferenceOptions",
    "PackedBatch",
    "PairStats",
    "bounded_threads",
    "check_intrinsics",
    "check_keypoints",
    "check_options",
    "check_refine",
    "check_side_info",
    "default_device",
    "estimate_from_normalized",
    "estimate_normalized",
    "estimate_packed",
    "estimate_pair",
    "failure_reason",
    "few_inliers_warning",
    "get_default_model",
    "inference_threads",
    "load_model",
    "model_device",
    "pack_batch",
    "parse_device",
    "pose_from_prediction",
    "resolve_model",
    "single_pair_inputs",
    "stack_intrinsics",
]
