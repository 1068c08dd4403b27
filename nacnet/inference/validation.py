"""Input validation of the estimation entry points: pixel keypoints, intrinsics, side
information and normalized matches. Every bad input raises ``ValueError`` naming the argument
and what was expected (policies: :mod:`nacnet.api`, "Input policies").

Coordinates: keypoints are pixels, OpenCV convention (integer coordinates at pixel centres);
intrinsics ``K`` are pixel pinhole matrices; normalized coordinates are ``K^-1 [u, v, 1]``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from nacnet.models.nacnet import SIDE_INFO_KEYS, NACNet
from nacnet.timing import stage

__all__ = [
    "MAX_INTRINSIC",
    "MAX_NORMALIZED",
    "RATIO_TOL",
    "check_intrinsics",
    "check_keypoints",
    "check_side_info",
]

MAX_NORMALIZED = 1e6  # largest |normalized coordinate| accepted (a real camera: order 1; 1e6 ~ 89.99994 deg)
MAX_INTRINSIC = 1e8  # largest |entry| of K (pixels) accepted
RATIO_TOL = 1e-6  # Lowe ratios in (1, 1 + RATIO_TOL] are float rounding of d1 / d2 <= 1: taken as 1


def _as_tensor(a: Any, name: str, device: torch.device | None = None) -> torch.Tensor:
    """float64 tensor from numpy / torch / nested lists, with the dtype policy of :mod:`nacnet.api`."""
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


@stage("input checks")
def check_keypoints(kpts0: Any, kpts1: Any, device: torch.device | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Validate and convert one pair's pixel keypoints: ``(N, 2)`` each -> float64 tensors.

    Policies: :mod:`nacnet.api`, "Input policies" (int / float16 converted, lists accepted, bool / object /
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


@stage("input checks")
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
    """``r`` (float64) with the values of the ratio policy (:mod:`nacnet.api`) at the ``real`` entries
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


@stage("input checks")
def check_side_info(
    ratios: Any, mutual: Any, n: int, device: torch.device | None = None
) -> tuple[torch.Tensor | None, torch.Tensor | None]:
    """Validate one pair's side information (:mod:`nacnet.api`, "Input policies"): ``ratios (N,)`` Lowe ratios ->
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


@stage("input checks")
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
