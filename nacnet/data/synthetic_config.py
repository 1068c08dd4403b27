"""The distribution of synthetic pairs: :class:`SyntheticConfig` and its validation.

The fields and their units are documented on :class:`SyntheticConfig`; how a pair is drawn from
them is :mod:`nacnet.data.synthetic` (re-exported there, so ``from nacnet.data.synthetic import
SyntheticConfig`` keeps working). :class:`DictConfig` (``from_dict`` / ``to_dict``) and the
validators (``_scalar``, ``_range``, ...) are shared with :class:`nacnet.data.rendered.RenderedConfig`.
Invalid values raise ValueError naming the field.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields
from typing import Any

INLIER_THRESHOLD = 3e-3  # normalized units (paper Sec. 4.6); mirrors nacnet.data.sample.INLIER_THRESHOLD

OUTLIER_KINDS: tuple[str, ...] = ("uniform", "near_epipolar", "clustered", "repeated", "near_miss")
GEN_KINDS: tuple[str, ...] = ("inlier",) + OUTLIER_KINDS  # codes of ``gen_kind``

# Sizes (width, height) of real photos and of common dataset resizes (landscape; portrait is
# made by swapping with probability ``portrait_prob``).
REAL_PHOTO_SIZES: tuple[tuple[int, int], ...] = (
    (640, 480),
    (800, 600),
    (1024, 768),
    (1024, 685),
    (1024, 576),
    (1280, 720),
    (1280, 960),
    (1600, 1200),
    (1920, 1080),
    (2048, 1536),
)


def _default_outlier_mix() -> dict[str, float]:
    return {"uniform": 0.45, "near_epipolar": 0.15, "clustered": 0.15, "repeated": 0.15, "near_miss": 0.10}


class DictConfig:
    """``from_dict`` / ``to_dict`` of a (frozen) config dataclass: shared by
    :class:`SyntheticConfig` and :class:`nacnet.data.rendered.RenderedConfig`."""

    @classmethod
    def from_dict(cls, conf: Mapping[str, Any] | None):
        """Build from a (YAML) mapping; unknown keys raise ValueError, missing ones keep defaults."""
        if conf is not None and not isinstance(conf, Mapping):
            raise ValueError(f"{cls.__name__}: expected a mapping of field -> value, got {type(conf).__name__}")
        conf = dict(conf or {})
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(conf) - names)
        if unknown:
            raise ValueError(f"{cls.__name__}: unknown keys {unknown}; known keys: {sorted(names)}")
        return cls(**conf)

    def to_dict(self) -> dict[str, Any]:
        """Plain-Python view (tuples become lists), e.g. to save beside a checkpoint."""

        def plain(v: Any) -> Any:
            if isinstance(v, (tuple, list)):
                return [plain(u) for u in v]
            if isinstance(v, Mapping):
                return {k: plain(u) for k, u in v.items()}
            return v

        return {k: plain(v) for k, v in asdict(self).items()}


@dataclass(frozen=True)
class SyntheticConfig(DictConfig):
    """Distribution of synthetic pairs. Ranges are ``(low, high)``, sampled uniformly per pair
    (integers inclusive). Lengths without a unit are relative to the distance from camera 0 to
    the scene centre. Use :meth:`from_dict` for YAML/dict configs (unknown keys are errors).
    Frozen: derive variants with ``dataclasses.replace(config, field=value)`` (validated again)."""

    # --- matches
    num_matches: tuple[int, int] = (500, 2000)  # matches per pair N (inliers + outliers)
    inlier_ratio: tuple[float, float] = (0.05, 0.9)  # share of generated inliers, in (0, 1]
    # --- relative pose
    max_rotation_deg: float = 30.0  # rotation angle of R drawn uniformly in [0, max]
    baseline_range: tuple[float, float] = (0.02, 1.0)  # camera-centre distance / scene distance
    camera_distance_ratio: tuple[float, float] = (0.75, 1.33)  # camera 1's distance to what it
    # looks at, over camera 0's (forward / backward motion)
    look_at_jitter: float = 0.25  # camera 1 looks at the scene centre moved by up to this much
    # (sideways, in the plane orthogonal to its optical axis)
    # --- scene
    depth_range: tuple[float, float] = (0.4, 3.0)  # depth of scene points in camera 0
    num_planes: tuple[int, int] = (1, 4)  # planar patches (facades, ground) per scene
    plane_share: tuple[float, float] = (0.3, 0.8)  # share of scene points on the planes
    max_plane_tilt_deg: float = 70.0  # angle between a plane normal and camera 0's axis
    # --- intrinsics and images
    focal_range: tuple[float, float] = (300.0, 1500.0)  # focal length in pixels (fx = fy)
    fov_range_deg: tuple[float, float] = (30.0, 100.0)  # field of view along the long side;
    # intersected with focal_range per image size, so a 1920 px image does not get f = 300
    image_sizes: tuple[tuple[int, int], ...] = REAL_PHOTO_SIZES  # (width, height) candidates
    portrait_prob: float = 0.2  # probability that an image is portrait (width, height swapped)
    same_camera_prob: float = 0.3  # probability that both views share K and image size
    principal_point_jitter: float = 0.02  # principal-point offset from the centre, up to this
    # fraction of the image width / height
    # --- noise
    noise_sigma_px: tuple[float, float] = (0.0, 2.0)  # per-pair pixel-noise scale on inliers
    noise_dof: float | None = None  # None: Gaussian noise; a number: Student-t with that many
    # degrees of freedom, scaled by sigma (heavier tails, e.g. 3)
    # --- outliers
    outlier_mix: Mapping[str, float] = field(default_factory=_default_outlier_mix)  # relative
    # share of each kind in OUTLIER_KINDS (normalized to sum 1; missing kinds are 0)
    near_epipolar_offset_px: float = 0.5  # max distance of near-epipolar outliers to the line
    near_epipolar_min_shift_px: float = 10.0  # min distance along the line to the true position
    near_epipolar_side: str = "any"  # where along the line: "any" (as real mismatches; the part
    # whose triangulated point lies in front of both cameras is labelled inlier by the OTM rule, being
    # consistent with E), or "behind" (only where that point is behind a camera: on the line,
    # yet OTM outliers (paper Sec. 4.1) by cheirality alone)
    cluster_size: tuple[int, int] = (5, 30)  # matches per clustered-outlier blob
    cluster_radius_px: tuple[float, float] = (1.0, 10.0)  # std of a blob's spread in image 1
    repeated_group_size: tuple[int, int] = (5, 40)  # matches per repeated-structure group
    repeated_shift_px: tuple[float, float] = (15.0, 150.0)  # length of a group's shift
    near_miss_range: tuple[float, float] = (1.5, 5.0)  # mean OTM displacement of near-miss
    # outliers, in multiples of the inlier threshold
    inlier_threshold: float = INLIER_THRESHOLD  # normalized units: the label threshold of the paper (Sec. 4.6),
    # used by near_miss and passed to make_sample for ``labels``
    # --- matcher side information
    ratio_beta_inlier: tuple[float, float] = (4.0, 3.0)  # Beta(a, b) of inlier Lowe ratios
    ratio_beta_outlier: tuple[float, float] = (6.0, 1.2)  # Beta(a, b) of outlier Lowe ratios
    mutual_prob_inlier: float = 0.8  # P(mutual nearest neighbour) for inliers
    mutual_prob_outlier: float = 0.3  # ... for outliers

    def __post_init__(self) -> None:
        _set(self, "num_matches", _int_range(self.num_matches, "num_matches", minimum=1))
        _set(self, "inlier_ratio", _range(self.inlier_ratio, "inlier_ratio"))
        if not (0.0 < self.inlier_ratio[0] and self.inlier_ratio[1] <= 1.0):
            raise ValueError(f"inlier_ratio: expected a range inside (0, 1], got {self.inlier_ratio}")
        _set(self, "max_rotation_deg", _scalar(self.max_rotation_deg, "max_rotation_deg"))
        if not 0.0 <= self.max_rotation_deg <= 90.0:
            raise ValueError(f"max_rotation_deg: expected a value in [0, 90], got {self.max_rotation_deg}")
        _set(self, "baseline_range", _range(self.baseline_range, "baseline_range", positive=True))
        _set(self, "camera_distance_ratio", _range(self.camera_distance_ratio, "camera_distance_ratio", positive=True))
        _set(self, "look_at_jitter", _scalar(self.look_at_jitter, "look_at_jitter", nonneg=True))
        _set(self, "depth_range", _range(self.depth_range, "depth_range", positive=True))
        if not self.depth_range[0] <= 1.0 <= self.depth_range[1]:
            raise ValueError(
                f"depth_range: must contain 1 (the scene-centre distance, the unit of lengths), got {self.depth_range}"
            )
        _set(self, "num_planes", _int_range(self.num_planes, "num_planes", minimum=0))
        _set(self, "plane_share", _prob_range(self.plane_share, "plane_share"))
        _set(self, "max_plane_tilt_deg", _scalar(self.max_plane_tilt_deg, "max_plane_tilt_deg"))
        if not 0.0 <= self.max_plane_tilt_deg < 90.0:
            raise ValueError(f"max_plane_tilt_deg: expected a value in [0, 90), got {self.max_plane_tilt_deg}")
        _set(self, "focal_range", _range(self.focal_range, "focal_range", positive=True))
        _set(self, "fov_range_deg", _range(self.fov_range_deg, "fov_range_deg", positive=True))
        if self.fov_range_deg[1] >= 180.0:
            raise ValueError(f"fov_range_deg: expected values below 180, got {self.fov_range_deg}")
        try:
            sizes = tuple((int(w), int(h)) for w, h in self.image_sizes)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"image_sizes: expected a list of (width, height), got {self.image_sizes!r}") from exc
        if not sizes or any(w < 16 or h < 16 for w, h in sizes):
            raise ValueError(f"image_sizes: expected a non-empty list of (width, height) >= 16 px, got {sizes}")
        _set(self, "image_sizes", sizes)
        for w, h in sizes:  # every size must admit a focal length
            lo, hi = self._focal_interval(w, h)
            if lo > hi:
                raise ValueError(
                    f"focal_range {self.focal_range} and fov_range_deg {self.fov_range_deg} admit no "
                    f"focal length for a {w}x{h} image"
                )
        _set(self, "portrait_prob", _prob(self.portrait_prob, "portrait_prob"))
        _set(self, "same_camera_prob", _prob(self.same_camera_prob, "same_camera_prob"))
        _set(
            self, "principal_point_jitter", _scalar(self.principal_point_jitter, "principal_point_jitter", nonneg=True)
        )
        if self.principal_point_jitter > 0.25:
            raise ValueError(f"principal_point_jitter: expected at most 0.25, got {self.principal_point_jitter}")
        _set(self, "noise_sigma_px", _range(self.noise_sigma_px, "noise_sigma_px", nonneg=True))
        if self.noise_dof is not None:
            _set(self, "noise_dof", _scalar(self.noise_dof, "noise_dof"))
            if self.noise_dof <= 0:
                raise ValueError(f"noise_dof: expected None or a positive number, got {self.noise_dof}")
        if not isinstance(self.outlier_mix, Mapping):
            raise ValueError(f"outlier_mix: expected a mapping kind -> share, got {self.outlier_mix!r}")
        unknown = set(self.outlier_mix) - set(OUTLIER_KINDS)
        if unknown:
            raise ValueError(f"outlier_mix: unknown kinds {sorted(unknown)}; expected some of {OUTLIER_KINDS}")
        mix = {k: _scalar(self.outlier_mix.get(k, 0.0), f"outlier_mix[{k}]", nonneg=True) for k in OUTLIER_KINDS}
        if sum(mix.values()) <= 0:
            raise ValueError("outlier_mix: the shares must not all be zero")
        _set(self, "outlier_mix", mix)
        _set(
            self,
            "near_epipolar_offset_px",
            _scalar(self.near_epipolar_offset_px, "near_epipolar_offset_px", nonneg=True),
        )
        _set(
            self,
            "near_epipolar_min_shift_px",
            _scalar(self.near_epipolar_min_shift_px, "near_epipolar_min_shift_px", nonneg=True),
        )
        if self.near_epipolar_side not in ("any", "behind"):
            raise ValueError(f"near_epipolar_side: expected 'any' or 'behind', got {self.near_epipolar_side!r}")
        _set(self, "cluster_size", _int_range(self.cluster_size, "cluster_size", minimum=1))
        _set(self, "cluster_radius_px", _range(self.cluster_radius_px, "cluster_radius_px", nonneg=True))
        _set(self, "repeated_group_size", _int_range(self.repeated_group_size, "repeated_group_size", minimum=1))
        _set(self, "repeated_shift_px", _range(self.repeated_shift_px, "repeated_shift_px", positive=True))
        _set(self, "near_miss_range", _range(self.near_miss_range, "near_miss_range", positive=True))
        _set(self, "inlier_threshold", _scalar(self.inlier_threshold, "inlier_threshold"))
        if self.inlier_threshold <= 0:
            raise ValueError(f"inlier_threshold: expected a positive value, got {self.inlier_threshold}")
        for name in ("ratio_beta_inlier", "ratio_beta_outlier"):
            a, b = _range(getattr(self, name), name, positive=True, ordered=False)
            _set(self, name, (a, b))
        _set(self, "mutual_prob_inlier", _prob(self.mutual_prob_inlier, "mutual_prob_inlier"))
        _set(self, "mutual_prob_outlier", _prob(self.mutual_prob_outlier, "mutual_prob_outlier"))

    def _focal_interval(self, w: int, h: int) -> tuple[float, float]:
        """Focal lengths (px) allowed for a ``w x h`` image by focal_range and fov_range_deg."""
        half = 0.5 * max(w, h)
        f_wide = half / math.tan(math.radians(self.fov_range_deg[1]) / 2)
        f_narrow = half / math.tan(math.radians(self.fov_range_deg[0]) / 2)
        return max(self.focal_range[0], f_wide), min(self.focal_range[1], f_narrow)


# ----------------------------------------------------------------------------- validation helpers


def _set(obj: Any, name: str, value: Any) -> None:
    object.__setattr__(obj, name, value)  # the config is frozen; validation normalizes fields


def _scalar(v: Any, name: str, nonneg: bool = False) -> float:
    try:
        x = float(v)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: expected a number, got {v!r}") from exc
    if not math.isfinite(x):
        raise ValueError(f"{name}: expected a finite number, got {v!r}")
    if nonneg and x < 0:
        raise ValueError(f"{name}: expected a non-negative number, got {x}")
    return x


def _range(
    v: Any, name: str, positive: bool = False, nonneg: bool = False, ordered: bool = True
) -> tuple[float, float]:
    try:
        lo, hi = v
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: expected a (low, high) pair, got {v!r}") from exc
    lo, hi = _scalar(lo, name), _scalar(hi, name)
    if ordered and lo > hi:
        raise ValueError(f"{name}: low must not exceed high, got ({lo}, {hi})")
    if positive and min(lo, hi) <= 0:
        raise ValueError(f"{name}: expected positive values, got ({lo}, {hi})")
    if nonneg and min(lo, hi) < 0:
        raise ValueError(f"{name}: expected non-negative values, got ({lo}, {hi})")
    return lo, hi


def _int_range(v: Any, name: str, minimum: int) -> tuple[int, int]:
    lo, hi = _range(v, name)
    if lo != int(lo) or hi != int(hi):
        raise ValueError(f"{name}: expected integers, got ({lo}, {hi})")
    if lo < minimum:
        raise ValueError(f"{name}: expected values >= {minimum}, got ({int(lo)}, {int(hi)})")
    return int(lo), int(hi)


def _prob(v: Any, name: str) -> float:
    x = _scalar(v, name)
    if not 0.0 <= x <= 1.0:
        raise ValueError(f"{name}: expected a probability in [0, 1], got {x}")
    return x


def _prob_range(v: Any, name: str) -> tuple[float, float]:
    lo, hi = _range(v, name)
    if lo < 0 or hi > 1:
        raise ValueError(f"{name}: expected a range inside [0, 1], got ({lo}, {hi})")
    return lo, hi
