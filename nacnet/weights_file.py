"""The nacnet weights-file format and its writer (used by :mod:`nacnet.pretrained` and :mod:`nacnet.official`).

A weights file is a ``torch.save``'d dict, loaded with ``weights_only=True`` (no code runs):
``format`` (:data:`FORMAT`), ``format_version`` (:data:`FORMAT_VERSION`), ``model_conf`` (the
:class:`nacnet.NACNet` config), ``state_dict`` and ``meta`` (plain data). Reading and loading are in
:mod:`nacnet.pretrained` (:func:`nacnet.pretrained.read_weights`, :func:`nacnet.pretrained.load_pretrained`).
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Any

import torch

from nacnet.io import atomic_path
from nacnet.models.nacnet import NACNet

FORMAT = "nacnet-weights"
FORMAT_VERSION = 1


def _plain(obj: Any, where: str) -> Any:
    """A copy of ``obj`` as plain data that ``torch.load(weights_only=True)`` reads: str / int /
    float subclasses (e.g. ``torch.__version__``) and numpy scalars are converted; anything else
    that is not plain raises ValueError."""
    if obj is None or type(obj) in (bool, int, float, str):
        return obj
    if isinstance(obj, bool):
        return bool(obj)
    if isinstance(obj, str):
        return str(obj)
    if isinstance(obj, int):
        return int(obj)
    if isinstance(obj, float):
        return float(obj)
    if type(obj).__module__ == "numpy" and hasattr(obj, "item") and getattr(obj, "ndim", 1) == 0:
        return _plain(obj.item(), where)
    if isinstance(obj, (list, tuple)):
        return [_plain(v, f"{where}[{i}]") for i, v in enumerate(obj)]
    if isinstance(obj, dict):
        out = {}
        for k, v in obj.items():
            if not isinstance(k, str):
                raise ValueError(f"save_weights: {where} has a non-string key {k!r}")
            out[str(k)] = _plain(v, f"{where}[{k!r}]")
        return out
    raise ValueError(
        f"save_weights: {where} must hold plain data (str, numbers, bool, None, lists, dicts), "
        f"got {type(obj).__name__}; convert it, e.g. str(value)"
    )


def save_weights(model: NACNet, path: str | os.PathLike, meta: dict[str, Any] | None = None) -> Path:
    """Write ``model``'s weights and config to ``path`` atomically (temp file, then rename).

    ``meta`` must hold plain data (str, numbers, lists, dicts) so that the file loads with
    ``weights_only=True``.
    """
    model = getattr(model, "module", model)  # unwrap DistributedDataParallel
    if not isinstance(model, NACNet):
        raise ValueError(f"save_weights: expected a NACNet, got {type(model).__name__}")
    meta = _plain(dict(meta or {}), "meta")
    obj = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        # mute_noise is kept: a stage-1 model's noise heads are untrained and must stay muted;
        # side_info only when not empty (4-channel files stay as before side information existed)
        "model_conf": {k: v for k, v in model.conf.items() if not (k == "side_info" and not v)},
        "state_dict": {k: v.detach().cpu().clone() for k, v in model.state_dict().items()},
        "meta": meta,
    }
    p = Path(path)
    with atomic_path(p, fsync=True) as tmp:
        torch.save(obj, tmp)
    return p


def _load_error(p: Path, exc: Exception) -> str:
    """Why ``torch.load`` failed on ``p``, in one short sentence."""
    try:
        with open(p, "rb") as f:
            head = f.read(4)
    except OSError:
        head = b"?"
    if not head:
        return "the file is empty"
    if head != b"PK\x03\x04" and head[:1] != b"\x80":  # torch.save's zip container, or a legacy pickle
        return "not a file written by torch.save: corrupt, or another format"
    text = str(exc)
    # torch's weights_only refusal is a paragraph; its cause follows "WeightsUnpickler error:"
    m = re.search(r"WeightsUnpickler error:\s*(.+?)(?:\n\s*\n|$)", text, re.S)
    detail = " ".join((m.group(1) if m else text).split())
    detail = detail if len(detail) <= 160 else detail[:157] + "..."
    return f"corrupt or truncated? {type(exc).__name__}: {detail}"
