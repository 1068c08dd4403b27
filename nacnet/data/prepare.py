"""Build OANet-layout HDF5 files (:mod:`nacnet.data.oanet_hdf5`) from a user's own photos.

Two sources, both matched with the lineage's SIFT nearest-neighbour protocol
(:func:`nacnet.data.matching.match_images`, unfiltered, ratios and mutual flags kept, cached):

- :func:`prepare_from_pairs`: an image-pair folder (``pairs.txt`` + images, the format of the
  development sets; see :mod:`nacnet.data.image_pairs`). Normalization with the given K.
- :func:`prepare_from_colmap`: a COLMAP reconstruction (:mod:`nacnet.data.colmap`): posed
  images, pairs chosen by co-visibility (shared 3D points), keypoints normalized with the camera
  model (distortion removed), GT pose from the two ``cam_from_world`` poses.

What is written per pair (all float32, exactly OANet's layout): ``xs (1, N, 4)``, ``ys (N, 1)``
(squared symmetric epipolar distance under the GT E), ``Rs (3, 3)``, ``ts (3, 1)`` (unit),
``ratios (N,)``, ``mutuals (N,)`` (1.0 / 0.0), ``cx1s, cy1s, cx2s, cy2s (1,)``: the principal
points in OpenCV pixel convention (absolute, like OANet's ``(w - 1) / 2 + offset``), and
``f1s, f2s (2,)``: ``(fx, fy)``. nacnet additions, ignored by OANet-style readers: a root
dataset ``pair_names`` (``"<image0> <image1>"`` per pair, UTF-8) and root attributes
``nacnet_format``, ``source``, ``max_keypoints``, ``num_pairs``.

The file is written to a temporary file in the output folder and moved into place at the end
(:func:`os.replace`), so an interrupted run never leaves a partial output.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm  # not tqdm.auto: its asyncio class calls iter() in __init__, which starts a DataLoader twice

from nacnet.data.colmap import (
    covisibility,
    load_reconstruction,
    normalize_keypoints,
    pinhole_K,
    posed_views,
    relative_pose,
    select_pairs,
)
from nacnet.data.image_pairs import PAIRS_FILE, read_pairs_file
from nacnet.data.matching import DEFAULT_MAX_KEYPOINTS, MAX_IMAGE_SIZE, match_images
from nacnet.data.oanet_hdf5 import OANET_KEYS
from nacnet.geometry import essential_from_pose, symmetric_epipolar_distance, to_normalized
from nacnet.io import atomic_path

OANET_LABEL_THRESHOLD = 1e-4  # OANet's inlier label: squared symmetric epipolar distance < 1e-4
FORMAT_TAG = "oanet-v1"


@dataclass
class PrepareSummary:
    """What a prepare run wrote: ``num_pairs`` written, ``skipped`` (reason -> count),
    ``matches`` per written pair, ``epipolar_inlier_share`` per written pair (share of matches
    with ``ys < 1e-4``, OANet's label), ``dropped_matches`` (not unprojectable), ``out``."""

    out: Path
    num_pairs: int = 0
    skipped: dict[str, int] = field(default_factory=dict)
    matches: list[int] = field(default_factory=list)
    epipolar_inlier_share: list[float] = field(default_factory=list)
    dropped_matches: int = 0

    def lines(self) -> list[str]:
        """Human-readable summary lines."""
        out = [f"wrote {self.num_pairs} pairs to {self.out}"]
        if self.matches:
            out.append(
                f"matches per pair: median {int(np.median(self.matches))}, min {min(self.matches)}, "
                f"max {max(self.matches)}"
            )
            out.append(
                f"share of matches with squared symmetric epipolar distance < {OANET_LABEL_THRESHOLD:g} "
                f"(OANet's label): mean {np.mean(self.epipolar_inlier_share):.3f}"
            )
        for reason, n in sorted(self.skipped.items()):
            out.append(f"skipped {n} pair(s): {reason}")
        if self.dropped_matches:
            out.append(f"dropped {self.dropped_matches} match(es) the camera model could not unproject")
        return out


@dataclass
class PairRecord:
    """One pair to write: ``x (N, 4)`` normalized matches, ``R (3, 3)``, ``t (3,)`` (``T_0to1``,
    any length), ``ratios (N,)``, ``mutual (N,)`` bool, ``K0, K1 (3, 3)`` (OpenCV pixel
    convention, used for ``cx*/cy*/f*`` only) and ``name`` (``"<image0> <image1>"``)."""

    x: np.ndarray
    R: np.ndarray
    t: np.ndarray
    ratios: np.ndarray
    mutual: np.ndarray
    K0: np.ndarray
    K1: np.ndarray
    name: str


def _check_out(out: str | os.PathLike, overwrite: bool) -> Path:
    out = Path(out)
    if out.exists() and not overwrite:
        raise ValueError(f"output exists: {out} (pass overwrite=True / --overwrite to replace it)")
    if out.exists() and out.is_dir():
        raise IsADirectoryError(f"output path is a folder: {out}")
    if not out.parent.exists():
        raise FileNotFoundError(f"output folder does not exist: {out.parent}")
    if not out.parent.is_dir():
        raise NotADirectoryError(f"cannot write {out}: {out.parent} is a file, not a folder")
    if not os.access(out.parent, os.W_OK | os.X_OK):
        raise PermissionError(f"cannot write {out}: no write permission in {out.parent}")
    return out


def _pair_arrays(rec: PairRecord) -> dict[str, np.ndarray]:
    x = np.asarray(rec.x, dtype=np.float64)
    n = x.shape[0]
    R = torch.as_tensor(np.asarray(rec.R, dtype=np.float64))
    t = np.asarray(rec.t, dtype=np.float64).reshape(3)
    t = t / np.linalg.norm(t)
    E = essential_from_pose(R, torch.from_numpy(t))
    ys = symmetric_epipolar_distance(E, torch.from_numpy(x)).numpy() if n else np.zeros(0)
    arrays = {
        "xs": x.reshape(1, n, 4),
        "ys": ys.reshape(n, 1),
        "Rs": R.numpy(),
        "ts": t.reshape(3, 1),
        "ratios": np.asarray(rec.ratios, dtype=np.float64).reshape(n),
        "mutuals": np.asarray(rec.mutual, dtype=bool).reshape(n).astype(np.float64),
    }
    for view, K in enumerate((rec.K0, rec.K1), start=1):
        K = np.asarray(K, dtype=np.float64)
        if abs(K[0, 1]) > 1e-9:
            warnings.warn(
                f"{rec.name}: K{view - 1} has skew {K[0, 1]}; the OANet layout stores no skew "
                "(xs are normalized with it, cx/cy/f omit it)",
                RuntimeWarning,
                stacklevel=3,
            )
        arrays[f"cx{view}s"] = np.array([K[0, 2]])
        arrays[f"cy{view}s"] = np.array([K[1, 2]])
        arrays[f"f{view}s"] = np.array([K[0, 0], K[1, 1]])
    return arrays


def write_oanet_hdf5(
    out: str | os.PathLike,
    records: Iterable[PairRecord],
    *,
    total: int | None = None,
    attrs: dict[str, Any] | None = None,
    progress: bool = True,
    overwrite: bool = False,
    desc: str = "pairs",
    on_pair: Callable[[PairRecord, dict[str, np.ndarray]], None] | None = None,
) -> int:
    """Write ``records`` to ``out`` in the OANet layout (see module docstring), atomically.

    Args:
        out: output ``.hdf5`` path (its folder must exist).
        records: the pairs, in order (pair ``i`` gets the datasets ``"<i>"``).
        total: number of records, for the progress bar.
        attrs: extra root attributes.
        overwrite: replace an existing ``out``.
        on_pair: called with each record and the arrays written for it.
    Returns:
        the number of pairs written. Nothing is written (and ``out`` is left untouched) if an
        error occurs before the end, or if there is no record (:class:`NoPairsError`).
    """
    import h5py  # lazy: h5py (and the HDF5 library) is loaded only when a file is written

    out = _check_out(out, overwrite)
    names: list[str] = []
    with atomic_path(out) as tmp:
        with h5py.File(tmp, "w") as f:
            groups = {k: f.create_group(k) for k in OANET_KEYS}
            for i, rec in enumerate(tqdm(records, total=total, desc=desc, disable=not progress)):
                arrays = _pair_arrays(rec)
                for k, a in arrays.items():
                    groups[k].create_dataset(str(i), data=np.asarray(a, dtype=np.float32))
                names.append(rec.name)
                if on_pair is not None:
                    on_pair(rec, arrays)
            if not names:
                raise NoPairsError(f"no pairs to write to {out}")
            f.create_dataset("pair_names", data=np.array(names, dtype=object), dtype=h5py.string_dtype("utf-8"))
            f.attrs["nacnet_format"] = FORMAT_TAG
            f.attrs["num_pairs"] = len(names)
            for k, v in (attrs or {}).items():
                f.attrs[k] = v
    return len(names)


class NoPairsError(ValueError):
    """Nothing to write (every pair was skipped)."""


def _write(summary: PrepareSummary, records: Iterable[PairRecord], **kwargs: Any) -> int:
    def on_pair(rec: PairRecord, arrays: dict[str, np.ndarray]) -> None:
        ys = arrays["ys"]
        summary.matches.append(int(ys.shape[0]))
        summary.epipolar_inlier_share.append(float((ys < OANET_LABEL_THRESHOLD).mean()) if ys.size else 0.0)

    try:
        return write_oanet_hdf5(summary.out, records, on_pair=on_pair, **kwargs)
    except NoPairsError:
        reasons = "; ".join(f"{n} x {r}" for r, n in sorted(summary.skipped.items())) or "none given"
        raise NoPairsError(f"no pair could be written to {summary.out} (skipped: {reasons})") from None


def _skip(summary: PrepareSummary, reason: str) -> None:
    summary.skipped[reason] = summary.skipped.get(reason, 0) + 1


# --------------------------------------------------------------------------------------------
# image-pair folders


def prepare_from_pairs(
    folder: str | os.PathLike,
    out: str | os.PathLike,
    *,
    max_keypoints: int = DEFAULT_MAX_KEYPOINTS,
    pairs_file: str | os.PathLike | None = None,
    max_size: int | None = MAX_IMAGE_SIZE,
    cache_dir: str | os.PathLike | None = None,
    progress: bool = True,
    overwrite: bool = False,
) -> PrepareSummary:
    """OANet-layout HDF5 from an image-pair folder (``pairs.txt`` + images).

    Args:
        folder: the set folder; image paths in the pairs file are relative to it.
        out: output ``.hdf5``.
        max_keypoints: SIFT keypoints per image (lineage: 2000).
        pairs_file: another pairs file than ``folder/pairs.txt``.
        max_size: long side (px) above which images are downscaled for SIFT.
        cache_dir: feature/match cache root.
        overwrite: replace an existing ``out``.
    Returns:
        a :class:`PrepareSummary`. Pairs without any match are skipped (counted).
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"image-pair folder not found: {folder}")
    out = _check_out(out, overwrite)
    pairs = read_pairs_file(pairs_file if pairs_file is not None else folder / PAIRS_FILE, image_root=folder)
    if not pairs:
        raise ValueError(f"no pairs in {pairs_file or folder / PAIRS_FILE}")
    missing = sorted({str(p) for pr in pairs for p in (pr.path0, pr.path1) if not p.is_file()})
    if missing:
        raise FileNotFoundError(
            f"{len(missing)} image(s) named in the pairs file not found: "
            + ", ".join(missing[:3])
            + (f" (and {len(missing) - 3} more)" if len(missing) > 3 else "")
        )
    summary = PrepareSummary(out=out)

    def records() -> Iterator[PairRecord]:
        for p in pairs:
            m = match_images(p.path0, p.path1, max_keypoints, max_size=max_size, cache_dir=cache_dir)
            if m["kpts0"].shape[0] == 0:
                _skip(summary, "no matches (an image without SIFT keypoints)")
                continue
            K0, K1 = torch.from_numpy(p.K0), torch.from_numpy(p.K1)
            x = torch.cat(
                [
                    to_normalized(torch.from_numpy(m["kpts0"].astype(np.float64)), K0),
                    to_normalized(torch.from_numpy(m["kpts1"].astype(np.float64)), K1),
                ],
                dim=-1,
            ).numpy()
            yield PairRecord(
                x=x,
                R=p.R,
                t=p.t,
                ratios=m["ratios"],
                mutual=m["mutual"],
                K0=p.K0,
                K1=p.K1,
                name=f"{_rel(p.path0, folder)} {_rel(p.path1, folder)}",
            )

    summary.num_pairs = _write(
        summary,
        records(),
        total=len(pairs),
        progress=progress,
        overwrite=overwrite,
        attrs={"source": f"pairs:{folder.resolve()}", "max_keypoints": int(max_keypoints)},
        desc="prepare pairs",
    )
    return summary


def _rel(path: Path, root: Path) -> str:
    """``path`` relative to ``root`` when it lies inside it, else as given."""
    for p, r in ((Path(path), Path(root)), (Path(path).resolve(), Path(root).resolve())):
        try:
            return p.relative_to(r).as_posix()
        except ValueError:
            continue
    return str(path)


# --------------------------------------------------------------------------------------------
# COLMAP reconstructions


def prepare_from_colmap(
    model_dir: str | os.PathLike,
    image_dir: str | os.PathLike,
    out: str | os.PathLike,
    *,
    min_covisibility: int = 50,
    max_pairs_per_image: int | None = 20,
    max_keypoints: int = DEFAULT_MAX_KEYPOINTS,
    max_size: int | None = MAX_IMAGE_SIZE,
    cache_dir: str | os.PathLike | None = None,
    progress: bool = True,
    overwrite: bool = False,
) -> PrepareSummary:
    """OANet-layout HDF5 from a COLMAP reconstruction (see :mod:`nacnet.data.colmap`).

    Args:
        model_dir: COLMAP model folder (``cameras``, ``images``, ``points3D``; .bin or .txt).
        image_dir: folder the model's image names are relative to. The images must be the ones
            the model was built from (same size as the cameras; checked).
        out: output ``.hdf5``.
        min_covisibility: minimum number of 3D points seen by both images of a pair.
        max_pairs_per_image: at most this many pairs per image, the most co-visible first
            (``None``: no limit).
        max_keypoints, max_size, cache_dir, overwrite: as in :func:`prepare_from_pairs`.
    Returns:
        a :class:`PrepareSummary`. Pairs whose baseline is below 1e-6 of the median distance
        between camera centres (pure rotation: E undefined) or without any match are skipped.
    Raises:
        ImportError: pycolmap is not installed.
        FileNotFoundError / ValueError: missing folders or images, unreadable model, an image
        whose size differs from its camera, no pair reaching ``min_covisibility``.
    """
    image_dir = Path(image_dir)
    if not image_dir.is_dir():
        raise FileNotFoundError(f"image folder not found: {image_dir}")
    out = _check_out(out, overwrite)
    rec = load_reconstruction(model_dir)
    views = posed_views(rec)
    if len(views) < 2:
        raise ValueError(f"{model_dir}: the reconstruction has {len(views)} posed image(s); need at least 2")
    pairs = select_pairs(covisibility(rec, set(views)), min_covisibility, max_pairs_per_image)
    if not pairs:
        raise ValueError(
            f"{model_dir}: no image pair shares at least {min_covisibility} 3D points (lower --min-covisibility?)"
        )
    missing = sorted({views[i].name for p in pairs for i in p[:2] if not (image_dir / views[i].name).is_file()})
    if missing:
        raise FileNotFoundError(
            f"{len(missing)} image(s) of the reconstruction not found under {image_dir}: "
            + ", ".join(missing[:3])
            + (f" (and {len(missing) - 3} more)" if len(missing) > 3 else "")
        )
    centres = np.stack([-v.R.T @ v.t for v in views.values()])
    spread = np.median(np.linalg.norm(centres[:, None] - centres[None], axis=-1)[np.triu_indices(len(centres), 1)])
    min_baseline = 1e-6 * max(float(spread), 1e-12)
    summary = PrepareSummary(out=out)

    def records() -> Iterator[PairRecord]:
        for i, j, _ in pairs:
            v0, v1 = views[i], views[j]
            R, t = relative_pose(v0, v1)
            if np.linalg.norm(t) <= min_baseline:
                _skip(summary, "no baseline (pure rotation)")
                continue
            m = match_images(
                image_dir / v0.name, image_dir / v1.name, max_keypoints, max_size=max_size, cache_dir=cache_dir
            )
            for v, size in ((v0, m["image_size0"]), (v1, m["image_size1"])):
                if (int(size[0]), int(size[1])) != (int(v.camera.width), int(v.camera.height)):
                    raise ValueError(
                        f"{image_dir / v.name}: image is {int(size[0])}x{int(size[1])} px but its COLMAP "
                        f"camera is {v.camera.width}x{v.camera.height}; use the images the model "
                        "was built from"
                    )
            x = np.concatenate(
                [normalize_keypoints(v0.camera, m["kpts0"]), normalize_keypoints(v1.camera, m["kpts1"])], axis=1
            )
            ok = np.isfinite(x).all(axis=1)
            summary.dropped_matches += int((~ok).sum())
            if not ok.any():
                _skip(summary, "no matches")
                continue
            yield PairRecord(
                x=x[ok],
                R=R,
                t=t,
                ratios=m["ratios"][ok],
                mutual=m["mutual"][ok],
                K0=pinhole_K(v0.camera),
                K1=pinhole_K(v1.camera),
                name=f"{v0.name} {v1.name}",
            )

    summary.num_pairs = _write(
        summary,
        records(),
        total=len(pairs),
        progress=progress,
        overwrite=overwrite,
        attrs={"source": f"colmap:{Path(model_dir).resolve()}", "max_keypoints": int(max_keypoints)},
        desc="prepare colmap",
    )
    return summary
