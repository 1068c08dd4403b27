"""COLMAP reconstructions as a source of training pairs (through pycolmap 4.x).

What is taken from a reconstruction (``pycolmap.Reconstruction(model_dir)``, binary or text):

- **images** with a pose (``image.cam_from_world()``, world -> camera), their file names and
  cameras; images without a pose are ignored;
- **co-visibility** of two images: the number of 3D points (``points3D`` tracks) observed in
  both;
- **relative pose** ``T_0to1 = cam1_from_world * cam0_from_world^-1`` (X1 = R X0 + t);
- **normalization** of pixel keypoints with the camera model, ``camera.cam_from_img``, which
  removes lens distortion, so every COLMAP camera model works.

Pixel conventions: nacnet keypoints follow OpenCV (integer coordinates at pixel centres);
COLMAP puts the centre of the top-left pixel at (0.5, 0.5). Keypoints are shifted by +0.5 before
``cam_from_img`` and the principal point by -0.5 in :func:`pinhole_K`.
"""

from __future__ import annotations

import os
from collections import Counter
from dataclasses import dataclass
from itertools import combinations
from pathlib import Path
from typing import Any

import numpy as np

COLMAP_PIXEL_OFFSET = 0.5  # COLMAP pixel coordinate = OpenCV pixel coordinate + 0.5


def import_pycolmap() -> Any:
    """Import pycolmap, with an install hint when it is missing."""
    try:
        import pycolmap  # lazy: pycolmap is optional (nacnet[colmap])
    except ImportError as exc:
        raise ImportError(
            "reading COLMAP reconstructions needs pycolmap: pip install 'nacnet[colmap]' (or pip install pycolmap)"
        ) from exc
    return pycolmap


@dataclass(frozen=True, eq=False)
class ColmapView:
    """One posed image of a reconstruction.

    ``image_id``, ``name`` (path relative to the image folder), ``camera`` (``pycolmap.Camera``),
    ``R (3, 3)``, ``t (3,)``: its ``cam_from_world`` (X_cam = R X_world + t), float64.
    """

    image_id: int
    name: str
    camera: Any
    R: np.ndarray
    t: np.ndarray


def load_reconstruction(model_dir: str | os.PathLike) -> Any:
    """Read a COLMAP model folder (``cameras``, ``images``, ``points3D`` as .bin or .txt) with a
    clear error when it is missing or unreadable."""
    pycolmap = import_pycolmap()
    model_dir = Path(model_dir)
    if not model_dir.is_dir():
        raise FileNotFoundError(f"COLMAP model folder not found: {model_dir}")
    have = {p.name for p in model_dir.iterdir()}
    for base in ("cameras", "images", "points3D"):
        if f"{base}.bin" not in have and f"{base}.txt" not in have:
            raise ValueError(
                f"{model_dir}: not a COLMAP model folder (no {base}.bin or {base}.txt; expected the "
                "output of COLMAP's mapper, e.g. sparse/0)"
            )
    try:
        return pycolmap.Reconstruction(str(model_dir))
    except Exception as exc:  # pycolmap raises RuntimeError / ValueError from C++
        raise ValueError(
            f"{model_dir}: pycolmap could not read the reconstruction ({type(exc).__name__}: {exc})"
        ) from None


def posed_views(rec: Any) -> dict[int, ColmapView]:
    """Every image of ``rec`` that has a pose, by image id."""
    views = {}
    for image_id, image in rec.images.items():
        # pycolmap >= 3.12: has_pose and the method cam_from_world(); older: registered / a property
        posed = getattr(image, "has_pose", None)
        if posed is None:
            posed = getattr(image, "registered", True)
        if not posed:
            continue
        T = image.cam_from_world
        T = T() if callable(T) else T
        views[int(image_id)] = ColmapView(
            image_id=int(image_id),
            name=str(image.name),
            camera=image.camera,
            R=np.asarray(T.rotation.matrix(), dtype=np.float64),
            t=np.asarray(T.translation, dtype=np.float64),
        )
    return views


def covisibility(rec: Any, image_ids: set[int] | None = None) -> Counter:
    """Number of 3D points seen by both images, for every image pair ``(i, j)``, ``i < j``
    (ids restricted to ``image_ids`` when given). Cost: sum over points of track length squared."""
    counts: Counter = Counter()
    for point in rec.points3D.values():
        ids = sorted({int(e.image_id) for e in point.track.elements})
        if image_ids is not None:
            ids = [i for i in ids if i in image_ids]
        counts.update(combinations(ids, 2))
    return counts


def select_pairs(covis: Counter, min_covisibility: int, max_pairs_per_image: int | None) -> list[tuple[int, int, int]]:
    """Pairs ``(i, j, covisibility)`` with at least ``min_covisibility`` shared points.

    Greedy by decreasing co-visibility (ties by ids): a pair is taken while both of its images
    are in fewer than ``max_pairs_per_image`` taken pairs (``None``: no limit). Returned in that
    order (deterministic).
    """
    if (
        isinstance(min_covisibility, bool)
        or not isinstance(min_covisibility, (int, np.integer))
        or min_covisibility < 1
    ):
        raise ValueError(f"min_covisibility: expected a positive integer (shared 3D points), got {min_covisibility!r}")
    if max_pairs_per_image is not None and (
        isinstance(max_pairs_per_image, bool)
        or not isinstance(max_pairs_per_image, (int, np.integer))
        or max_pairs_per_image < 1
    ):
        raise ValueError(f"max_pairs_per_image: expected a positive integer or None, got {max_pairs_per_image!r}")
    cands = sorted(
        ((c, i, j) for (i, j), c in covis.items() if c >= min_covisibility), key=lambda v: (-v[0], v[1], v[2])
    )
    used: Counter = Counter()
    out = []
    for c, i, j in cands:
        if max_pairs_per_image is not None and (used[i] >= max_pairs_per_image or used[j] >= max_pairs_per_image):
            continue
        used[i] += 1
        used[j] += 1
        out.append((i, j, c))
    return out


def relative_pose(view0: ColmapView, view1: ColmapView) -> tuple[np.ndarray, np.ndarray]:
    """``T_0to1`` of two posed views: ``R = R1 R0^T``, ``t = t1 - R t0`` (X1 = R X0 + t; t in
    the reconstruction's units, not normalized)."""
    R = view1.R @ view0.R.T
    return R, view1.t - R @ view0.t


def normalize_keypoints(camera: Any, kpts: np.ndarray) -> np.ndarray:
    """OpenCV-convention pixel keypoints ``(N, 2)`` -> normalized, undistorted coordinates
    ``(N, 2)`` float64 with the camera model (``camera.cam_from_img``). Points the model cannot
    unproject come back as NaN."""
    k = np.ascontiguousarray(np.asarray(kpts, dtype=np.float64).reshape(-1, 2) + COLMAP_PIXEL_OFFSET)
    if k.shape[0] == 0:
        return np.zeros((0, 2), np.float64)
    return np.asarray(camera.cam_from_img(k), dtype=np.float64).reshape(-1, 2)


def pinhole_K(camera: Any) -> np.ndarray:
    """``(3, 3)`` pinhole part of a COLMAP camera in OpenCV pixel convention: focal lengths and
    principal point minus 0.5 (distortion parameters are not represented)."""
    K = np.asarray(camera.calibration_matrix(), dtype=np.float64).copy()
    K[0, 2] -= COLMAP_PIXEL_OFFSET
    K[1, 2] -= COLMAP_PIXEL_OFFSET
    return K
