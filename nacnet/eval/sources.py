"""Data sources of the benchmark: image-pair folders and OANet HDF5 files as indexable sets of
sample dicts (:mod:`nacnet.data.sample`), and what the estimators take from a sample.

An image-pair folder (``pairs.txt`` + images, the format of the shared development sets; a
folder whose sub-folders are such sets stands for all of them) is matched with the same SIFT-2000
nearest-neighbour matcher and cache as the training data (:class:`nacnet.data.ImagePairDataset`);
an OANet-layout HDF5 file uses its stored matches (:class:`nacnet.data.oanet_hdf5.OANetHDF5Dataset`),
see :func:`pixel_inputs` for how the classical methods get pixel coordinates there.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from nacnet.data.cache import file_digest, hash_key
from nacnet.data.image_pairs import PAIRS_FILE, ImagePairDataset, list_sets
from nacnet.data.oanet_hdf5 import OANetHDF5Dataset
from nacnet.eval import baselines
from nacnet.eval.bench_config import BenchmarkConfig, Variant

__all__ = [
    "HDF5_SUFFIXES",
    "DataSource",
    "resolve_sources",
    "pixel_inputs",
    "input_mask",
    "as_numpy",
    "sample_stats",
    "check_ratio_groups",
    "check_side_info_sources",
]

HDF5_SUFFIXES = (".h5", ".hdf5", ".hdf")


@dataclass
class DataSource:
    """One evaluated set: ``name``, its ``path``, ``kind`` (``"folder"`` or ``"hdf5"``), the
    ``dataset`` (indexable, yields sample dicts) and ``key`` (a hash of its content and the
    matching settings, for the resume store)."""

    name: str
    path: Path
    kind: str
    dataset: Any
    key: str

    def __len__(self) -> int:
        return len(self.dataset)


def resolve_sources(paths: Sequence[str | os.PathLike], config: BenchmarkConfig) -> list[DataSource]:
    """Data sources of the given paths (see the module docstring): image-pair folders (a folder with
    ``pairs.txt``, or a folder of such folders: each becomes a source) and OANet HDF5 files."""
    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    if not paths:
        raise ValueError("no data given; expected --data PATH (an image-pair folder or an HDF5 file)")
    sources: list[DataSource] = []
    for raw in paths:
        p = Path(raw).expanduser()
        if not p.exists():
            raise FileNotFoundError(f"data not found: {p}")
        if p.is_file():
            if p.suffix.lower() not in HDF5_SUFFIXES:
                raise ValueError(
                    f"{p}: expected an image-pair folder (with {PAIRS_FILE}) or an OANet HDF5 "
                    f"file ({', '.join(HDF5_SUFFIXES)})"
                )
            sources.append(_hdf5_source(p))
            continue
        sets = list_sets(p)
        if not sets:
            raise ValueError(
                f"{p}: no {PAIRS_FILE} in this folder or its sub-folders; expected an image-pair "
                "folder (see the SuperGlue pairs format in the nacnet docs, docs/data.md)"
            )
        for s in sets:
            ds = ImagePairDataset(s, max_keypoints=config.max_keypoints, cache_dir=config.cache_dir)
            key = hash_key("folder", str(s.resolve()), file_digest(s / PAIRS_FILE), config.max_keypoints, ds.max_size)
            sources.append(DataSource(ds.name, s, "folder", ds, key))
    names = [s.name for s in sources]
    for s in sources:  # two sets with the same folder name: disambiguate by the parent folder
        if names.count(s.name) > 1:
            s.name = f"{s.path.parent.name}/{s.name}"
    return sources


def _hdf5_source(path: Path) -> DataSource:
    ds = OANetHDF5Dataset(path)
    st = path.stat()
    key = hash_key("hdf5", str(path.resolve()), st.st_size, st.st_mtime_ns)
    return DataSource(path.stem, path, "hdf5", ds, key)


def as_numpy(a: Any, dtype: Any = np.float64) -> np.ndarray:
    """``a`` (tensor, array or sequence) as a numpy array of ``dtype`` (tensors: detached, on the CPU)."""
    if torch.is_tensor(a):
        a = a.detach().cpu().numpy()
    return np.asarray(a, dtype=dtype)


def pixel_inputs(
    sample: Mapping[str, Any], focal_px: float | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Pixel matches and intrinsics ``(kpts0, kpts1 (N, 2), K0, K1 (3, 3))`` of a sample, for
    the classical methods (whose thresholds are in pixels).

    Image-pair folders carry ``kpts0/1`` and ``K0/1``: returned as they are. Samples with only
    normalized ``x`` (OANet HDF5) use their ``K0/K1`` (built by
    :class:`~nacnet.data.oanet_hdf5.OANetHDF5Dataset` from ``cx1s, cy1s, f1s, ...``):
    ``kpts = K [x, 1]``, which the estimators normalize back exactly. Without intrinsics,
    ``focal_px`` (``--assume-focal``) gives ``K = diag(f, f, 1)`` and ``kpts = f x``: the
    principal point does not matter to the estimation, only the px -> normalized conversion of
    the threshold (``px / f``) does. Neither: ``ValueError``.
    """
    if all(sample.get(k) is not None for k in ("kpts0", "kpts1", "K0", "K1")):
        return as_numpy(sample["kpts0"]), as_numpy(sample["kpts1"]), as_numpy(sample["K0"]), as_numpy(sample["K1"])
    x = as_numpy(sample["x"])
    if x.ndim != 2 or x.shape[1] != 4:
        raise ValueError(f"sample {sample.get('name', '')!r}: x must be (N, 4), got {x.shape}")
    Ks = []
    for key in ("K0", "K1"):
        if sample.get(key) is not None:
            Ks.append(as_numpy(sample[key]))
        elif focal_px is not None:
            Ks.append(np.diag([float(focal_px), float(focal_px), 1.0]))
        else:
            raise ValueError(
                f"sample {sample.get('name', '')!r} has normalized matches but no intrinsics {key}: "
                "the classical methods' pixel thresholds cannot be converted; give the focal length "
                "(--assume-focal PX) or use data with intrinsics (OANet cx1s/cy1s/f1s groups)"
            )
    ones = np.ones((len(x), 1))
    k0 = (np.concatenate([x[:, :2], ones], 1) @ Ks[0].T)[:, :2]
    k1 = (np.concatenate([x[:, 2:], ones], 1) @ Ks[1].T)[:, :2]
    return k0, k1, Ks[0], Ks[1]


def input_mask(sample: Mapping[str, Any], input_: str, ratio: float) -> np.ndarray:
    """``(N,)`` bool: the matches a row with input ``input_`` (``"ratio"`` or ``"all"``) is given;
    ValueError for the ratio-test input of a sample without Lowe ratios."""
    n = int(sample["x"].shape[0])
    if input_ == "all":
        return np.ones(n, dtype=bool)
    ratios = sample.get("ratios")
    if ratios is None:
        raise ValueError(f"sample {sample.get('name', '')!r} has no Lowe ratios; use the unfiltered input")
    return baselines.ratio_filter(ratios, ratio)


def check_ratio_groups(sources: Sequence[DataSource], variants: Sequence[Variant]) -> None:
    """ValueError when an OANet HDF5 source has no ``ratios`` group but a row takes the
    ratio-test filtered input (undefined there)."""
    for src in sources:
        keys = getattr(src.dataset, "keys", None)
        if (
            src.kind == "hdf5"
            and keys is not None
            and "ratios" not in keys
            and any(v.input == "ratio" for v in variants)
        ):
            raise ValueError(
                f"{src.path}: the file has no 'ratios' group, so the ratio-test input is undefined; "
                "use --classical-input all (and --nacnet-input all)"
            )


def check_side_info_sources(sources: Sequence[DataSource], side_info: Sequence[str]) -> None:
    """ValueError when an OANet HDF5 source lacks a group that the side-information model reads
    (its samples would carry placeholder ratios 1 / mutual False instead)."""
    groups = {"ratio": "ratios", "mutual": "mutuals"}
    for src in sources:
        keys = getattr(src.dataset, "keys", None)
        if src.kind != "hdf5" or keys is None:
            continue
        missing = [groups[n] for n in side_info if groups[n] not in keys]
        if missing:
            raise ValueError(
                f"{src.path}: the nacnet model reads side information {list(side_info)}, but the file "
                f"has no {' or '.join(repr(g) for g in missing)} group; use a file with them (the "
                "OANet layout's per-pair Lowe ratios / mutual-NN flags) or a 4-channel model"
            )


def sample_stats(sample: Mapping[str, Any], ratio: float) -> dict[str, float]:
    """A sample's numbers behind the set description: matches, ratio-test matches, GT-inlier
    ratios of both inputs (None where the sample lacks ratios or labels)."""
    n = int(sample["x"].shape[0])
    out = {"num_matches": float(n)}
    keep = input_mask(sample, "ratio", ratio) if sample.get("ratios") is not None else None
    labels = as_numpy(sample["labels"], bool) if sample.get("labels") is not None else None
    out["num_ratio"] = float(keep.sum()) if keep is not None else None
    out["inlier_ratio_all"] = float(labels.mean()) if labels is not None and n else None
    out["inlier_ratio_ratio"] = (
        float(labels[keep].mean()) if labels is not None and keep is not None and keep.any() else None
    )
    return out
