"""The model's weights into and out of a training run.

- :func:`init_from` (``train.init_from``): start from the weights of a weights file or
  checkpoint (same architecture; new side-information input channels allowed);
- :func:`export_model`: the model as a weights file should hold it (muted noise heads zeroed);
- :func:`save_snapshots` (``train.snapshots``): the weights of a validated step;
- :func:`cpu_state`: the detached CPU copy of a state dict that checkpoints store.
"""

from __future__ import annotations

import copy
import logging
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from nacnet.models.nacnet import NACNet
from nacnet.pretrained import read_weights, save_weights

LOGGER = logging.getLogger("nacnet.training")


def init_from(model: NACNet, path: str) -> None:
    """Load the weights of ``path`` into ``model`` (same architecture). One difference is
    allowed: ``model`` reads side-information channels (``model.side_info``) that the source
    model lacks. The source's input set layers are then widened with zero columns for the new
    channels, so the new model starts as exactly the source's function of the coordinates.

    Raises:
        ValueError: the model configs differ (other than ``mute_noise`` / ``side_info``), the
            source's side information is not a prefix of the model's, or the weights do not fit.
    """
    obj = read_weights(os.path.expanduser(path))
    skip = ("mute_noise", "side_info")
    mine = {k: v for k, v in model.conf.items() if k not in skip}
    theirs = {k: v for k, v in obj["model_conf"].items() if k not in skip}
    diff = sorted(k for k in set(mine) | set(theirs) if mine.get(k) != theirs.get(k, mine.get(k)))
    if diff:
        raise ValueError(
            f"train.init_from={path}: its model config differs in {diff} "
            f"({ {k: theirs.get(k) for k in diff} } vs this run's { {k: mine.get(k) for k in diff} })"
        )
    my_side = list(model.conf.get("side_info", []))
    their_side = list(obj["model_conf"].get("side_info", []))
    state = dict(obj["state_dict"])
    if my_side != their_side:
        if my_side[: len(their_side)] != their_side:
            raise ValueError(
                f"train.init_from={path}: its side_info {their_side} is not a prefix of this run's "
                f"{my_side} (only new channels after the source's can be added)"
            )
        base = int(model.conf["input_dim"]) + len(their_side)
        for k, v in list(state.items()):
            if ".input_layer." in k and k.endswith((".A.weight", ".B.weight")) and v.dim() == 2 and v.shape[1] == base:
                pad = torch.zeros(v.shape[0], len(my_side) - len(their_side), dtype=v.dtype)
                state[k] = torch.cat([v, pad], 1)
        LOGGER.info(
            "init_from %s: input layers widened with zero columns for side information %s",
            path,
            my_side[len(their_side) :],
        )
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        raise ValueError(f"train.init_from={path}: weights do not fit the model ({str(exc).splitlines()[0]})") from None


def cpu_state(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    """A detached CPU copy of ``module.state_dict()`` (what checkpoints store)."""
    return {k: v.detach().cpu().clone() for k, v in module.state_dict().items()}


def export_model(model: NACNet) -> NACNet:
    """The model as a weights file should hold it. Weights files do not record ``mute_noise``
    (:func:`nacnet.pretrained.save_weights`), so for a model trained with muted noise heads
    (stage 1, paper Sec. 3.2) a copy is returned whose noise heads' output layers are zero:
    ``delta = 0`` exactly, the muted model's behaviour, with ``mute_noise`` off. Otherwise
    ``model`` itself."""
    if not model.conf.get("mute_noise"):
        return model
    out = copy.deepcopy(model)
    with torch.no_grad():
        for block in out.blocks:
            last = block.noise_head[-1]
            last.weight.zero_()
            last.bias.zero_()
    out.set_mute_noise(False)
    return out


def save_snapshots(
    out: Path,
    step: int,
    conf: Mapping[str, Any],
    model: NACNet,
    ema_model: NACNet | None,
    metrics: Mapping[str, float],
    ema_metrics: Mapping[str, float],
) -> None:
    """The weights of a validated ``step`` (:func:`export_model`, with the run name and the
    validation metrics in their meta): ``out/snapshots/step-<step>.pt`` and, when ``ema_model``
    is given, the weight average's in ``out/snapshots/ema/``. OSError (e.g. disk full) propagates."""
    name = f"step-{step:07d}.pt"
    save_weights(
        export_model(model), out / "snapshots" / name, meta={"step": step, "run": conf["name"], "val": metrics}
    )
    if ema_model is not None:
        save_weights(
            export_model(ema_model),
            out / "snapshots" / "ema" / name,
            meta={"step": step, "run": conf["name"], "ema_decay": conf["train"]["ema_decay"], "val": ema_metrics},
        )
