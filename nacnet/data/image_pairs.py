"""Image-pair folders: ``pairs.txt`` with ground-truth poses plus the images, matched with SIFT.

A *set folder* holds ``pairs.txt`` and the images it names (see ``../shared/data/README.md``
for the development sets). ``pairs.txt`` is SuperGlue's ``*_pairs_with_gt.txt`` format, one pair
per line, 38 whitespace-separated columns::

    path0 path1 rot0 rot1 K0(9) K1(9) T_0to1(16)

- ``path0, path1``: image paths, relative to the set folder (or absolute);
- ``rot0, rot1``: EXIF 90-degree rotation steps; only 0 is supported;
- ``K0, K1``: 3x3 intrinsics, row-major, in pixels of the stored images, OpenCV convention
  (integer coordinates at pixel centres), pinhole without distortion;
- ``T_0to1``: 4x4, row-major, camera-0 to camera-1 coordinates, X1 = R X0 + t (only the
  direction of t matters; it is normalized to unit length in the samples).

Blank lines and lines starting with ``#`` are skipped.

:class:`ImagePairDataset` yields one sample dict per pair (:func:`nacnet.data.sample.make_sample`)
from SIFT nearest-neighbour matches (:func:`nacnet.data.matching.match_images`), cached on disk.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from torch.utils.data import DataLoader, Dataset

from nacnet.data.cache import cache_root
from nacnet.data.matching import DEFAULT_MAX_KEYPOINTS, MAX_IMAGE_SIZE, extract_features, match_images
from nacnet.data.sample import make_sample

PAIRS_FILE = "pairs.txt"
NUM_COLUMNS = 38
ROTATION_TOL = 1e-3  # max |R R^T - I| and |det R - 1| accepted for T_0to1's rotation


@dataclass(frozen=True, eq=False)
class PairInfo:
    """One line of a ``pairs.txt``.

    ``path0, path1``: image paths (resolved against the image root); ``K0, K1 (3, 3)`` float64
    intrinsics in pixels; ``T_0to1 (4, 4)`` float64 with its rotation projected onto SO(3);
    ``rot0, rot1``: EXIF rotation steps (always 0); ``line``: 1-based line number in ``source``.
    """

    path0: Path
    path1: Path
    K0: np.ndarray
    K1: np.ndarray
    T_0to1: np.ndarray
    rot0: int = 0
    rot1: int = 0
    line: int = 0
    source: str = ""

    @property
    def R(self) -> np.ndarray:
        """``(3, 3)`` rotation of ``T_0to1``."""
        return self.T_0to1[:3, :3]

    @property
    def t(self) -> np.ndarray:
        """``(3,)`` translation of ``T_0to1`` (GT units, not normalized)."""
        return self.T_0to1[:3, 3]


def _check_K(K: np.ndarray, which: str) -> str | None:
    if np.abs(K[2] - np.array([0.0, 0.0, 1.0])).max() > 1e-6 or abs(K[1, 0]) > 1e-6:
        return f"{which} must be upper triangular with last row (0, 0, 1), got rows {K.tolist()}"
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        return f"{which} is singular or invalid: focal lengths must be positive, got fx={K[0, 0]}, fy={K[1, 1]}"
    return None


def _check_T(T: np.ndarray) -> tuple[str | None, np.ndarray]:
    if np.abs(T[3] - np.array([0.0, 0.0, 0.0, 1.0])).max() > 1e-6:
        return f"T_0to1's last row must be (0, 0, 0, 1), got {T[3].tolist()}", T
    R = T[:3, :3]
    orth = np.abs(R @ R.T - np.eye(3)).max()
    det = np.linalg.det(R)
    if orth > ROTATION_TOL or abs(det - 1.0) > ROTATION_TOL:
        return (
            f"T_0to1's rotation is not a rotation matrix (max |R R^T - I| = {orth:.2e}, det = {det:.6f}; "
            f"tolerance {ROTATION_TOL})"
        ), T
    norm_t = np.linalg.norm(T[:3, 3])
    if norm_t < 1e-9:
        return f"T_0to1 has zero translation (|t| = {norm_t:.1e}); the epipolar geometry is undefined", T
    U, _, Vt = np.linalg.svd(R)
    T = T.copy()
    T[:3, :3] = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    return None, T


def read_pairs_file(path: str | os.PathLike, image_root: str | os.PathLike | None = None) -> list[PairInfo]:
    """Parse a SuperGlue-format ``pairs.txt`` (see module docstring).

    Args:
        path: the pairs file.
        image_root: folder the relative image paths are resolved against (default: the folder
            of ``path``).

    Returns:
        one :class:`PairInfo` per pair line, in file order (possibly empty).

    Raises:
        FileNotFoundError: ``path`` does not exist.
        ValueError: a malformed line, naming the file, the line number and the problem (column
            count, non-numeric or non-finite value, invalid / singular K, rotation not in SO(3),
            zero translation, nonzero EXIF rotation flag).
    """
    path = Path(path)
    if path.is_dir():
        raise IsADirectoryError(f"pairs file expected, got a folder: {path}")
    if not path.is_file():
        raise FileNotFoundError(f"pairs file not found: {path}")
    root = Path(image_root) if image_root is not None else path.parent
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise ValueError(f"{path}: not a UTF-8 text file ({exc})") from exc
    pairs = []
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        where = f"{path}, line {lineno}"
        cols = line.split()
        if len(cols) != NUM_COLUMNS:
            raise ValueError(
                f"{where}: expected {NUM_COLUMNS} columns (path0 path1 rot0 rot1 K0(9) K1(9) "
                f"T_0to1(16)), got {len(cols)}"
            )
        try:
            values = np.array([float(c) for c in cols[2:]], dtype=np.float64)
        except ValueError:
            bad = next(c for c in cols[2:] if not _is_float(c))
            raise ValueError(f"{where}: non-numeric value {bad!r} in columns 3-38") from None
        if not np.isfinite(values).all():
            col = int(np.flatnonzero(~np.isfinite(values))[0]) + 3
            raise ValueError(f"{where}: non-finite value {cols[col - 1]!r} in column {col}")
        rot = values[:2]
        if np.any(rot != np.round(rot)):
            raise ValueError(f"{where}: rot0/rot1 must be integers (90-degree steps), got {cols[2]} {cols[3]}")
        if np.any(rot != 0):
            raise ValueError(
                f"{where}: nonzero EXIF rotation flags rot0={cols[2]}, rot1={cols[3]} are not "
                "supported; store upright images with matching K and T_0to1 and set them to 0"
            )
        K0 = values[2:11].reshape(3, 3)
        K1 = values[11:20].reshape(3, 3)
        T = values[20:36].reshape(4, 4)
        for K, which in ((K0, "K0"), (K1, "K1")):
            msg = _check_K(K, which)
            if msg:
                raise ValueError(f"{where}: {msg}")
        msg, T = _check_T(T)
        if msg:
            raise ValueError(f"{where}: {msg}")
        p0, p1 = Path(cols[0]), Path(cols[1])
        pairs.append(
            PairInfo(
                path0=p0 if p0.is_absolute() else root / p0,
                path1=p1 if p1.is_absolute() else root / p1,
                K0=K0.copy(),
                K1=K1.copy(),
                T_0to1=T,
                rot0=0,
                rot1=0,
                line=lineno,
                source=str(path),
            )
        )
    return pairs


def _is_float(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False


def list_sets(data_root: str | os.PathLike) -> list[Path]:
    """Set folders under ``data_root``: ``data_root`` itself if it holds a ``pairs.txt``, else its
    immediate sub-folders that do, sorted by name (possibly empty)."""
    root = Path(data_root)
    if not root.is_dir():
        raise FileNotFoundError(f"data root not found or not a folder: {root}")
    if (root / PAIRS_FILE).is_file():
        return [root]
    return sorted(p for p in root.iterdir() if p.is_dir() and (p / PAIRS_FILE).is_file())


class ImagePairDataset(Dataset):
    """Image pairs of one set folder as sample dicts (see :mod:`nacnet.data.sample`).

    Each item is ``make_sample(...)`` of the pair's SIFT nearest-neighbour matches (all of them,
    unfiltered; ``ratios`` and ``mutual`` attached) with pixel ``kpts0/1``, ``K0/1``, the GT
    ``R, t`` (unit t), labels by the paper's OTM criterion (Sec. 4.1), image sizes and
    ``name = "<set>/<image0 stem>-<image1 stem>"``. Features and matches are cached on disk, so
    later epochs only read small ``.npz`` files. Nothing unpicklable is held: safe with
    ``DataLoader(num_workers > 0)``.

    Args:
        root: the set folder.
        max_keypoints: SIFT keypoints per image.
        cache_dir: cache root (default ``$NACNET_CACHE`` or ``~/.cache/nacnet``).
        pairs: ``None`` for ``root/pairs.txt``; a path to another pairs file (image paths
            relative to ``root``); or a sequence of :class:`PairInfo`.
        max_size: long side (px) above which images are downscaled for SIFT (keypoints stay in
            original pixels).
        cache: use the disk cache.
        name: set name used in sample names (default: the folder's name).
        check_files: check at construction that every image file exists.
    """

    def __init__(
        self,
        root: str | os.PathLike,
        max_keypoints: int = DEFAULT_MAX_KEYPOINTS,
        cache_dir: str | os.PathLike | None = None,
        pairs: str | os.PathLike | Sequence[PairInfo] | None = None,
        *,
        max_size: int | None = MAX_IMAGE_SIZE,
        cache: bool = True,
        name: str | None = None,
        check_files: bool = True,
    ) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise FileNotFoundError(f"set folder not found: {self.root}")
        if pairs is None:
            self.pairs = read_pairs_file(self.root / PAIRS_FILE, image_root=self.root)
        elif isinstance(pairs, (str, os.PathLike)):
            self.pairs = read_pairs_file(pairs, image_root=self.root)
        else:
            self.pairs = list(pairs)
            if not all(isinstance(p, PairInfo) for p in self.pairs):
                raise ValueError("pairs: expected None, a pairs-file path or a sequence of PairInfo")
        if not self.pairs:
            raise ValueError(f"no pairs in {self.root if pairs is None else pairs}")
        if isinstance(max_keypoints, bool) or not isinstance(max_keypoints, (int, np.integer)) or max_keypoints < 1:
            raise ValueError(f"max_keypoints: expected a positive integer, got {max_keypoints!r}")
        self.max_keypoints = int(max_keypoints)
        self.max_size = max_size
        self.cache = bool(cache)
        self.cache_dir = cache_root(cache_dir) if cache else None
        self.name = name if name is not None else self.root.resolve().name
        if check_files:
            files = {p.path0 for p in self.pairs} | {p.path1 for p in self.pairs}
            missing = sorted(str(f) for f in files if not f.is_file())
            if missing:
                more = f" (and {len(missing) - 3} more)" if len(missing) > 3 else ""
                raise FileNotFoundError(
                    f"{len(missing)} image(s) of {self.root} not found: " + ", ".join(missing[:3]) + more
                )

    def __len__(self) -> int:
        return len(self.pairs)

    def pair_name(self, index: int) -> str:
        """``"<set>/<image0 stem>-<image1 stem>"`` of pair ``index``."""
        p = self.pairs[index]
        return f"{self.name}/{p.path0.stem}-{p.path1.stem}"

    def matches(self, index: int) -> dict[str, np.ndarray]:
        """The raw :func:`~nacnet.data.matching.match_images` result of pair ``index``."""
        p = self.pairs[index]
        return match_images(
            p.path0, p.path1, self.max_keypoints, max_size=self.max_size, cache=self.cache, cache_dir=self.cache_dir
        )

    def __getitem__(self, index: int) -> dict[str, Any]:
        if not -len(self) <= index < len(self):
            raise IndexError(f"pair index {index} out of range for {len(self)} pairs")
        index = index % len(self)
        p = self.pairs[index]
        m = self.matches(index)
        return make_sample(
            p.R,
            p.t,
            kpts0=m["kpts0"],
            kpts1=m["kpts1"],
            K0=p.K0,
            K1=p.K1,
            name=self.pair_name(index),
            ratios=m["ratios"],
            mutual=m["mutual"],
            image_size0=tuple(float(v) for v in m["image_size0"]),
            image_size1=tuple(float(v) for v in m["image_size1"]),
        )

    def precompute(self, num_workers: int = 0, progress: bool = True) -> int:
        """Fill the disk cache: SIFT features of every distinct image, then every pair's matches
        (tqdm progress). Returns the total number of matches.

        ``num_workers > 0`` uses DataLoader worker processes. (Do not call ``cv2.setNumThreads``
        inside forked workers: with OpenCV's pthreads backend it can deadlock.)
        """
        if not self.cache:
            raise ValueError("precompute needs the disk cache (cache=True)")
        if isinstance(num_workers, bool) or not isinstance(num_workers, int) or num_workers < 0:
            raise ValueError(f"num_workers: expected a non-negative integer, got {num_workers!r}")
        from tqdm import tqdm  # not tqdm.auto: its notebook variant iterates the loader twice

        images = sorted({p.path0 for p in self.pairs} | {p.path1 for p in self.pairs})
        total = 0
        for stage, desc in ((_Precompute(self, images), "SIFT features"), (_Precompute(self, None), "NN matches")):
            loader = DataLoader(stage, batch_size=None, shuffle=False, num_workers=num_workers)
            counts = [int(n) for n in tqdm(loader, total=len(stage), desc=f"{desc} {self.name}", disable=not progress)]
            total = sum(counts)
        return total


class _Precompute(Dataset):
    """Computes (and caches) the features of ``images``, or, if None, every pair's matches;
    yields only their numbers."""

    def __init__(self, ds: ImagePairDataset, images: list[Path] | None) -> None:
        self.ds, self.images = ds, images

    def __len__(self) -> int:
        return len(self.images) if self.images is not None else len(self.ds)

    def __getitem__(self, index: int) -> int:
        if self.images is not None:
            f = extract_features(
                self.images[index],
                self.ds.max_keypoints,
                max_size=self.ds.max_size,
                cache=True,
                cache_dir=self.ds.cache_dir,
            )
            return int(f["kpts"].shape[0])
        return int(self.ds.matches(index)["kpts0"].shape[0])
