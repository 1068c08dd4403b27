"""Batched, differentiable two-view geometry (torch; float32/float64; CPU and CUDA).

Shapes: points ``(B, N, 2)``, matches ``x (B, N, 4) = (p, q, p~, q~)`` in normalized camera
coordinates (view 0 first), matrices ``(B, 3, 3)``; unbatched inputs (no leading B) work too.
Pose convention ``T_0to1``: X1 = R X0 + t, E = [t]x R, ``x1^T E x0 = 0``.
"""

from nacnet.geometry.camera import to_normalized, to_pixels
from nacnet.geometry.epipolar import (
    epipolar_residual,
    essential_from_pose,
    sampson_distance,
    skew,
    symmetric_epipolar_distance,
)
from nacnet.geometry.pose import (
    decompose_essential,
    pose_errors,
    pose_from_essential,
    rotation_angle,
    triangulate_dlt_depths,
)
from nacnet.geometry.solver import dlt_rows, weighted_eight_point
from nacnet.geometry.triangulation import inlier_labels, optimal_triangulation, triangulate_depths, virtual_points

__all__ = [
    "to_normalized",
    "to_pixels",
    "skew",
    "essential_from_pose",
    "epipolar_residual",
    "symmetric_epipolar_distance",
    "sampson_distance",
    "dlt_rows",
    "weighted_eight_point",
    "optimal_triangulation",
    "triangulate_depths",
    "triangulate_dlt_depths",
    "inlier_labels",
    "virtual_points",
    "decompose_essential",
    "pose_from_essential",
    "pose_errors",
    "rotation_angle",
]
