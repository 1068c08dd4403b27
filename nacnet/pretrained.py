"""Weights files: finding, validating and loading (offline, from a path or the package).

The file format and its writer live in :mod:`nacnet.weights_file` (used here and by
:mod:`nacnet.official`, which converts the authors' checkpoints into it). A weights file is a ``torch.save``'d dict, loaded with ``weights_only=True`` (no code runs):

- ``format``: ``"nacnet-weights"``; ``format_version``: 1;
- ``model_conf``: the :class:`nacnet.NACNet` config it was trained with (with ``side_info``,
  e.g. ``["ratio", "mutual"]``, for a side-information model; 4-channel files omit the key, as
  files written before side information existed, which load as 4-channel models);
- ``state_dict``: the model parameters;
- ``meta``: plain data about its training (data, steps, time, validation numbers, ...).

Shipped weights live in ``nacnet/weights/<name>.pt`` with versioned names (e.g.
``nacnet-cpu-v2``) and a model card ``<name>.md`` beside them.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from nacnet import official
from nacnet.models.nacnet import NACNet, default_conf, resolve_precision
from nacnet.weights_file import FORMAT, FORMAT_VERSION, _load_error, save_weights  # re-exported: public here

__all__ = [
    "DEFAULT_WEIGHTS",
    "FORMAT",
    "FORMAT_VERSION",
    "WEIGHTS_DIR",
    "average_weights",
    "list_pretrained",
    "load_pretrained",
    "read_weights",
    "resolve_weights",
    "save_weights",
]

WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
DEFAULT_WEIGHTS = "nacnet-cpu-v5"


def list_pretrained() -> list[str]:
    """Names of the weights shipped with the package."""
    return sorted(p.stem for p in WEIGHTS_DIR.glob("*.pt"))


def resolve_weights(name_or_path: str | os.PathLike | None = None) -> Path:
    """Path of shipped weights by name (default :data:`DEFAULT_WEIGHTS`) or of a weights file."""
    if name_or_path is None:
        name_or_path = DEFAULT_WEIGHTS
    p = Path(name_or_path).expanduser()
    if p.suffix in (".pt", ".ckpt") or p.exists() or os.sep in str(name_or_path):
        if not p.exists():
            raise FileNotFoundError(f"weights file not found: {p}")
        if p.is_dir():
            raise IsADirectoryError(f"expected a weights file, got a directory: {p}")
        return p
    shipped = WEIGHTS_DIR / f"{name_or_path}.pt"
    if not shipped.exists():
        avail = ", ".join(list_pretrained()) or "none"
        raise FileNotFoundError(f"no shipped weights named {name_or_path!r} (available: {avail})")
    return shipped


def read_weights(path: str | os.PathLike) -> dict[str, Any]:
    """Load and validate a weights file; clear ``ValueError`` if it is corrupt or not ours."""
    p = resolve_weights(path)
    try:
        obj = official.torch_load(p)  # weights_only=True (plus argparse.Namespace: plain data)
    except Exception as exc:  # truncated, not a torch file, unpickling refused, ...
        raise ValueError(
            f"{p}: not a readable nacnet weights file or official NACNet checkpoint ({_load_error(p, exc)})"
        ) from None
    if not isinstance(obj, dict) or obj.get("format") != FORMAT:
        # a training checkpoint also carries the model: accept it
        if isinstance(obj, dict) and obj.get("format") == "nacnet-checkpoint" and "model" in obj:
            obj = {
                "format": FORMAT,
                "format_version": FORMAT_VERSION,
                "model_conf": obj.get("model_conf", {}),
                "state_dict": obj["model"],
                "meta": {"checkpoint_step": obj.get("step")},
            }
        elif official.looks_like_checkpoint(obj):  # the authors' Lightning .ckpt: converted in memory
            obj = official.convert_checkpoint(obj, p)
        else:
            raise ValueError(f"{p}: not a nacnet weights file (expected a dict with format={FORMAT!r})")
    if int(obj.get("format_version", 0)) > FORMAT_VERSION:
        raise ValueError(
            f"{p}: weights format version {obj['format_version']} is newer than this nacnet "
            f"supports ({FORMAT_VERSION}); upgrade nacnet"
        )
    conf = obj.get("model_conf")
    if not isinstance(conf, dict) or set(conf) - set(default_conf):
        raise ValueError(f"{p}: invalid model_conf in weights file: {conf!r}")
    if not isinstance(obj.get("state_dict"), dict):
        raise ValueError(f"{p}: weights file has no state_dict")
    return obj


def average_weights(
    paths: Sequence[str | os.PathLike], out: str | os.PathLike, meta: dict[str, Any] | None = None
) -> Path:
    """Uniform average of the parameters of several weights files (snapshots of one run), written
    to ``out`` in the weights-file format (atomically).

    Every file must hold the same architecture (``model_conf``) and the same state-dict keys and
    shapes; floating-point tensors are averaged in float64 and stored in their dtype, integer
    buffers (if any) must be equal and are kept. ``meta`` gets ``averaged_from`` (the paths)
    added. Any file :func:`read_weights` accepts (weights files, training checkpoints) works.
    """
    paths = [Path(p) for p in paths]
    if len(paths) < 2:
        raise ValueError(f"average_weights: expected at least 2 weights files, got {len(paths)}")
    objs = [read_weights(p) for p in paths]
    conf0, sd0 = objs[0]["model_conf"], objs[0]["state_dict"]
    for p, o in zip(paths[1:], objs[1:]):
        if o["model_conf"] != conf0:
            raise ValueError(
                f"average_weights: {p} has model_conf {o['model_conf']}, expected "
                f"{conf0} like {paths[0]} (only snapshots of one architecture average)"
            )
        if set(o["state_dict"]) != set(sd0):
            diff = sorted(set(o["state_dict"]) ^ set(sd0))
            raise ValueError(f"average_weights: {p} has other parameters than {paths[0]}: {diff[:5]}")
    avg: dict[str, torch.Tensor] = {}
    for k, v0 in sd0.items():
        vs = [o["state_dict"][k] for o in objs]
        if any(tuple(v.shape) != tuple(v0.shape) for v in vs):
            raise ValueError(f"average_weights: parameter {k!r} differs in shape across the files")
        if v0.is_floating_point():
            avg[k] = torch.stack([v.double() for v in vs]).mean(0).to(v0.dtype)
        else:
            if any(not torch.equal(v, v0) for v in vs):
                raise ValueError(f"average_weights: integer buffer {k!r} differs across the files")
            avg[k] = v0.clone()
    model = NACNet(**conf0)
    model.load_state_dict(avg, strict=True)
    m = dict(meta or {})
    m["averaged_from"] = [str(p) for p in paths]
    return save_weights(model, out, m)


def load_pretrained(
    name_or_path: str | os.PathLike | None = None,
    device: str | torch.device | None = None,
    precision: str | None = None,
    compile: bool = False,
) -> NACNet:
    """Load NACNet weights offline, ready for inference (``eval()`` mode).

    Args:
        name_or_path: a shipped weights name (see :func:`list_pretrained`; default
            :data:`DEFAULT_WEIGHTS`) or the path of a weights file, a training checkpoint or
            an official NACNet Lightning ``.ckpt`` (converted in memory, stage and noise scale
            inferred or the published models' values; see :mod:`nacnet.official`).
        device: where to put the model (default: CUDA if available, else CPU).
        precision: ``"fp32"``, ``"bf16"`` or ``"auto"`` / None (default: bf16 where the device
            has bf16 matrix instructions and the model gains from it: compiled, or at least 256
            wide; see :func:`nacnet.models.nacnet.resolve_precision`); the model's
            :meth:`~nacnet.NACNet.set_precision`.
        compile: run the NAC blocks through ``torch.compile`` (:meth:`~nacnet.NACNet.set_compile`):
            faster per pair after a one-time compile (tens of seconds on a CPU) at the first
            call; for many pairs in one process. Eager with one warning where unavailable.
    Returns:
        The :class:`nacnet.NACNet` with the weights loaded; its ``meta`` attribute holds the
        file's metadata.
    """
    path = resolve_weights(name_or_path)
    obj = read_weights(path)
    model = NACNet(**obj["model_conf"])
    expected = model.state_dict()
    state = obj["state_dict"]
    missing = [k for k in expected if k not in state]
    unexpected = [k for k in state if k not in expected]
    wrong = [
        f"{k}: {tuple(state[k].shape)} vs {tuple(v.shape)}"
        for k, v in expected.items()
        if k in state and (not torch.is_tensor(state[k]) or state[k].shape != v.shape)
    ]
    if missing or unexpected or wrong:
        raise ValueError(
            f"{path}: weights do not fit the model config {obj['model_conf']}: missing {missing[:3]}, "
            f"unexpected {unexpected[:3]}, wrong shapes {wrong[:3]} (file from another config?)"
        )
    model.load_state_dict(state, strict=True)
    if device is None:
        device = "cuda" if torch.cuda.is_available() else "cpu"
    model.meta = obj.get("meta", {})
    if compile:
        model.set_compile(True)
    model.set_precision(resolve_precision(precision, device, model.conf["dim"], model.compiled))
    return model.to(device).eval()
