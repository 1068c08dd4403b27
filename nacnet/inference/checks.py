"""The degeneracy checks of an estimated pose and their failure reasons, as a table.

:data:`CHECKS` holds one row per check: its name, its condition (on one pair's
:class:`PairStats`) and its reason text, evaluated in order; the first row whose condition holds
gives the pair's ``reason`` (``success=False``). Rows marked ``degeneracy`` run only with
``checks=True``; the others are the lineage's protocol (paper Sec. 4.1: at least
``min_inliers`` predicted inliers, a finite E, an inlier in front of both cameras). The
statistics are computed batched on the predicted inliers, in normalized units
(:func:`degeneracy_stats`); reasons quote pixel equivalents when the focal length is known.
Calibration of the thresholds: ``docs/inference-notes.md``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch

from nacnet.geometry import dlt_rows, sampson_distance
from nacnet.inference.options import MIN_MATCHES
from nacnet.inference.protocol import OUTLIER_PROB_THRESHOLD
from nacnet.timing import stage

__all__ = [
    "CHECKS",
    "DEGENERATE_ABS",
    "DEGENERATE_RATIO",
    "FEW_INLIERS",
    "INCONSISTENT_MIN",
    "MIN_SPREAD",
    "RANK_RTOL",
    "WEAK_CHEIRALITY",
    "Check",
    "PairStats",
    "degeneracy_stats",
    "failure_reason",
    "few_inliers_warning",
    "pose_warning",
    "subsample_note",
    "untrusted_reason",
]

MIN_SPREAD = 1e-3  # normalized: std of the inliers across their best-fit line, per view
DEGENERATE_RATIO = 3.0  # a rotation / homography that fits nearly as well as E (median residuals) ...
DEGENERATE_ABS = 1e-4  # ... plus this (normalized, ~0.1 px at f = 1000 px) explains the inliers
RANK_RTOL = 1e-12  # second-smallest / largest eigenvalue of the inliers' DLT moment matrix
INCONSISTENT_MIN = 1e-2  # normalized: median Sampson distance of the inliers to E
WEAK_CHEIRALITY = 0.5  # warn when fewer than this share of the inliers is in front
FEW_INLIERS = 30  # warn below this many inliers: an eight-point fit to so few can fit pure noise

_sampson = stage("Sampson distances")(sampson_distance)


def few_inliers_warning(n: int) -> str:
    """The warning on a pose resting on ``n < FEW_INLIERS`` inliers (also the hybrid mode's)."""
    return (
        f"only {n} inliers: too few to tell a geometry from noise (an E can fit up to ~{FEW_INLIERS} random "
        "matches); verify the pose"
    )


def _masked_median(v: torch.Tensor, m: torch.Tensor) -> torch.Tensor:
    """Median of ``v (B, N)`` over ``m`` per row (NaN for an empty row)."""
    return torch.nanmedian(torch.where(m, v, torch.full_like(v, math.nan)), dim=1).values


@stage("degeneracy checks")
def degeneracy_stats(x: torch.Tensor, inl: torch.Tensor, E: torch.Tensor) -> dict[str, torch.Tensor]:
    """Per-pair statistics of the inliers ``inl (B, N)`` of ``x (B, N, 4)`` (float64), see the
    :data:`CHECKS`: spread per view, pure-rotation and homography median residuals, DLT rank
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
    stats["sampson"] = _masked_median(_sampson(E64, x).clamp_min(0.0).sqrt(), inl)
    return stats


def _fmt(v: float, focal: float | None) -> str:
    """A normalized length, with its pixel equivalent when the focal length is known."""
    return f"{v:.2e} normalized ({v * focal:.2f} px)" if focal else f"{v:.2e} normalized"


@dataclass(frozen=True)
class PairStats:
    """What the checks read of one pair: ``n`` matches, ``n_in`` predicted inliers, ``n_good``
    inliers in front of both cameras, whether E is finite and the lineage's protocol succeeded,
    the failure threshold ``min_inliers``, the mean focal length in pixels (None: unknown) and
    the per-pair :func:`degeneracy_stats` (None with ``checks=False``)."""

    n: int
    n_in: int
    n_good: int
    finite: bool
    protocol_ok: bool
    min_inliers: int
    focal: float | None
    stats: dict[str, float] | None

    def s(self, key: str) -> float:
        assert self.stats is not None
        return self.stats[key]

    @property
    def spread(self) -> float:
        return min(self.s("spread0"), self.s("spread1"))

    @property
    def spread_view(self) -> int:
        return 0 if self.s("spread0") <= self.s("spread1") else 1

    def fmt(self, key: str) -> str:
        return _fmt(self.s(key), self.focal)


@dataclass(frozen=True)
class Check:
    """One row of :data:`CHECKS`: ``fails(p)`` says whether pair ``p`` fails it, ``reason(p)`` the
    text of ``reason``; ``degeneracy`` rows run only with ``checks=True``."""

    name: str
    fails: Callable[[PairStats], bool]
    reason: Callable[[PairStats], str]
    degeneracy: bool = False


def _rot_or_plane(p: PairStats, key: str) -> bool:
    return p.s(key) <= DEGENERATE_RATIO * p.s("sampson") + DEGENERATE_ABS


CHECKS: tuple[Check, ...] = (
    Check(
        "too_few_matches",
        lambda p: p.n < MIN_MATCHES,
        lambda p: f"only {p.n} match(es); the eight-point solver needs at least {MIN_MATCHES}",
    ),
    Check("non_finite_E", lambda p: not p.finite, lambda p: "the solver returned a non-finite E"),
    Check(
        "few_inliers",
        lambda p: p.n_in < p.min_inliers,
        lambda p: (
            f"only {p.n_in} predicted inlier(s) (outlier probability < {OUTLIER_PROB_THRESHOLD}); "
            f"need at least {p.min_inliers}"
        ),
    ),
    Check(
        "collinear",
        lambda p: p.spread < MIN_SPREAD,
        lambda p: (
            f"degenerate: the {p.n_in} inliers are collinear or coincide in view {p.spread_view} "
            f"(spread across their best-fit line {_fmt(p.spread, p.focal)})"
        ),
        degeneracy=True,
    ),
    Check(
        "inconsistent",
        lambda p: not p.s("sampson") <= INCONSISTENT_MIN,  # NaN fails too
        lambda p: (
            f"E does not fit its own inliers (median Sampson distance {p.fmt('sampson')}); the matches look like noise"
        ),
        degeneracy=True,
    ),
    Check(
        "pure_rotation",
        lambda p: _rot_or_plane(p, "rotation"),
        lambda p: (
            f"degenerate: pure rotation (zero baseline): one rotation explains the inliers about as "
            f"well as E (median residual {p.fmt('rotation')} vs "
            f"{p.fmt('sampson')}); the translation is not observable"
        ),
        degeneracy=True,
    ),
    Check(
        "planar",
        lambda p: _rot_or_plane(p, "homography"),
        lambda p: (
            f"degenerate: planar scene: one homography explains the inliers about as well as E "
            f"(median transfer error {p.fmt('homography')} vs {p.fmt('sampson')}); "
            "the eight-point solver cannot determine E from a plane"
        ),
        degeneracy=True,
    ),
    Check(
        "rank",
        lambda p: p.s("rank_ratio") < RANK_RTOL,
        lambda p: (
            "degenerate: the inliers give fewer than 8 independent epipolar constraints "
            "(duplicated or too few distinct matches); E is not determined"
        ),
        degeneracy=True,
    ),
    Check(
        "cheirality",
        lambda p: p.n_good < p.min_inliers,
        lambda p: f"only {p.n_good} inlier(s) in front of both cameras; need at least {p.min_inliers}",
        degeneracy=True,
    ),
    Check(
        "no_cheirality",
        lambda p: not p.protocol_ok,
        lambda p: "no inlier in front of both cameras (cheirality test)",
    ),
)


def failure_reason(p: PairStats) -> str:
    """The reason of the first row of :data:`CHECKS` that pair ``p`` fails ("" if none); the
    ``degeneracy`` rows are skipped when ``p.stats`` is None (``checks=False``)."""
    for check in CHECKS:
        if check.degeneracy and p.stats is None:
            continue
        if check.fails(p):
            return check.reason(p)
    return ""


def pose_warning(p: PairStats) -> str:
    """The caveat on a pose that passed: a weak cheirality majority (fewer than
    :data:`WEAK_CHEIRALITY` of the inliers in front), fewer than :data:`FEW_INLIERS` inliers."""
    warn = ""
    if p.n_good < WEAK_CHEIRALITY * p.n_in:
        warn = f"only {p.n_good} of {p.n_in} inliers are in front of both cameras; the pose may be unreliable"
    if p.n_in < FEW_INLIERS:
        few = few_inliers_warning(p.n_in)
        warn = f"{warn}; {few}" if warn else few
    return warn


def untrusted_reason(quality: float, min_quality: float, support: int, n_in: int) -> str:
    """The reason of a pose that passed the checks but whose quality is below ``min_quality``."""
    return (
        f"untrusted: quality {quality:.2f} < {min_quality:g} (support {support} of "
        f"{n_in} predicted inliers within 1 px, nacnet.quality); the pose is likely "
        "wrong (min_quality=0 returns it anyway)"
    )


def subsample_note(max_matches: int, n: int, seed: int) -> str:
    """The warning on a pair whose network input was a random subset of its ``n`` matches."""
    return (
        f"the network ran on a random subset of {max_matches} of the {n} matches (seed {seed}); "
        "the others are scored by their Sampson distance to its E"
    )
