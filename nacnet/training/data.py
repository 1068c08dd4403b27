"""Deprecated home of the training data code: re-exports of :mod:`nacnet.data.sources` (the
source mix, loaders, validation batches) and :mod:`nacnet.data.precompute` (precomputed
samples), so that old imports keep working.

The names of the in-memory step from before its rename to "precompute" (``PreparedSource``,
``prepared_path``, ``PREPARED_KEYS``, ...) still resolve here, with a
:exc:`DeprecationWarning` (:data:`nacnet.data.precompute.DEPRECATED_NAMES`).
"""

from __future__ import annotations

from typing import Any

from nacnet.data.precompute import (
    PER_MATCH_PRECOMPUTED,
    PRECOMPUTED_FORMAT,
    PRECOMPUTED_KEYS,
    PRECOMPUTED_NAMESPACE,
    PRECOMPUTED_VERSION,
    SAMPLE_MODULES,
    PrecomputedSource,
    code_digest,
    deprecated_name,
)
from nacnet.data.sources import (
    DEFERRED,
    TRAIN_KEYS,
    DeferredSynthetic,
    MemoryCache,
    TrainTransform,
    _sets_of,
    build_augment,
    build_source,
    build_train_dataset,
    build_train_loader,
    build_val_batches,
    complete_batch,
    deferred_streams,
    merge_batches,
    mix_collate,
    precomputed_path,
)

__all__ = [
    "DEFERRED",
    "PER_MATCH_PRECOMPUTED",
    "PRECOMPUTED_FORMAT",
    "PRECOMPUTED_KEYS",
    "PRECOMPUTED_NAMESPACE",
    "PRECOMPUTED_VERSION",
    "SAMPLE_MODULES",
    "TRAIN_KEYS",
    "DeferredSynthetic",
    "MemoryCache",
    "PrecomputedSource",
    "TrainTransform",
    "_sets_of",
    "build_augment",
    "build_source",
    "build_train_dataset",
    "build_train_loader",
    "build_val_batches",
    "code_digest",
    "complete_batch",
    "deferred_streams",
    "merge_batches",
    "mix_collate",
    "precomputed_path",
]


def __getattr__(name: str) -> Any:
    return deprecated_name(__name__, name, globals())
