"""Which config changes a resumed run accepts (``nacnet train --resume``).

A run resumes only with the config of its checkpoint (``last.pt``), up to the keys of
:data:`RESUME_MUTABLE` (they do not change the result) and keys that a later nacnet version
added to the schema and that have their default value (:func:`new_key_at_default`), so a long
run survives upgrades of the code between its pieces.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from nacnet.config import DEFAULT_CONFIG, SOURCE_SCHEMAS, diff_configs

# config keys that may differ between a run and its resumption (they do not change the result)
RESUME_MUTABLE = (
    "train.steps",
    "train.val_every",
    "train.log_every",
    "train.checkpoint_every",
    "train.progress",
    "train.tensorboard",
    "train.num_workers",
    "train.out_dir",
    "train.device",
    "train.threads",
    "train.precision",
    "train.compile",
    "data.precompute",
    "data.precompute_cache_dir",
    "data.prepare",  # the deprecated names of the two keys above, in the configs of older runs
    "data.prepare_cache_dir",
    "train.snapshots",
)
# (train.threads changes only the floating-point summation order; data.precompute gives the same
# samples, computed up front; train.precision changes the rounding of the forward pass, and the
# weights and optimizer state are float32 in both, so a run may switch at a resume)

_MISSING = object()


def _lookup(conf: Mapping[str, Any], dotted: str) -> Any:
    node: Any = conf
    for part in dotted.split("."):
        if not isinstance(node, Mapping) or part not in node:
            return _MISSING
        node = node[part]
    return node


def new_key_at_default(old: Mapping[str, Any], new: Mapping[str, Any], key: str) -> bool:
    """True when ``key`` did not exist in the config of the run being resumed (a key added to the
    schema by a later nacnet version) and has its default value now: it cannot change the result,
    so a long run survives upgrades of the code between its pieces."""
    if _lookup(old, key) is not _MISSING:
        return False
    default = _lookup(DEFAULT_CONFIG, key)
    parts = key.split(".")
    if (
        default is _MISSING
        and len(parts) == 5
        and parts[:3] in (["data", "train", "sources"], ["data", "val", "sources"])
    ):
        # a key added to a data source's schema (e.g. a synthetic source's generator): the
        # source existed, with the same type, in the old run
        src_key = ".".join(parts[:4])
        kind = _lookup(new, src_key + ".type")
        if _lookup(old, src_key + ".type") == kind and kind in SOURCE_SCHEMAS:
            default = SOURCE_SCHEMAS[kind].get(parts[4], _MISSING)
    return default is not _MISSING and _lookup(new, key) == default


def check_resumable(saved: Mapping[str, Any], conf: Mapping[str, Any], last_path: Path) -> None:
    """Raise ValueError when the resolved ``conf`` differs from ``saved`` (the config of the
    checkpoint ``last_path``) in a key that changes the result, naming the keys."""
    diff = [k for k in diff_configs(saved, conf) if k not in RESUME_MUTABLE and not new_key_at_default(saved, conf, k)]
    if diff:
        raise ValueError(
            f"--resume: the config differs from the one of {last_path} in {diff}; "
            "resume with the same config (or start a new run folder)"
        )
