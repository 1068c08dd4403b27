"""A small on-disk cache of ``.npz`` files, written atomically.

The cache root is, in order: the ``cache_dir`` argument, the environment variable
``NACNET_CACHE``, ``~/.cache/nacnet``. Entries are addressed by a hex key (a hash of everything
the cached value depends on) inside a namespace folder, e.g.
``<root>/sift/features/3f/3f9a....npz``. Writes go to a temporary file in the same folder and are
moved into place with :func:`os.replace`, so concurrent writers (DataLoader workers) and
interrupted runs never leave a partial entry; an unreadable entry is treated as a miss.
"""

from __future__ import annotations

import hashlib
import os
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from nacnet.io import atomic_path

CACHE_ENV = "NACNET_CACHE"


def cache_root(cache_dir: str | os.PathLike[str] | None = None) -> Path:
    """The cache root folder: ``cache_dir``, else ``$NACNET_CACHE``, else ``~/.cache/nacnet``."""
    if cache_dir is not None:
        return Path(cache_dir).expanduser()
    env = os.environ.get(CACHE_ENV)
    if env:
        return Path(env).expanduser()
    return Path.home() / ".cache" / "nacnet"


def hash_key(*parts: Any) -> str:
    """A stable hex key (BLAKE2b, 32 hex digits) from strings, numbers and bytes."""
    h = hashlib.blake2b(digest_size=16)
    for p in parts:
        b = p if isinstance(p, (bytes, bytearray, memoryview)) else repr(p).encode()
        h.update(len(b).to_bytes(8, "little"))
        h.update(b)
    return h.hexdigest()


def file_digest(path: str | os.PathLike[str]) -> str:
    """BLAKE2b digest (32 hex digits) of a file's content."""
    h = hashlib.blake2b(digest_size=16)
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def entry_path(root: Path, namespace: str, key: str) -> Path:
    """Where the entry ``key`` of ``namespace`` lives (two-level fan-out by key prefix)."""
    return root / namespace / key[:2] / f"{key}.npz"


def load_npz(path: Path) -> dict[str, np.ndarray] | None:
    """Read a cache entry; ``None`` if it is missing or unreadable (then it is recomputed)."""
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile):
        return None


def save_npz(path: Path, arrays: Mapping[str, np.ndarray]) -> None:
    """Write ``arrays`` to ``path`` atomically (temp file in the same folder + ``os.replace``)."""
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.savez(f, **{k: np.asarray(v) for k, v in arrays.items()})
