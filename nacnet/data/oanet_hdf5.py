"""OANet-layout HDF5 files (the lineage's training and test data), streamed pair by pair.

Layout (OANet's ``dump_match``; also what ``nacnet prepare`` writes): one top-level **group**
per key, inside it one **dataset per pair** named ``"0"``, ``"1"``, ... ``str(n - 1)``:

==========  ==============  ===================================================================
key         shape (per      meaning
            pair)
==========  ==============  ===================================================================
``xs``      (1, N, 4)       normalized matches ``(p, q, p~, q~)`` (view 0 first), float32
``ys``      (N, 1)          squared symmetric epipolar distance of each match under the GT E
                            (normalized units); not used here (labels follow the paper's OTM rule)
``Rs``      (3, 3)          GT rotation of ``T_0to1`` (X1 = R X0 + t)
``ts``      (3, 1)          GT translation of ``T_0to1``, unit length
``ratios``  (N,)            Lowe ratio of the nearest-neighbour match (``d1 / d2``)
``mutuals`` (N,)            1.0 for mutual nearest neighbours, else 0.0
``cx1s``    (1,)            principal point x of view 0, **absolute, in pixels** of the
``cy1s``    (1,)            keypoint coordinates (OANet computes it as ``(w - 1) / 2 + c``
``cx2s``    (1,)            from calibration files whose ``c = K[0, 2]`` is an offset from the
``cy2s``    (1,)            image centre; the stored number is the principal point itself)
``f1s``     (2,)            focal lengths ``(fx, fy)`` of view 0 in pixels
``f2s``     (2,)            the same for view 1
==========  ==============  ===================================================================

Accepted variants (seen in the public dumps and code): ``xs`` as ``(N, 4)``; ``ys``,
``ratios``, ``mutuals`` as ``(N,)``, ``(N, 1)`` or ``(1, N)``; ``Rs`` with 9 and ``ts`` with 3
elements in any shape; ``cx1s``... with one element in any shape; ``f1s``/``f2s`` with one
element (``fx = fy``) or two (``(fx, fy)``), e.g. ``(2,)`` or ``(1, 2)``. Only ``xs``, ``Rs``
and ``ts`` are required. From ``cx*/cy*/f*`` the samples get ``K0``/``K1`` (no skew; for
reference, the matches are already normalized); pixel keypoints are not part of the layout.

:class:`OANetHDF5Dataset` yields the shared sample dict (:mod:`nacnet.data.sample`) per pair,
built with :func:`~nacnet.data.sample.make_sample`: labels and noise-free points as in the paper (OTM labels, Sec. 4.1) (OTM
displacement + cheirality). The OTM costs about 0.3 s per 2000-match pair on one CPU core, so
the ground truth of every pair is cached on disk (see :class:`LabelCache`) and later epochs
only read it.
"""

from __future__ import annotations

import math
import os
import sqlite3
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from nacnet.data.cache import cache_root, hash_key
from nacnet.data.sample import INLIER_THRESHOLD, make_sample

OANET_KEYS: tuple[str, ...] = (
    "xs",
    "ys",
    "Rs",
    "ts",
    "ratios",
    "mutuals",
    "cx1s",
    "cy1s",
    "cx2s",
    "cy2s",
    "f1s",
    "f2s",
)
REQUIRED_KEYS: tuple[str, ...] = ("xs", "Rs", "ts")
_INTRINSIC_KEYS = ("cx1s", "cy1s", "f1s", "cx2s", "cy2s", "f2s")
_CACHE_VERSION = 1  # bump when what is cached, or how labels are computed, changes
_CACHE_NAMESPACE = "oanet_labels"

# handles inherited across fork() are never used (nor closed) in the child: closing an sqlite
# connection that another process also holds can break its locks. They are parked here.
_INHERITED: list[Any] = []


def _h5py():
    import h5py

    return h5py


def open_hdf5(path: str | os.PathLike) -> Any:
    """Open an HDF5 file read-only with a clear error for missing, truncated or foreign files."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"HDF5 file not found: {path}")
    if not path.is_file():
        raise ValueError(f"not a file: {path}")
    h5py = _h5py()
    try:
        return h5py.File(path, "r")
    except OSError as exc:
        raise ValueError(
            f"{path}: cannot open as HDF5 ({exc}); the file is truncated (incomplete download "
            "or write) or not an HDF5 file"
        ) from None


# --------------------------------------------------------------------------------------------
# the ground-truth cache


class LabelCache:
    """On-disk cache of the OTM ground truth (paper Sec. 3.1 and 4.1) of the pairs of one HDF5 file.

    One SQLite database per source file (``<cache root>/oanet_labels/<stem>-<key>.sqlite``; the
    key hashes the file's resolved path, size and mtime, the label threshold and a format
    version, so a changed file or setting never gets stale labels). One row per pair:
    ``(idx, n, inliers, x_clean)`` with ``n`` the pair's number of stored matches, ``inliers``
    the sorted indices of its GT inliers (uint16, or uint32 when ``n > 65535``) and ``x_clean``
    their OTM-corrected coordinates ``(k, 4)`` float32; outliers' noise-free points are the
    matches themselves. Labels are computed on *all* stored matches, so ratio filtering and
    ``max_matches`` reuse the same entries.

    Cost (measured): 18 bytes per GT inlier plus 0.5-1.5 KB of SQLite page overhead per pair,
    e.g. 4.1 KB for a 2000-match pair with 200 inliers and 12.3 KB with 600: about 2.2 GB for the
    541k pairs of YFCC train at 10 % inliers (its HDF5 file is 33 GB).

    Each row is written in its own transaction (atomic: an interrupted run never leaves a
    partial entry); several DataLoader workers may read and write at once (SQLite's file
    locking, WAL journal). Each process opens its own connection lazily. Put the cache on a
    local disk: SQLite locking is unreliable on some network file systems. Any SQLite error
    turns the cache off for the process with one warning (labels are then recomputed).
    """

    def __init__(self, path: Path, meta: dict[str, str]) -> None:
        self.path = Path(path)
        self.meta = dict(meta)
        self._conn: sqlite3.Connection | None = None
        self._pid: int | None = None
        self._disabled = False

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_conn"], state["_pid"] = None, None
        return state

    def _disable(self, exc: BaseException) -> None:
        if not self._disabled:
            warnings.warn(
                f"label cache {self.path} disabled in process {os.getpid()} ({exc}); ground truth "
                "will be recomputed. Delete the file if it is corrupt.",
                RuntimeWarning,
                stacklevel=3,
            )
        self._disabled = True
        self._conn = None

    def _connection(self) -> sqlite3.Connection | None:
        if self._disabled:
            return None
        if self._conn is not None and self._pid == os.getpid():
            return self._conn
        if self._conn is not None:  # inherited over fork: park it, never touch it here
            _INHERITED.append(self._conn)
            self._conn = None
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            conn = sqlite3.connect(str(self.path), timeout=120.0, isolation_level=None, check_same_thread=False)
            conn.execute("PRAGMA busy_timeout=120000")
            conn.execute("PRAGMA journal_mode=WAL")
            conn.execute("PRAGMA synchronous=NORMAL")
            conn.execute("CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL)")
            conn.execute(
                "CREATE TABLE IF NOT EXISTS pairs (idx INTEGER PRIMARY KEY, n INTEGER NOT NULL, "
                "inliers BLOB NOT NULL, x_clean BLOB NOT NULL)"
            )
            conn.executemany("INSERT OR IGNORE INTO meta VALUES (?, ?)", sorted(self.meta.items()))
        except (sqlite3.Error, OSError) as exc:
            self._disable(exc)
            return None
        self._conn, self._pid = conn, os.getpid()
        return conn

    @staticmethod
    def _index_dtype(n: int) -> np.dtype:
        return np.dtype("<u2") if n <= 0xFFFF else np.dtype("<u4")

    def get(self, index: int, n: int) -> tuple[np.ndarray, np.ndarray] | None:
        """``(inlier indices (k,) int64, corrected inliers (k, 4) float32)`` of pair ``index``
        with ``n`` stored matches, or ``None`` when missing or unusable."""
        conn = self._connection()
        if conn is None:
            return None
        try:
            row = conn.execute("SELECT n, inliers, x_clean FROM pairs WHERE idx = ?", (int(index),)).fetchone()
        except sqlite3.Error as exc:
            self._disable(exc)
            return None
        if row is None or row[0] != n:
            return None
        dt = self._index_dtype(n)
        blob_i, blob_x = bytes(row[1]), bytes(row[2])
        if len(blob_i) % dt.itemsize or len(blob_x) != (len(blob_i) // dt.itemsize) * 16:
            return None
        idx = np.frombuffer(blob_i, dtype=dt).astype(np.int64)
        if idx.size and (idx[-1] >= n or np.any(np.diff(idx) <= 0)):
            return None
        return idx, np.frombuffer(blob_x, dtype="<f4").reshape(-1, 4).astype(np.float32)

    def put(self, index: int, n: int, inliers: np.ndarray, x_clean: np.ndarray) -> None:
        """Store pair ``index``: sorted inlier indices ``(k,)`` and their corrected coordinates
        ``(k, 4)``."""
        conn = self._connection()
        if conn is None:
            return
        blob_i = np.ascontiguousarray(inliers, dtype=self._index_dtype(n)).tobytes()
        blob_x = np.ascontiguousarray(x_clean, dtype="<f4").tobytes()
        try:
            conn.execute("INSERT OR REPLACE INTO pairs VALUES (?, ?, ?, ?)", (int(index), int(n), blob_i, blob_x))
        except sqlite3.Error as exc:
            self._disable(exc)

    def count(self) -> int:
        """Number of cached pairs (0 when the cache is unusable)."""
        conn = self._connection()
        if conn is None:
            return 0
        try:
            return int(conn.execute("SELECT COUNT(*) FROM pairs").fetchone()[0])
        except sqlite3.Error as exc:
            self._disable(exc)
            return 0

    def close(self) -> None:
        if self._conn is not None and self._pid == os.getpid():
            try:
                self._conn.close()
            except sqlite3.Error:
                pass
        self._conn, self._pid = None, None


# --------------------------------------------------------------------------------------------
# the dataset


def _positive_int_or_none(v: Any, name: str) -> int | None:
    if v is None:
        return None
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
        raise ValueError(f"{name}: expected a positive integer or None, got {v!r}")
    return int(v)


class OANetHDF5Dataset(Dataset):
    """Pairs of an OANet-layout HDF5 file as sample dicts (see module docstring).

    Item ``i`` is ``make_sample(R, t, x=..., ratios=..., mutual=..., K0=..., K1=...,
    name=f"{stem}/{i}")`` of the datasets ``"<i>"``, after optional filtering: matches with
    ``ratios < ratio_threshold`` (OANet's ratio test), mutual nearest neighbours only
    (``mutual_only``), then the first ``max_matches`` of those (stored order). Filtering may
    leave a pair with 0 matches. ``image_size0/1`` are ``(0, 0)`` (not in the layout).

    The file is never read whole: ``__init__`` opens it once to check the groups and count the
    pairs and closes it; each process (DataLoader worker) then opens its own read-only handle on
    first access (the handle is dropped when pickled and reopened after a fork), and an item
    reads only its own datasets. Labels come from the on-disk :class:`LabelCache`
    (``cache=False``: always recomputed); :meth:`precompute` fills it in parallel.

    Args:
        path: the ``.hdf5`` file.
        ratio_threshold: keep matches with ``ratio < ratio_threshold`` (e.g. 0.8); ``None``: all.
        max_matches: keep at most this many matches per pair (after filtering).
        cache_dir: cache root (default ``$NACNET_CACHE`` or ``~/.cache/nacnet``).
        mutual_only: keep mutual nearest neighbours only.
        threshold: label threshold in normalized units (3e-3, paper Sec. 4.6).
        cache: use the on-disk ground-truth cache.
        name: prefix of the sample names (default: the file's stem, e.g. ``yfcc-sift-2000-train``).

    Raises:
        FileNotFoundError: ``path`` does not exist.
        ValueError: not an HDF5 file or truncated, a required group missing, groups with
            different pair counts, no pairs, ``ratios``/``mutuals`` missing while filtering on
            them, bad arguments. Items raise ``ValueError`` naming the file, key and pair for a
            missing or unreadable dataset or a wrong shape.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        ratio_threshold: float | None = None,
        max_matches: int | None = None,
        cache_dir: str | os.PathLike | None = None,
        *,
        mutual_only: bool = False,
        threshold: float = INLIER_THRESHOLD,
        cache: bool = True,
        name: str | None = None,
    ) -> None:
        self.path = Path(path)
        if ratio_threshold is not None:
            if (
                isinstance(ratio_threshold, bool)
                or not isinstance(ratio_threshold, (int, float))
                or not math.isfinite(ratio_threshold)
                or ratio_threshold <= 0
            ):
                raise ValueError(
                    f"ratio_threshold: expected a positive number (e.g. 0.8) or None, got {ratio_threshold!r}"
                )
            ratio_threshold = float(ratio_threshold)
        if isinstance(threshold, bool) or not isinstance(threshold, (int, float)) or not threshold > 0:
            raise ValueError(f"threshold: expected a positive label threshold in normalized units, got {threshold!r}")
        self.ratio_threshold = ratio_threshold
        self.max_matches = _positive_int_or_none(max_matches, "max_matches")
        self.mutual_only = bool(mutual_only)
        self.threshold = float(threshold)
        self.name = name if name is not None else self.path.stem
        with open_hdf5(self.path) as f:
            self._keys = self._check_layout(f)
        self._h5: Any = None
        self._groups: dict[str, Any] = {}
        self._pid: int | None = None
        self.label_cache: LabelCache | None = None
        if cache:
            st = self.path.stat()
            resolved = str(self.path.resolve())
            key = hash_key("oanet-labels", _CACHE_VERSION, resolved, st.st_size, st.st_mtime_ns, self.threshold)
            meta = {
                "source": resolved,
                "size": str(st.st_size),
                "mtime_ns": str(st.st_mtime_ns),
                "threshold": repr(self.threshold),
                "version": str(_CACHE_VERSION),
                "num_pairs": str(len(self)),
            }
            self.label_cache = LabelCache(
                cache_root(cache_dir) / _CACHE_NAMESPACE / f"{self.path.stem}-{key}.sqlite", meta
            )

    # -- layout ---------------------------------------------------------------------------

    def _check_layout(self, f: Any) -> frozenset[str]:
        h5py = _h5py()
        present = set()
        for k in OANET_KEYS:
            if k in f:
                if not isinstance(f[k], h5py.Group):
                    raise ValueError(
                        f"{self.path}: '{k}' must be a group of per-pair datasets (OANet layout), "
                        f"found a {type(f[k]).__name__}"
                    )
                present.add(k)
        missing = [k for k in REQUIRED_KEYS if k not in present]
        if missing:
            raise ValueError(
                f"{self.path}: missing group(s) {missing}; an OANet-layout file has top-level groups "
                f"{list(OANET_KEYS)} (at least {list(REQUIRED_KEYS)}), found {sorted(f.keys())}"
            )
        n = len(f["xs"])
        if n == 0:
            raise ValueError(f"{self.path}: group 'xs' holds no pairs")
        for k in sorted(present):
            if len(f[k]) != n:
                raise ValueError(
                    f"{self.path}: group '{k}' holds {len(f[k])} pairs but 'xs' holds {n}; "
                    "every group needs one dataset per pair (truncated or inconsistent file)"
                )
        if self.ratio_threshold is not None and "ratios" not in present:
            raise ValueError(
                f"{self.path}: ratio_threshold={self.ratio_threshold} needs the 'ratios' group, which the file lacks"
            )
        if self.mutual_only and "mutuals" not in present:
            raise ValueError(f"{self.path}: mutual_only=True needs the 'mutuals' group, which the file lacks")
        self._len = n
        return frozenset(present)

    @property
    def keys(self) -> frozenset[str]:
        """The OANet groups present in the file."""
        return self._keys

    def __len__(self) -> int:
        return self._len

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_h5"], state["_groups"], state["_pid"] = None, {}, None
        return state

    def _file(self) -> Any:
        if self._h5 is None or self._pid != os.getpid():
            if self._h5 is not None:
                _INHERITED.append(self._h5)  # the parent's handle: leave it alone
            self._h5 = open_hdf5(self.path)
            self._groups = {k: self._h5[k] for k in self._keys}
            self._pid = os.getpid()
        return self._h5

    def close(self) -> None:
        """Close this process's file handle and cache connection (reopened on next access)."""
        if self._h5 is not None and self._pid == os.getpid():
            self._h5.close()
        self._h5, self._groups, self._pid = None, {}, None
        if self.label_cache is not None:
            self.label_cache.close()

    def __enter__(self) -> OANetHDF5Dataset:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # -- reading one pair -----------------------------------------------------------------

    def _read(self, key: str, index: int) -> np.ndarray:
        self._file()
        where = f"{self.path}: '{key}/{index}'"
        try:
            ds = self._groups[key][str(index)]
        except KeyError:
            raise ValueError(
                f"{self.path}: group '{key}' has no dataset '{index}' (every group must hold "
                f"datasets '0'..'{len(self) - 1}', one per pair)"
            ) from None
        except (OSError, RuntimeError) as exc:
            raise ValueError(f"{where}: cannot read ({exc}); the file may be truncated or corrupt") from None
        if not isinstance(ds, _h5py().Dataset):
            raise ValueError(f"{where}: expected a dataset, found a {type(ds).__name__}")
        try:
            a = np.asarray(ds[()])
        except (OSError, RuntimeError, TypeError) as exc:
            raise ValueError(f"{where}: cannot read ({exc}); the file may be truncated or corrupt") from None
        if not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer) or a.dtype == np.bool_):
            raise ValueError(f"{where}: expected numbers, got dtype {a.dtype}")
        return a

    def _vector(self, key: str, index: int, n: int) -> np.ndarray:
        a = self._read(key, index)
        if a.size != n or sum(d != 1 for d in a.shape) > 1:
            raise ValueError(
                f"{self.path}: '{key}/{index}' has shape {a.shape}; expected ({n},), ({n}, 1) "
                f"or (1, {n}) for the pair's {n} matches"
            )
        return a.reshape(n)

    def read_pair(self, index: int) -> dict[str, Any]:
        """The stored data of pair ``index``, validated: ``x (N, 4)`` float32, ``R (3, 3)``,
        ``t (3,)`` float64, ``ratios (N,)`` float32 / ``mutual (N,)`` bool (``None`` when the
        file lacks them), ``K0``/``K1 (3, 3)`` float64 (``None`` without intrinsics)."""
        index = self._check_index(index)
        p = f"{self.path}: "
        xs = self._read("xs", index)
        if xs.ndim == 3 and xs.shape[0] == 1 and xs.shape[2] == 4:
            xs = xs[0]
        if xs.ndim != 2 or xs.shape[1] != 4:
            raise ValueError(f"{p}'xs/{index}' has shape {xs.shape}; expected (1, N, 4) normalized matches")
        x = np.ascontiguousarray(xs, dtype=np.float32)
        if not np.isfinite(x).all():
            raise ValueError(f"{p}'xs/{index}' holds non-finite values")
        n = x.shape[0]
        R = self._read("Rs", index)
        if R.size != 9:
            raise ValueError(f"{p}'Rs/{index}' has shape {R.shape}; expected (3, 3)")
        t = self._read("ts", index)
        if t.size != 3:
            raise ValueError(f"{p}'ts/{index}' has shape {t.shape}; expected (3, 1)")
        R, t = R.reshape(3, 3).astype(np.float64), t.reshape(3).astype(np.float64)
        if not (np.isfinite(R).all() and np.isfinite(t).all()):
            raise ValueError(f"{p}'Rs/{index}' or 'ts/{index}' holds non-finite values")
        if not np.linalg.norm(t) > 0:
            raise ValueError(f"{p}'ts/{index}' is zero; the epipolar geometry of the pair is undefined")
        out: dict[str, Any] = {"x": x, "R": R, "t": t, "ratios": None, "mutual": None, "K0": None, "K1": None}
        if "ratios" in self._keys:
            r = self._vector("ratios", index, n).astype(np.float32)
            if not np.isfinite(r).all():
                raise ValueError(f"{p}'ratios/{index}' holds non-finite values")
            out["ratios"] = r
        if "mutuals" in self._keys:
            out["mutual"] = self._vector("mutuals", index, n).astype(np.float64) > 0.5
        if all(k in self._keys for k in _INTRINSIC_KEYS):
            for view, (kx, ky, kf) in enumerate((("cx1s", "cy1s", "f1s"), ("cx2s", "cy2s", "f2s"))):
                vals = []
                for k in (kx, ky):
                    a = self._read(k, index)
                    if a.size != 1:
                        raise ValueError(f"{p}'{k}/{index}' has shape {a.shape}; expected (1,): the principal point")
                    vals.append(float(a.reshape(-1)[0]))
                f = self._read(kf, index).astype(np.float64).reshape(-1)
                if f.size not in (1, 2):
                    raise ValueError(f"{p}'{kf}/{index}' has {f.size} values; expected (fx, fy) or one focal length")
                fx, fy = (f[0], f[0]) if f.size == 1 else (f[0], f[1])
                if not (np.isfinite(vals).all() and fx > 0 and fy > 0 and np.isfinite([fx, fy]).all()):
                    raise ValueError(
                        f"{p}pair {index}: invalid intrinsics of view {view} (cx, cy, fx, fy) = "
                        f"({vals[0]}, {vals[1]}, {fx}, {fy}); focal lengths must be positive"
                    )
                out[f"K{view}"] = np.array([[fx, 0.0, vals[0]], [0.0, fy, vals[1]], [0.0, 0.0, 1.0]])
        return out

    def _check_index(self, index: Any) -> int:
        if isinstance(index, bool) or not isinstance(index, (int, np.integer)):
            raise TypeError(f"pair index must be an integer, got {type(index).__name__}")
        if not -len(self) <= index < len(self):
            raise IndexError(f"pair index {index} out of range for {len(self)} pairs in {self.path}")
        return int(index) % len(self)

    # -- ground truth ---------------------------------------------------------------------

    def _ground_truth(self, index: int, pair: dict[str, Any]) -> tuple[np.ndarray, np.ndarray, bool]:
        """``(labels (N,) bool, x_clean (N, 4) float32, computed)`` on all stored matches."""
        x = pair["x"]
        n = x.shape[0]
        if self.label_cache is not None:
            hit = self.label_cache.get(index, n)
            if hit is not None:
                idx, xc_in = hit
                labels = np.zeros(n, dtype=bool)
                labels[idx] = True
                x_clean = x.copy()
                x_clean[idx] = xc_in
                return labels, x_clean, False
        try:
            s = make_sample(pair["R"], pair["t"], x=x, threshold=self.threshold)
        except ValueError as exc:
            raise ValueError(f"{self.path}: pair {index}: {exc}") from None
        labels = s["labels"].numpy()
        x_clean = s["x_clean"].numpy()
        if self.label_cache is not None:
            idx = np.flatnonzero(labels)
            self.label_cache.put(index, n, idx, x_clean[idx])
        return labels, x_clean, True

    def ground_truth(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        """OTM labels (paper Sec. 4.1) ``(N,)`` bool and noise-free matches ``(N, 4)`` float32 of *all* stored
        matches of pair ``index`` (unfiltered), from the cache when present."""
        index = self._check_index(index)
        labels, x_clean, _ = self._ground_truth(index, self.read_pair(index))
        return labels, x_clean

    def __getitem__(self, index: int) -> dict[str, Any]:
        index = self._check_index(index)
        pair = self.read_pair(index)
        labels, x_clean, _ = self._ground_truth(index, pair)
        x = pair["x"]
        n = x.shape[0]
        keep = np.ones(n, dtype=bool)
        if self.ratio_threshold is not None:
            keep &= pair["ratios"] < self.ratio_threshold
        if self.mutual_only:
            keep &= pair["mutual"]
        sel = np.flatnonzero(keep)
        if self.max_matches is not None:
            sel = sel[: self.max_matches]
        ratios = pair["ratios"] if pair["ratios"] is not None else np.ones(n, np.float32)
        mutual = pair["mutual"] if pair["mutual"] is not None else np.zeros(n, bool)
        try:
            # per-pair fields (E, virtual, K, ...) from make_sample; the per-match ground truth,
            # which is independent per match, comes from the cache
            sample = make_sample(
                pair["R"],
                pair["t"],
                x=np.zeros((0, 4)),
                K0=pair["K0"],
                K1=pair["K1"],
                name=f"{self.name}/{index}",
                threshold=self.threshold,
            )
        except ValueError as exc:
            raise ValueError(f"{self.path}: pair {index}: {exc}") from None
        sample.update(
            x=torch.from_numpy(np.ascontiguousarray(x[sel])),
            labels=torch.from_numpy(np.ascontiguousarray(labels[sel])),
            x_clean=torch.from_numpy(np.ascontiguousarray(x_clean[sel])),
            ratios=torch.from_numpy(np.ascontiguousarray(ratios[sel], dtype=np.float32)),
            mutual=torch.from_numpy(np.ascontiguousarray(mutual[sel], dtype=bool)),
        )
        return sample

    def precompute(self, num_workers: int = 0, progress: bool = True) -> int:
        """Fill the ground-truth cache for every pair (tqdm progress), in ``num_workers``
        DataLoader worker processes. Returns the number of pairs computed (not already cached)."""
        if self.label_cache is None:
            raise ValueError("precompute needs the ground-truth cache (cache=True)")
        if isinstance(num_workers, bool) or not isinstance(num_workers, int) or num_workers < 0:
            raise ValueError(f"num_workers: expected a non-negative integer, got {num_workers!r}")
        from tqdm import (
            tqdm,  # not tqdm.auto: its asyncio class calls iter() in __init__, which starts a DataLoader twice
        )

        self.close()  # no open handles in the parent when workers fork
        loader = DataLoader(_GroundTruthJob(self), batch_size=None, shuffle=False, num_workers=num_workers)
        computed = sum(int(c) for c in tqdm(loader, total=len(self), desc=f"labels {self.name}", disable=not progress))
        return computed


class _GroundTruthJob(Dataset):
    """Computes (and caches) pair ``i``'s ground truth; yields 1 if computed, 0 if cached."""

    def __init__(self, ds: OANetHDF5Dataset) -> None:
        self.ds = ds

    def __len__(self) -> int:
        return len(self.ds)

    def __getitem__(self, index: int) -> int:
        return int(self.ds._ground_truth(index, self.ds.read_pair(index))[2])
