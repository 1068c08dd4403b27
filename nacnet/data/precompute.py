"""Precomputed samples (``data.precompute``): every sample of a source computed once, up front.

A :class:`PrecomputedSource` holds every item of a dataset of sample dicts
(:func:`nacnet.data.sample.make_sample`), reduced to :data:`PRECOMPUTED_KEYS`, in memory as a
few packed tensors, read from / written to one disk-cache file per source. A training step
then costs no label computation (OTM, paper Sec. 4.1), SIFT-cache read or synthetic
generation, and the items are exactly the source's own items, restricted to those keys.

This is the in-memory precomputation of the trainer. "Prepare" has one meaning in nacnet:
:mod:`nacnet.data.prepare` (``nacnet prepare``) writes an OANet-layout HDF5 file.
``PreparedSource`` and the other ``PREPARED_*`` / ``prepared_*`` names are deprecated aliases
of the ``PRECOMPUTED_*`` / ``precomputed_*`` ones (:exc:`DeprecationWarning` on access).

Cache entries: ``<cache root>/train-samples/<key>.pt`` (:func:`source_key`, made from the
source's config, the content of its input files and :func:`code_digest`); the on-disk format
name (``nacnet-prepared-samples``, version 2) is kept, so existing caches stay valid.
"""

from __future__ import annotations

import hashlib
import os
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset
from tqdm.auto import tqdm

import nacnet
from nacnet.data.cache import file_digest, hash_key
from nacnet.data.image_pairs import read_pairs_file
from nacnet.io import atomic_path

# what a precomputed sample keeps: the training keys (the augmentations need no more)
PRECOMPUTED_KEYS = ("x", "x_clean", "labels", "ratios", "mutual", "E", "R", "t", "virtual")
PER_MATCH_PRECOMPUTED = ("x", "x_clean", "labels", "ratios", "mutual")
PRECOMPUTED_FORMAT = "nacnet-prepared-samples"  # the on-disk name of the format (kept: caches stay valid)
PRECOMPUTED_VERSION = 2  # 2: ratios and mutual kept (side-information models)
PRECOMPUTED_NAMESPACE = "train-samples"

# the modules a precomputed sample's content depends on (others in nacnet.data, e.g. the photo
# reconstruction or the COLMAP reader, do not change it and must not invalidate the cache)
SAMPLE_MODULES = ("data/sample.py", "data/synthetic*.py", "data/image_pairs.py", "data/matching.py", "geometry/*.py")


def code_digest() -> str:
    """Digest of the code a sample depends on (:data:`SAMPLE_MODULES`: the sample builder, the
    synthetic generator and its config / random-stream modules, the image-pair reader, the SIFT matcher and :mod:`nacnet.geometry`):
    precomputed samples of another code version are never reused."""
    pkg = Path(nacnet.__file__).resolve().parent
    h = hashlib.blake2b(digest_size=16)
    for pattern in SAMPLE_MODULES:
        for f in sorted(pkg.glob(pattern)):
            h.update(str(f.relative_to(pkg)).encode())
            h.update(f.read_bytes())
    return h.hexdigest()


def source_key(src: Mapping[str, Any], folders: Sequence[Path] = ()) -> str:
    """Cache key of a source's precomputed samples: its resolved config (the keys that change
    the samples), the content of its input files (``pairs.txt`` and the images of the
    image-pair set ``folders``, for an ``image_pairs`` source) and :func:`code_digest`."""
    keep = {
        k: v
        for k, v in src.items()
        if k not in ("weight", "cache", "cache_dir", "root", "sets", "exclude", "generator")
    }
    parts: list[Any] = [PRECOMPUTED_VERSION, code_digest(), sorted(keep.items(), key=lambda kv: kv[0])]
    if src["type"] == "image_pairs":
        for folder in folders:
            pairs = read_pairs_file(folder / "pairs.txt", image_root=folder)
            images = sorted({p.path0 for p in pairs} | {p.path1 for p in pairs})
            parts += [folder.name, file_digest(folder / "pairs.txt")] + [file_digest(f) for f in images]
    return hash_key(*parts)


class PrecomputedSource(Dataset):
    """Every item of ``dataset`` computed once, reduced to :data:`PRECOMPUTED_KEYS` (plus
    ``name``) and kept in memory as a few packed tensors; read from / written to a disk cache
    entry.

    An item is a slice of the packed tensors (copies, so a transform can never alter the
    store): exactly what ``dataset[i]`` gives, restricted to those keys.

    Args:
        dataset: the source (items are sample dicts from :func:`nacnet.data.sample.make_sample`).
        path: the cache file (``None``: no disk cache, compute in memory). A missing or
            unreadable file (or one of another format / length) is recomputed and rewritten
            atomically; a cache that cannot be written (read-only, full) is skipped.
        desc: label of the progress bar.
        progress: show a tqdm bar while computing.

    Raises:
        ValueError: an item of ``dataset`` lacks one of :data:`PRECOMPUTED_KEYS`.
    """

    def __init__(
        self, dataset: Dataset, path: str | os.PathLike | None = None, desc: str = "samples", progress: bool = True
    ) -> None:
        self.path = Path(path) if path is not None else None
        n = len(dataset)  # type: ignore[arg-type]
        store = self._load(self.path, n) if self.path is not None else None
        self.loaded = store is not None
        if store is None:
            store = self._compute(dataset, n, desc, progress)
            if self.path is not None:
                try:
                    with atomic_path(self.path, fsync=True) as tmp:
                        torch.save(store, tmp)
                except OSError:  # a read-only or full cache only costs the next run the time
                    pass
        self._store = store
        self._offsets = store["offsets"].tolist()

    @staticmethod
    def _compute(dataset: Dataset, n: int, desc: str, progress: bool) -> dict[str, Any]:
        items: list[dict[str, Any]] = []
        for i in tqdm(range(n), desc=f"precomputing {desc}", unit="pair", disable=not progress, leave=False):
            s = dataset[i]
            missing = [k for k in PRECOMPUTED_KEYS if k not in s]
            if missing:
                raise ValueError(f"{desc}: item {i} lacks key(s) {missing} (expected a sample dict)")
            items.append(s)
        counts = [int(s["x"].shape[0]) for s in items]
        offsets = torch.tensor([0] + list(np.cumsum(counts)), dtype=torch.long)
        store: dict[str, Any] = {
            "format": PRECOMPUTED_FORMAT,
            "format_version": PRECOMPUTED_VERSION,
            "names": [str(s.get("name", "")) for s in items],
            "offsets": offsets,
        }
        for k in PRECOMPUTED_KEYS:
            vals = [s[k] for s in items]
            store[k] = torch.cat(vals) if k in PER_MATCH_PRECOMPUTED else torch.stack(vals)
        return store

    @staticmethod
    def _load(path: Path, n: int) -> dict[str, Any] | None:
        if not path.is_file():
            return None
        try:
            store = torch.load(path, map_location="cpu", weights_only=True)
        except Exception:  # unreadable or cut: recompute
            return None
        ok = (
            isinstance(store, dict)
            and store.get("format") == PRECOMPUTED_FORMAT
            and store.get("format_version") == PRECOMPUTED_VERSION
            and len(store.get("names", ())) == n
            and all(k in store for k in PRECOMPUTED_KEYS + ("offsets",))
        )
        return store if ok else None

    def __len__(self) -> int:
        return len(self._store["names"])

    def __getitem__(self, i: int) -> dict[str, Any]:
        i = int(i)
        if not 0 <= i < len(self):
            raise IndexError(f"item {i} out of range for {len(self)} precomputed samples")
        a, b = self._offsets[i], self._offsets[i + 1]
        st = self._store
        out: dict[str, Any] = {"name": st["names"][i]}
        for k in PRECOMPUTED_KEYS:
            out[k] = (st[k][a:b] if k in PER_MATCH_PRECOMPUTED else st[k][i]).clone()
        return out


# deprecated names (the in-memory step was called "prepare" before it was renamed "precompute")
DEPRECATED_NAMES = {
    "PreparedSource": "PrecomputedSource",
    "PREPARED_KEYS": "PRECOMPUTED_KEYS",
    "PER_MATCH_PREPARED": "PER_MATCH_PRECOMPUTED",
    "PREPARED_FORMAT": "PRECOMPUTED_FORMAT",
    "PREPARED_VERSION": "PRECOMPUTED_VERSION",
    "PREPARED_NAMESPACE": "PRECOMPUTED_NAMESPACE",
    "prepared_path": "precomputed_path",
}


def deprecated_name(module: str, name: str, namespace: Mapping[str, Any]) -> Any:
    """The value of the new name behind the deprecated ``name`` of ``module`` (a module
    ``__getattr__``), with a :exc:`DeprecationWarning`; AttributeError for any other name."""
    new = DEPRECATED_NAMES.get(name)
    if new is None or new not in namespace:
        raise AttributeError(f"module {module!r} has no attribute {name!r}")
    warnings.warn(
        f"{module}.{name} is deprecated (the in-memory 'prepare' step is now called 'precompute'); use {new}",
        DeprecationWarning,
        stacklevel=3,
    )
    return namespace[new]


def __getattr__(name: str) -> Any:
    return deprecated_name(__name__, name, globals())
