"""nacnet: robust two-view geometry with NACNet (Noise-Aware Consensus Network).

Public API (imported lazily, so ``import nacnet`` is cheap):

- :class:`NACNet`: the network (``nacnet.models.nacnet``).
- :func:`load_pretrained`: shipped weights, loaded offline.
- :func:`estimate_relative_pose` / :func:`estimate_relative_pose_batch`: pixel matches and
  intrinsics in, E / R / t / inliers out.
- :func:`match_images`: SIFT nearest-neighbour matching shared by training and benchmarks.
- :mod:`nacnet.geometry`: batched, differentiable epipolar geometry.
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

_LAZY = {
    "NACNet": ("nacnet.models.nacnet", "NACNet"),
    "load_pretrained": ("nacnet.pretrained", "load_pretrained"),
    "estimate_relative_pose": ("nacnet.api", "estimate_relative_pose"),
    "estimate_relative_pose_batch": ("nacnet.api", "estimate_relative_pose_batch"),
    "match_images": ("nacnet.data.matching", "match_images"),
}

__all__ = ["__version__", *_LAZY]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        module, attr = _LAZY[name]
        value = getattr(importlib.import_module(module), attr)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'nacnet' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(list(globals()) + list(_LAZY))
