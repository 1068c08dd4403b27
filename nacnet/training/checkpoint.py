"""Training checkpoints that survive faults.

A checkpoint is a ``torch.save``'d dict that loads with ``weights_only=True`` (no code runs), with
the keys that :func:`nacnet.pretrained.read_weights` accepts, so ``nacnet.load_pretrained(path)``
loads the model of any checkpoint:

- ``format``: ``"nacnet-checkpoint"``, ``format_version``: 1;
- ``model``: the model's state dict; ``model_conf``: its :class:`nacnet.NACNet` config;
- ``step``: optimizer steps done (also the data position, see :mod:`nacnet.data.mix`);

and, in ``last.pt`` (everything ``--resume`` needs to continue exactly): ``optimizer``,
``scheduler`` (state dicts), ``rng`` (python, numpy, torch CPU and CUDA generator states),
``best`` (best validation metric and its step), ``num_skipped`` / ``skipped_steps`` (steps
skipped for a non-finite loss or gradient), ``config`` (the resolved config).

Writes are atomic (:func:`atomic_save`): the object is written to a temporary file in the same
folder, flushed and fsynced, then moved over the target with :func:`os.replace` (and the folder
fsynced). An interrupted write (crash, SIGKILL, power loss) or a failed one (disk full) leaves the
previous file untouched; a failed write removes its temporary file, a killed one leaves it
behind, and :func:`remove_stale_temp` clears those at the next start.
"""

from __future__ import annotations

import os
import random
from pathlib import Path
from typing import Any

import numpy as np
import torch

from nacnet.io import atomic_path

FORMAT = "nacnet-checkpoint"
FORMAT_VERSION = 1
LAST = "last.pt"
BEST = "best.pt"


def _write(obj: Any, f: Any) -> None:
    """Serialize ``obj`` into the open binary file ``f`` (a seam for fault-injection tests)."""
    torch.save(obj, f)


def _fsync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_save(obj: Any, path: str | os.PathLike) -> Path:
    """``torch.save(obj)`` to ``path`` atomically: temp file + flush + fsync + ``os.replace``.

    On any error (e.g. ``OSError(ENOSPC)``) the temporary file is removed, ``path`` keeps its
    previous content, and the error is raised.
    """
    p = Path(path)
    with atomic_path(p, fsync=True) as tmp:
        with open(tmp, "wb") as f:
            _write(obj, f)
    _fsync_dir(p.parent)
    return p


def remove_stale_temp(folder: str | os.PathLike) -> int:
    """Delete temporary files left by killed checkpoint writes in ``folder``; returns how many."""
    n = 0
    d = Path(folder)
    if not d.is_dir():
        return 0
    for f in d.glob(".*.pt.*.tmp"):
        try:
            f.unlink()
            n += 1
        except OSError:
            pass
    return n


def load_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """Load a checkpoint (``weights_only=True``); clear ``ValueError`` if it is not one."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"checkpoint not found: {p}")
    try:
        obj = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as exc:  # truncated, not a torch file, refused by the unpickler
        first = (str(exc).strip().splitlines() or [""])[0][:160]
        raise ValueError(
            f"{p}: not a readable checkpoint (corrupt or truncated? {type(exc).__name__}: {first})"
        ) from None
    if not isinstance(obj, dict) or obj.get("format") != FORMAT or "model" not in obj:
        raise ValueError(f"{p}: not a nacnet training checkpoint (expected format={FORMAT!r})")
    if int(obj.get("format_version", 0)) > FORMAT_VERSION:
        raise ValueError(
            f"{p}: checkpoint format version {obj['format_version']} is newer than this nacnet "
            f"supports ({FORMAT_VERSION})"
        )
    return obj


def get_rng_state() -> dict[str, Any]:
    """Python, NumPy (global), torch CPU and CUDA generator states, as plain data / tensors."""
    py = random.getstate()
    name, keys, pos, has_gauss, cached = np.random.get_state()
    state: dict[str, Any] = {
        "python": [py[0], list(py[1]), py[2]],
        "numpy": [name, torch.from_numpy(np.asarray(keys, dtype=np.int64)), int(pos), int(has_gauss), float(cached)],
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    """Restore what :func:`get_rng_state` captured."""
    py = state["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))
    name, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((name, keys.numpy().astype(np.uint32), pos, has_gauss, cached))
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])
