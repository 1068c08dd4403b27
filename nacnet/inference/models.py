"""Which model an estimation call runs, on which device and in which precision: the shipped
model cached per device (:func:`get_default_model`), a caller's model checked against the
requested device (:func:`resolve_model`), and the command line's ``--weights`` /
``--precision`` (:func:`load_model`). Precision ``"auto"`` is interpreted in one place,
:func:`nacnet.models.nacnet.resolve_precision` (through ``with_precision`` / ``load_pretrained``).
"""

from __future__ import annotations

import torch

from nacnet import pretrained  # its WEIGHTS_DIR / DEFAULT_WEIGHTS are read at the call (tests redirect them)
from nacnet.inference.options import InferenceOptions, parse_device
from nacnet.models.nacnet import NACNet, with_precision

__all__ = ["default_device", "get_default_model", "load_model", "model_device", "resolve_model"]

_MODEL_CACHE: dict[str, NACNet] = {}


def default_device() -> torch.device:
    """CUDA if available, else the CPU (the shipped model's device when none is given)."""
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


def get_default_model(device: str | torch.device | None = None) -> NACNet:
    """The shipped model (:func:`nacnet.load_pretrained` with the default name), loaded once per
    device and cached. Raises ``FileNotFoundError`` with instructions when this build ships no
    weights, ``ValueError`` for a bad device name."""
    dev = parse_device(device) if device is not None else default_device()
    key = str(dev)
    if key not in _MODEL_CACHE:
        name, folder = pretrained.DEFAULT_WEIGHTS, pretrained.WEIGHTS_DIR
        if not (folder / f"{name}.pt").exists():
            avail = ", ".join(pretrained.list_pretrained()) or "none"
            raise FileNotFoundError(
                f"model=None needs the shipped weights {name!r}, which are not installed in "
                f"this build ({folder} holds: {avail}); pass model=nacnet.load_pretrained(PATH) "
                "(CLI: --weights PATH)"
            )
        _MODEL_CACHE[key] = pretrained.load_pretrained(name, dev)
    return _MODEL_CACHE[key]


def model_device(model: NACNet) -> torch.device:
    """The device of ``model``'s parameters."""
    try:
        return next(model.parameters()).device
    except StopIteration:  # pragma: no cover - a NACNet always has parameters
        return torch.device("cpu")


def resolve_model(model: NACNet | None, options: InferenceOptions) -> tuple[NACNet, torch.device]:
    """The model to run and its device: ``model`` (unwrapped from DDP / DataParallel), or the
    shipped one on ``options.device`` when None; with ``options.precision`` given, a shallow copy
    in that precision that shares the weights (the caller's model is not changed).

    Raises:
        ValueError: ``model`` is not a :class:`nacnet.NACNet`, or ``options.device`` is not the
            model's device.
        FileNotFoundError: ``model=None`` and no shipped weights in this build.
    """
    if model is None:
        model = get_default_model(options.device)
        return with_precision(model, options.precision), model_device(model)
    model = getattr(model, "module", model)  # DDP / DataParallel wrappers
    if not isinstance(model, NACNet):
        raise ValueError(f"model: expected a nacnet.NACNet (or None for the shipped one), got {type(model).__name__}")
    mdev = model_device(model)
    dev = options.device
    if dev is not None and (
        dev.type != mdev.type or (dev.index is not None and mdev.index is not None and dev.index != mdev.index)
    ):
        raise ValueError(
            f"device={str(dev)!r} but the model is on {str(mdev)!r}; move the model "
            "(model.to(device)) or leave device=None"
        )
    return with_precision(model, options.precision), mdev


def load_model(
    weights: str | None, device: str | torch.device | None = None, precision: str | None = None, compile: bool = False
) -> NACNet:
    """The model of a weights name / file (None: the shipped one, cached) on ``device`` (None:
    CUDA if available) in ``precision`` (None or ``"auto"``:
    :func:`nacnet.models.nacnet.resolve_precision`; ``"fp32"``, ``"bf16"``), as the commands'
    ``--weights`` / ``--device`` / ``--precision`` choose it; ``compile``: its NAC blocks through
    ``torch.compile`` (a fresh, uncached model).

    Raises:
        FileNotFoundError: no such weights (or no shipped weights in this build).
        ValueError: a bad device name or precision, or a weights file that does not fit its config.
    """
    precision = "auto" if precision is None else precision
    if weights is None and not compile:  # the cached shipped model (a compiled one is loaded anew)
        return with_precision(get_default_model(device), precision)
    return pretrained.load_pretrained(weights, device, precision, compile=compile)
