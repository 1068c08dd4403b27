"""The benchmark's resume store: each (set, row)'s per-pair records in an append-only JSONL file.

Every pair's record is appended to ``<out>/pairs/<set>-<set key>/<row>-<row key>.jsonl`` as soon
as it is computed (:func:`store_path`; the row key, :func:`variant_key`, hashes every setting that
changes the result), so an interrupted benchmark continues where it stopped. The file is written
by appending one flushed line per record (a rename per record would rewrite the whole file): a
line cut by an interruption is skipped on reading and ended before the next append. The run's
results files (``results.json`` / ``.md``, ``curves.png``) are written atomically
(:mod:`nacnet.io`).
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path
from typing import Any

import cv2
import torch

from nacnet import __version__
from nacnet.data.cache import hash_key
from nacnet.eval import report as rep
from nacnet.eval.bench_config import NETWORK_METHODS, BenchmarkConfig, Variant
from nacnet.hybrid import HybridOptions

__all__ = ["RESULTS_VERSION", "PairStore", "variant_key", "store_path"]

RESULTS_VERSION = 2  # bump when a record's content or its computation changes


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", text).strip("_") or "set"


class PairStore:
    """Append-only JSONL of one (set, variant)'s per-pair records, keyed by pair index.

    ``records`` holds the records read back (``resume=True``) and those added since; ``resume=False``
    starts the file afresh. Non-finite floats are written as null.
    """

    def __init__(self, path: Path, resume: bool) -> None:
        self.path = path
        self.records: dict[int, dict[str, Any]] = {}
        path.parent.mkdir(parents=True, exist_ok=True)
        if resume and path.exists():
            with open(path, encoding="utf-8") as f:
                for line in f:
                    try:
                        item = json.loads(line)
                        self.records[int(item["index"])] = item["record"]
                    except (ValueError, KeyError, TypeError):
                        continue  # a line cut by an interruption
        mode = "a" if resume else "w"
        self._f = open(path, mode, encoding="utf-8")
        if mode == "a" and self._f.tell() > 0:
            with open(path, "rb") as f:
                f.seek(-1, os.SEEK_END)
                if f.read(1) != b"\n":  # an interrupted write: end that line first
                    self._f.write("\n")

    def add(self, index: int, record: dict[str, Any]) -> None:
        self.records[index] = record
        self._f.write(json.dumps(rep.finite({"index": index, "record": record})) + "\n")
        self._f.flush()

    def close(self) -> None:
        self._f.close()


def store_path(out: Path, set_name: str, set_key: str, label: str, key: str) -> Path:
    """Where the records of row ``label`` (row key ``key``) on set ``set_name`` (content key
    ``set_key``) live under the output folder ``out``."""
    return out / "pairs" / f"{_slug(set_name)}-{set_key[:12]}" / f"{_slug(label)}-{key}.jsonl"


def variant_key(variant: Variant, config: BenchmarkConfig, weights_digest: str | None, precision: str = "fp32") -> str:
    """16 hex digits hashing everything that changes a row's records: :data:`RESULTS_VERSION`,
    the versions of nacnet / OpenCV (and PoseLib, torch where used), the method, its input,
    threshold, seed and solver settings, and for the network rows the weights digest, device,
    threads, precision and compilation."""
    parts: list[Any] = [
        RESULTS_VERSION,
        __version__,
        cv2.__version__,
        variant.method,
        variant.input,
        variant.threshold_px,
        config.seed,
    ]
    if variant.input == "ratio":
        parts.append(config.ratio)
    if variant.method == "poselib":
        import poselib  # lazy: poselib is optional (only its rows need it)

        parts += [getattr(poselib, "__version__", ""), config.poselib_max_iters]
    elif variant.method == "nacnet+poselib":
        import poselib  # lazy: poselib is optional (only its rows need it)

        parts += [getattr(poselib, "__version__", ""), repr(HybridOptions())]
    else:
        parts += [config.opencv_max_iters, config.opencv_prob]
    if variant.method in NETWORK_METHODS:
        parts += [weights_digest, config.device, torch.__version__, config.torch_threads]
        if precision != "fp32":  # (fp32 records keep the keys they had before precision existed)
            parts.append(precision)
        if config.compile:
            parts.append("compiled")
    return hash_key(*parts)[:16]
