"""Augmentations of sample dicts that keep the ground-truth geometry exact (``rotate_cameras``: see
its entry, exact only with ``relabel=True``).

Every function takes a sample dict (see :mod:`nacnet.data.sample`, one pair, not a batch) and
returns a **new** dict (the input is not modified). Tensors keep their dtype (a float64 sample
stays float64); the transforms are computed in float64.

- :func:`subset_matches` / :func:`random_subset`: keep some of the matches. Per-match keys
  (:data:`PER_MATCH_KEYS`) are indexed; everything per pair is unchanged.
- :func:`swap_views`: view 1 becomes view 0. ``x = (p, q, p~, q~) -> (p~, q~, p, q)`` (same
  for ``x_clean`` and ``virtual``), ``R -> R^T``, ``t -> -R^T t``, ``E -> E^T``, and
  ``K0 <-> K1``, ``kpts0 <-> kpts1``, ``image_size0 <-> image_size1``. ``labels`` are unchanged
  (the OTM label criterion is symmetric in the two views). ``ratios`` and ``mutual`` are kept as
  they are: ``mutual`` is symmetric; ``ratios`` still holds the Lowe ratio of the original
  view-0 -> view-1 nearest-neighbour search. The synthetic source's ``points3d`` (camera-0
  coordinates) become camera-1 coordinates ``R X + t``.
- :func:`rotate_views`: rotate the normalized coordinates of view 0 by ``angle0`` and of view 1
  by ``angle1`` (degrees) about the optical axis, ``x_v' = Rz(angle_v) x_v`` with
  ``Rz(a) = [[cos a, -sin a, 0], [sin a, cos a, 0], [0, 0, 1]]`` acting on ``(x, y, 1)``. This is
  each camera rolled about its optical axis, so the pose becomes ``R' = Rz1 R Rz0^T``,
  ``t' = Rz1 t`` and ``E' = Rz1 E Rz0^T``; ``x`` and ``x_clean`` are rotated (the OTM is
  invariant under these rotations of the image planes, and the depths do not change, so the
  ``labels`` are unchanged and ``x_clean`` is exactly the OTM correction of the new ``x`` under
  the new ``E``); ``virtual`` is recomputed from the new ``E`` (the L_mod grid (paper Sec. 3.1, k = 400) corrected onto
  it). **Intrinsics and pixels:** ``K0``/``K1`` are kept, and ``kpts0``/``kpts1`` are replaced
  by the pixels of the rotated normalized points, ``kpts' = K Rz K^-1 kpts`` (the image rotated
  about its principal point; a rigid rotation in pixels when ``fx = fy``), so
  ``to_normalized(kpts', K) == x'`` still holds. Rotated keypoints may fall outside the original
  image rectangle; ``image_size0/1`` are kept. ``points3d`` rotate with camera 0.

- :func:`rotate_cameras`: turn camera 0 by the rotation ``R0`` and camera 1 by ``R1`` (any
  ``(3, 3)`` rotations, e.g. a tilt about an axis in the image plane, :func:`rotation_tilt`)
  about their centres: the same scene seen by cameras that look elsewhere. A turn about the
  centre is the homography ``x_v' ~ R_v x_v`` of the normalized coordinates (no depth needed),
  the pose becomes ``R' = R1 R R0^T``, ``t' = R1 t``. Unlike a roll, a tilt is not an isometry
  of the image plane and moves rays towards or behind the new image plane, so matches whose
  ray ends up near or behind the new image plane in either view (``z <= min_z`` after the
  turn) are dropped. A kept point's depths keep their signs (new depth = old depth x the turned
  ray's ``z``), so cheirality labels stay valid. By default (``relabel=False``, fast) the
  ``labels`` are kept and ``x_clean`` is mapped by the same homographies: it lies exactly on the
  new epipolar geometry, but the label threshold (3e-3, paper Sec. 4.6) now holds in the *original* cameras'
  normalized units (the turn scales small displacements by its local Jacobian, 1 +- ~20 % for
  tilts up to ~20 deg near the image centre), so a few borderline labels differ from the OTM
  labels of the turned matches (measured in ``tests/data/test_augment.py``). ``relabel=True``
  recomputes ``labels`` and ``x_clean`` as in the paper (OTM labels, Sec. 4.1) (:func:`nacnet.geometry.inlier_labels`, OTM in
  float64; ~0.2-0.4 s per 1000 matches on one core, too slow for every training sample).
  ``virtual``: with ``relabel=True`` the L_mod grid (paper Sec. 3.1, k = 400) corrected onto the new ``E``; by default the
  sample's virtual matches turned with the cameras (exact matches of the new ``E``, 400 of them,
  no longer on the grid; the grid's OTM costs ~80 ms per sample). Pixel keypoints become ``K R_v K^-1 kpts`` (``K`` kept; they may
  leave the image rectangle), ``points3d`` turn with camera 0.

:class:`Augment` composes them with random parameters drawn from a ``numpy.random.Generator``:
``Augment(...)(sample, rng) -> sample`` (subset, then swap, then roll, then tilt).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import torch

from nacnet.data.sample import INLIER_THRESHOLD
from nacnet.geometry import essential_from_pose, inlier_labels, virtual_points

# per-match keys indexed by subsets (first dimension = number of matches N). The last three
# are extras of the synthetic source (nacnet.data.synthetic).
PER_MATCH_KEYS: tuple[str, ...] = (
    "x",
    "x_clean",
    "labels",
    "ratios",
    "mutual",
    "kpts0",
    "kpts1",
    "gen_inlier",
    "gen_kind",
    "points3d",
)

RotationMode = Literal["independent", "shared", "one"]


def _check_sample(sample: Any, needs: Sequence[str], what: str) -> int:
    if not isinstance(sample, dict):
        raise ValueError(f"{what}: expected a sample dict, got {type(sample).__name__}")
    missing = [k for k in needs if k not in sample]
    if missing:
        raise ValueError(f"{what}: sample lacks key(s) {missing} (expected a dict from make_sample)")
    x = sample["x"]
    if not torch.is_tensor(x) or x.dim() != 2 or x.shape[-1] != 4:
        shape = tuple(x.shape) if torch.is_tensor(x) else type(x).__name__
        raise ValueError(f"{what}: sample['x'] must be an (N, 4) tensor (one pair, not a batch), got {shape}")
    n = int(x.shape[0])
    for k in PER_MATCH_KEYS:
        if k in sample and torch.is_tensor(sample[k]) and (sample[k].dim() == 0 or sample[k].shape[0] != n):
            raise ValueError(
                f"{what}: sample['{k}'] has shape {tuple(sample[k].shape)}, expected first "
                f"dimension N = {n} like sample['x']"
            )
    return n


def subset_matches(sample: dict[str, Any], indices: Any) -> dict[str, Any]:
    """Keep the matches ``indices`` (int array/tensor into ``0..N-1``, or a bool mask ``(N,)``).

    Returns a new sample whose per-match tensors (:data:`PER_MATCH_KEYS`) are indexed; per-pair
    values are shared with the input (they are not modified).
    """
    n = _check_sample(sample, ("x",), "subset_matches")
    idx = torch.as_tensor(np.asarray(indices) if not torch.is_tensor(indices) else indices)
    if idx.dtype == torch.bool:
        if idx.shape != (n,):
            raise ValueError(f"subset_matches: a bool mask must have shape ({n},), got {tuple(idx.shape)}")
        idx = torch.nonzero(idx, as_tuple=False).reshape(-1)
    elif idx.numel() == 0:
        idx = idx.reshape(0).long()
    elif idx.is_floating_point() or idx.is_complex() or idx.dim() != 1:
        raise ValueError(
            f"subset_matches: indices must be a 1-D integer array or a bool mask, got "
            f"{idx.dtype} of shape {tuple(idx.shape)}"
        )
    idx = idx.long()
    if idx.numel() and (int(idx.min()) < 0 or int(idx.max()) >= n):
        raise ValueError(
            f"subset_matches: indices must lie in [0, {n - 1}], got range [{int(idx.min())}, {int(idx.max())}]"
        )
    out = dict(sample)
    for k in PER_MATCH_KEYS:
        if k in out and torch.is_tensor(out[k]):
            out[k] = out[k][idx.to(out[k].device)]
    return out


def random_subset(
    sample: dict[str, Any], rng: np.random.Generator, min_matches: int, max_matches: int
) -> dict[str, Any]:
    """Keep ``k`` random matches, ``k`` uniform in ``[min_matches, max_matches]`` (capped at N).

    The kept matches stay in their original order. When ``k >= N`` the sample is returned as a
    shallow copy (nothing is dropped).
    """
    _check_range(min_matches, max_matches, "random_subset")
    n = _check_sample(sample, ("x",), "random_subset")
    k = int(rng.integers(min_matches, max_matches + 1))
    if k >= n:
        return dict(sample)
    idx = np.sort(rng.choice(n, size=k, replace=False))
    return subset_matches(sample, idx)


def _check_range(lo: Any, hi: Any, what: str) -> None:
    for v, name in ((lo, "min_matches"), (hi, "max_matches")):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
            raise ValueError(f"{what}: {name} must be a non-negative integer, got {v!r}")
    if lo > hi:
        raise ValueError(f"{what}: min_matches ({lo}) must not exceed max_matches ({hi})")


def swap_views(sample: dict[str, Any]) -> dict[str, Any]:
    """Exchange the two views (see module docstring): ``x -> (p~, q~, p, q)``, ``R -> R^T``,
    ``t -> -R^T t``, ``E -> E^T``, ``K0 <-> K1``, ``kpts0 <-> kpts1``; labels unchanged."""
    _check_sample(sample, ("x", "R", "t"), "swap_views")
    out = dict(sample)
    R = sample["R"].double()
    t = sample["t"].double().reshape(3)
    R_new = R.transpose(0, 1)
    out["R"] = R_new.to(sample["R"].dtype)
    out["t"] = (-(R_new @ t)).to(sample["t"].dtype).reshape(sample["t"].shape)
    if "E" in sample:
        out["E"] = sample["E"].transpose(0, 1).contiguous()
    for k in ("x", "x_clean", "virtual"):
        if k in sample and torch.is_tensor(sample[k]):
            v = sample[k]
            out[k] = torch.cat([v[..., 2:4], v[..., 0:2]], dim=-1)
    for a, b in (("K0", "K1"), ("kpts0", "kpts1"), ("image_size0", "image_size1")):
        if a in sample or b in sample:
            va, vb = sample.get(a), sample.get(b)
            out.pop(a, None)
            out.pop(b, None)
            if vb is not None:
                out[a] = vb
            if va is not None:
                out[b] = va
    if "points3d" in sample and torch.is_tensor(sample["points3d"]):
        X = sample["points3d"].double()
        out["points3d"] = (X @ R.transpose(0, 1) + t).to(sample["points3d"].dtype)
    return out


def rotation_z(angle_deg: float) -> np.ndarray:
    """``(3, 3)`` float64 rotation about the optical (z) axis by ``angle_deg`` degrees:
    ``[[c, -s, 0], [s, c, 0], [0, 0, 1]]``."""
    a = math.radians(float(angle_deg))
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _apply_homography(xy: torch.Tensor, H: torch.Tensor) -> torch.Tensor:
    """``(N, 2)`` points mapped by the ``(3, 3)`` homography ``H`` (float64): ``~ H (x, y, 1)``."""
    h = torch.cat([xy, torch.ones_like(xy[:, :1])], dim=-1) @ H.T
    return h[:, :2] / h[:, 2:]


def _turn_pairs(v: torch.Tensor, A0: torch.Tensor, A1: torch.Tensor) -> torch.Tensor:
    """``(N, 4)`` normalized matches with view 0 mapped by ``A0`` and view 1 by ``A1``."""
    v = v.double()
    return torch.cat([_apply_homography(v[:, :2], A0), _apply_homography(v[:, 2:], A1)], dim=-1)


def _map_keypoints(out: dict[str, Any], sample: dict[str, Any], A0: torch.Tensor, A1: torch.Tensor, what: str) -> None:
    """Pixel keypoints of ``out`` (already subset) mapped by ``K A_v K^-1`` (``K`` from ``sample``)."""
    for kk, KK, A in (("kpts0", "K0", A0), ("kpts1", "K1", A1)):
        if kk in out and torch.is_tensor(out[kk]):
            if KK not in sample:
                raise ValueError(f"{what}: sample has '{kk}' but no '{KK}'; cannot map pixel keypoints")
            K = sample[KK].double()
            out[kk] = _apply_homography(out[kk].double(), K @ A @ torch.linalg.inv(K)).to(sample[kk].dtype)


def rotate_views(sample: dict[str, Any], angle0: float, angle1: float) -> dict[str, Any]:
    """Roll camera 0 by ``angle0`` and camera 1 by ``angle1`` degrees about their optical axes
    (see module docstring): ``x_v' = Rz(angle_v) x_v``, ``R' = Rz1 R Rz0^T``, ``t' = Rz1 t``,
    ``E`` and ``virtual`` recomputed, labels unchanged, pixel keypoints ``K Rz K^-1 kpts``."""
    _check_sample(sample, ("x", "R", "t"), "rotate_views")
    for a, name in ((angle0, "angle0"), (angle1, "angle1")):
        if isinstance(a, bool) or not isinstance(a, (int, float, np.integer, np.floating)) or not math.isfinite(a):
            raise ValueError(f"rotate_views: {name} must be a finite number of degrees, got {a!r}")
    Rz0 = torch.from_numpy(rotation_z(angle0))
    Rz1 = torch.from_numpy(rotation_z(angle1))
    out = dict(sample)
    R = sample["R"].double()
    t = sample["t"].double().reshape(3)
    R_new = Rz1 @ R @ Rz0.T
    t_new = Rz1 @ t
    out["R"] = R_new.to(sample["R"].dtype)
    out["t"] = t_new.to(sample["t"].dtype).reshape(sample["t"].shape)
    E_new = essential_from_pose(R_new, t_new)
    if "E" in sample:
        out["E"] = E_new.to(sample["E"].dtype)
    A0, A1 = Rz0[:2, :2], Rz1[:2, :2]
    for k in ("x", "x_clean"):
        if k in sample and torch.is_tensor(sample[k]):
            v = sample[k].double()
            out[k] = torch.cat([v[:, :2] @ A0.T, v[:, 2:] @ A1.T], dim=-1).to(sample[k].dtype)
    if "virtual" in sample and torch.is_tensor(sample["virtual"]):
        out["virtual"] = virtual_points(E_new).to(sample["virtual"].dtype)
    _map_keypoints(out, sample, Rz0, Rz1, "rotate_views")  # pixel map of the roll: K Rz K^-1
    if "points3d" in sample and torch.is_tensor(sample["points3d"]):
        out["points3d"] = (sample["points3d"].double() @ Rz0.T).to(sample["points3d"].dtype)
    return out


def rotation_tilt(axis_angle_deg: float, angle_deg: float) -> np.ndarray:
    """``(3, 3)`` float64 rotation by ``angle_deg`` about the unit axis ``(cos a, sin a, 0)`` in
    the image plane, ``a = axis_angle_deg`` (0: about x, a pitch; 90: about y, a yaw)
    (Rodrigues' formula)."""
    a = math.radians(float(axis_angle_deg))
    k = np.array([math.cos(a), math.sin(a), 0.0])
    th = math.radians(float(angle_deg))
    Kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(th) * Kx + (1.0 - math.cos(th)) * (Kx @ Kx)


def _check_rotation(Rv: Any, name: str) -> torch.Tensor:
    R = torch.as_tensor(np.asarray(Rv, dtype=np.float64) if not torch.is_tensor(Rv) else Rv).double()
    if R.shape != (3, 3) or not torch.isfinite(R).all():
        raise ValueError(f"rotate_cameras: {name} must be a finite (3, 3) rotation matrix, got shape {tuple(R.shape)}")
    if (R.T @ R - torch.eye(3, dtype=R.dtype)).abs().max() > 1e-6 or float(torch.linalg.det(R)) < 0:
        raise ValueError(f"rotate_cameras: {name} is not a rotation (R^T R != I or det < 0)")
    return R


def rotate_cameras(
    sample: dict[str, Any],
    R0: Any,
    R1: Any,
    min_z: float = 0.2,
    relabel: bool = False,
    threshold: float = INLIER_THRESHOLD,
) -> dict[str, Any]:
    """Turn camera 0 by ``R0`` and camera 1 by ``R1`` about their centres (module docstring):
    ``x_v' ~ R_v (x_v, 1)``, ``R' = R1 R R0^T``, ``t' = R1 t``; matches whose turned unit ray
    has ``z <= min_z`` in either view are dropped (``min_z = 0.2``: at most ~78 deg off the new
    optical axis). ``relabel=False``: labels kept, ``x_clean`` and ``virtual`` mapped by the
    homographies; ``relabel=True``: recomputed as in the paper (OTM labels, Sec. 4.1) with ``threshold`` (slow)."""
    n = _check_sample(sample, ("x", "R", "t"), "rotate_cameras")
    A0, A1 = _check_rotation(R0, "R0"), _check_rotation(R1, "R1")
    if isinstance(min_z, bool) or not isinstance(min_z, (int, float)) or not 0.0 < min_z <= 1.0:
        raise ValueError(f"rotate_cameras: min_z must be in (0, 1], got {min_z!r}")
    x = sample["x"].double()
    ones = torch.ones(n, 1, dtype=torch.float64)
    r0, r1 = torch.cat([x[:, :2], ones], -1), torch.cat([x[:, 2:], ones], -1)  # rays, z = 1
    z0 = (r0 @ A0.T)[:, 2] / r0.norm(dim=-1)  # z of the turned unit rays
    z1 = (r1 @ A1.T)[:, 2] / r1.norm(dim=-1)
    # a ray must keep a positive z after the turn (a visible point stays in front); min_z also
    # keeps the new coordinates bounded (|x'| <= sqrt(1 - min_z^2) / min_z per unit ray)
    keep = (z0 > min_z) & (z1 > min_z)
    out = subset_matches(sample, keep) if not bool(keep.all()) else dict(sample)
    x_new = _turn_pairs(x[keep], A0, A1)
    R = sample["R"].double()
    t = sample["t"].double().reshape(3)
    R_new = A1 @ R @ A0.T
    t_new = A1 @ t
    E_new = essential_from_pose(R_new, t_new)
    out["R"] = R_new.to(sample["R"].dtype)
    out["t"] = t_new.to(sample["t"].dtype).reshape(sample["t"].shape)
    if "E" in sample:
        out["E"] = E_new.to(sample["E"].dtype)
    out["x"] = x_new.to(sample["x"].dtype)
    if relabel:
        if len(x_new):
            labels, x_clean = inlier_labels(E_new[None], x_new[None], R_new[None], t_new[None], threshold=threshold)
            labels, x_clean = labels[0], x_clean[0]
        else:
            labels, x_clean = torch.zeros(0, dtype=torch.bool), x_new.clone()
        out["labels"] = labels.to(sample["labels"].dtype) if "labels" in sample else labels
        out["x_clean"] = x_clean.to(sample["x_clean"].dtype) if "x_clean" in sample else x_clean.float()
    elif "x_clean" in out:
        out["x_clean"] = _turn_pairs(out["x_clean"], A0, A1).to(sample["x_clean"].dtype)
    if "virtual" in sample and torch.is_tensor(sample["virtual"]):
        if relabel:  # the L_mod grid (paper Sec. 3.1, k = 400) corrected onto the new E (an OTM of 400 points: slow)
            out["virtual"] = virtual_points(E_new).to(sample["virtual"].dtype)
        else:  # the old virtual matches turned with the cameras: exact matches of the new E
            out["virtual"] = _turn_pairs(sample["virtual"], A0, A1).to(sample["virtual"].dtype)
    _map_keypoints(out, sample, A0, A1, "rotate_cameras")
    if "points3d" in out and torch.is_tensor(out["points3d"]):
        out["points3d"] = (out["points3d"].double() @ A0.T).to(sample["points3d"].dtype)
    return out


@dataclass
class Augment:
    """Random geometry-exact augmentation: ``Augment(...)(sample, rng) -> sample``.

    Applied in this order, each with its own draws from ``rng``:

    1. ``subset``: ``None`` (keep all), an int ``k`` (keep ``min(k, N)`` random matches) or a pair
       ``(min_matches, max_matches)`` (keep ``k`` uniform in that range, capped at N);
    2. with probability ``swap_prob``: :func:`swap_views`;
    3. with probability ``rotate_prob``: :func:`rotate_views` with angles uniform in
       ``[-max_rotation_deg, max_rotation_deg]``; ``rotation_mode`` ``"independent"`` (an angle
       per view), ``"shared"`` (the same angle for both views) or ``"one"`` (one random view
       rotated, the other not);
    4. with probability ``tilt_prob``: :func:`rotate_cameras`, each camera turned independently
       by an angle uniform in ``[0, max_tilt_deg]`` about a uniformly random axis in its image
       plane (matches that leave the view dropped; labels kept, ``relabel=False``).

    The defaults do nothing. Reproducible: the same ``rng`` state gives the same result.
    """

    subset: int | tuple[int, int] | None = None
    swap_prob: float = 0.0
    rotate_prob: float = 0.0
    max_rotation_deg: float = 0.0
    rotation_mode: RotationMode = "independent"
    tilt_prob: float = 0.0
    max_tilt_deg: float = 0.0

    def __post_init__(self) -> None:
        s = self.subset
        if s is not None:
            if isinstance(s, (list, tuple)):
                if len(s) != 2:
                    raise ValueError(f"Augment.subset: expected None, an int or (min_matches, max_matches), got {s!r}")
                _check_range(s[0], s[1], "Augment.subset")
                self.subset = (int(s[0]), int(s[1]))
            else:
                _check_range(s, s, "Augment.subset")
                self.subset = (int(s), int(s))
        for name in ("swap_prob", "rotate_prob", "tilt_prob"):
            p = getattr(self, name)
            if isinstance(p, bool) or not isinstance(p, (int, float)) or not 0.0 <= p <= 1.0:
                raise ValueError(f"Augment.{name}: expected a probability in [0, 1], got {p!r}")
        m = self.max_rotation_deg
        if isinstance(m, bool) or not isinstance(m, (int, float)) or not math.isfinite(m) or not 0.0 <= m <= 180.0:
            raise ValueError(f"Augment.max_rotation_deg: expected degrees in [0, 180], got {m!r}")
        m = self.max_tilt_deg
        if isinstance(m, bool) or not isinstance(m, (int, float)) or not math.isfinite(m) or not 0.0 <= m <= 60.0:
            raise ValueError(f"Augment.max_tilt_deg: expected degrees in [0, 60], got {m!r}")
        if self.rotation_mode not in ("independent", "shared", "one"):
            raise ValueError(
                f"Augment.rotation_mode: expected 'independent', 'shared' or 'one', got {self.rotation_mode!r}"
            )

    def __call__(self, sample: dict[str, Any], rng: np.random.Generator) -> dict[str, Any]:
        if not isinstance(rng, np.random.Generator):
            raise ValueError(
                f"Augment: rng must be a numpy.random.Generator (np.random.default_rng(seed)), got {type(rng).__name__}"
            )
        out = dict(sample)
        if self.subset is not None:
            out = random_subset(out, rng, *self.subset)
        if self.swap_prob > 0 and rng.random() < self.swap_prob:
            out = swap_views(out)
        if self.rotate_prob > 0 and rng.random() < self.rotate_prob:
            m = float(self.max_rotation_deg)
            a0, a1 = rng.uniform(-m, m, size=2)
            if self.rotation_mode == "shared":
                a1 = a0
            elif self.rotation_mode == "one":
                if rng.random() < 0.5:
                    a0 = 0.0
                else:
                    a1 = 0.0
            out = rotate_views(out, float(a0), float(a1))
        if self.tilt_prob > 0 and rng.random() < self.tilt_prob:
            axes = rng.uniform(0.0, 360.0, size=2)
            angles = rng.uniform(0.0, float(self.max_tilt_deg), size=2)
            out = rotate_cameras(out, rotation_tilt(axes[0], angles[0]), rotation_tilt(axes[1], angles[1]))
        return out
