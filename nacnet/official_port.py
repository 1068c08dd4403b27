"""The port of the authors' ``RobustModel`` state dict to :class:`nacnet.NACNet`'s (:mod:`nacnet.official`).

:func:`official_layout` is the official key order with each tensor's shape and nacnet name;
:func:`convert_state_dict` renames the tensors, negates row 1 of each classification head's last
layer (the official eight-point weight is ``exp(-c1) sigmoid(-c0)``, nacnet's ``exp(W)
sigmoid(-c0)``, paper Eq. 2-3) and drops the unused ``reg_head`` / ``features_head``; sizes come
from the tensor shapes. :func:`torch_load` reads a ``.ckpt`` with ``weights_only=True`` (only
``argparse.Namespace`` allowed besides torch's plain types). A file that is not an official
NACNet checkpoint raises ValueError saying what is wrong. Re-exported by :mod:`nacnet.official`.
"""

from __future__ import annotations

import argparse
import os
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

DROPPED_HEADS = ("reg_head", "features_head")
_BLOCK_KEY = re.compile(r"^eor_blocks\.(\d+)\.")
_RES_KEY = re.compile(r"^eor_blocks\.0\.encoder\.blocks\.(\d+)\.")
_SET_LAYER = (("fc_0", "A"), ("fc_1", "B"), ("layer_norm", "norm"))


# ----------------------------------------------------------------------------------------------
# layout


def official_layout(
    dim: int,
    num_res_blocks: int,
    num_nac_blocks: int,
    input_dim: int = 4,
) -> dict[str, tuple[tuple[int, ...], str | None, bool]]:
    """The official ``RobustModel`` state-dict layout, in the official key order.

    Returns ``{official_key: (shape, nacnet_key or None, negate_row1)}``; ``None``: a dropped
    head (``reg_head``, ``features_head``). Shapes are ``(out, in)`` for weights.
    """
    d = int(dim)
    out: dict[str, tuple[tuple[int, ...], str | None, bool]] = {}

    def set_layer(off: str, ours: str, d_in: int) -> None:
        for o_name, n_name in _SET_LAYER:
            if o_name == "layer_norm":
                out[f"{off}.{o_name}.weight"] = ((d,), f"{ours}.{n_name}.weight", False)
                out[f"{off}.{o_name}.bias"] = ((d,), f"{ours}.{n_name}.bias", False)
            else:
                out[f"{off}.{o_name}.weight"] = ((d, d_in), f"{ours}.{n_name}.weight", False)
                out[f"{off}.{o_name}.bias"] = ((d,), f"{ours}.{n_name}.bias", False)

    def head(off: str, ours: str | None, d_out: int, negate: bool = False) -> None:
        mlp = f"{off}.mlp.mlp_layers"
        out[f"{mlp}.0.weight"] = ((d, d), ours and f"{ours}.0.weight", False)
        out[f"{mlp}.0.bias"] = ((d,), ours and f"{ours}.0.bias", False)
        out[f"{mlp}.2.weight"] = ((d_out, d), ours and f"{ours}.2.weight", negate)
        out[f"{mlp}.2.bias"] = ((d_out,), ours and f"{ours}.2.bias", negate)

    for k in range(int(num_nac_blocks)):
        o, n = f"eor_blocks.{k}", f"blocks.{k}"
        set_layer(f"{o}.encoder.init_layer", f"{n}.input_layer", int(input_dim))
        for j in range(int(num_res_blocks)):
            set_layer(f"{o}.encoder.blocks.{j}.b1", f"{n}.res_blocks.{j}.layer1", d)
            set_layer(f"{o}.encoder.blocks.{j}.b2", f"{n}.res_blocks.{j}.layer2", d)
        head(f"{o}.class_head", f"{n}.cls_head", 2, negate=True)
        head(f"{o}.reg_head", None, 7)
        head(f"{o}.features_head", None, 3)
        head(f"{o}.noise_head", f"{n}.noise_head", int(input_dim))
    return out


def _is_dropped(key: str) -> bool:
    """Whether ``key`` belongs to a head that nacnet drops (any layer of it)."""
    m = _BLOCK_KEY.match(key)
    return bool(m) and key[m.end() :].split(".", 1)[0] in DROPPED_HEADS


def looks_like_checkpoint(obj: Any) -> bool:
    """Whether ``obj`` (what ``torch.load`` returned) claims to be a Lightning checkpoint or a
    bare official state dict, so that :func:`convert_checkpoint` should explain what is wrong
    with it rather than a generic 'not a weights file'."""
    if not isinstance(obj, Mapping):
        return False
    if "pytorch-lightning_version" in obj or isinstance(obj.get("state_dict"), Mapping):
        return True
    return any(isinstance(k, str) and k.startswith("eor_blocks.") for k in obj)


# ----------------------------------------------------------------------------------------------
# conversion


def torch_load(path: str | os.PathLike) -> Any:
    """``torch.load(path, weights_only=True)`` on CPU, allowing ``argparse.Namespace`` (plain
    attributes, no code) for checkpoints whose ``hyper_parameters`` hold the training args."""
    with torch.serialization.safe_globals([argparse.Namespace]):
        return torch.load(Path(path), map_location="cpu", weights_only=True)


def _state_dict_of(obj: Any, where: str) -> Mapping[str, Any]:
    if not isinstance(obj, Mapping):
        raise ValueError(f"{where}: not an official NACNet checkpoint: expected a dict, got {type(obj).__name__}")
    sd = obj.get("state_dict") if isinstance(obj.get("state_dict"), Mapping) else None
    if sd is None:
        if any(isinstance(k, str) and k.startswith("eor_blocks.") for k in obj):
            return obj  # a bare state dict (torch.save(model.state_dict()))
        kind = "a PyTorch Lightning checkpoint" if "pytorch-lightning_version" in obj else "a dict"
        raise ValueError(f"{where}: {kind} without a 'state_dict' (top-level keys: {_preview(list(obj))})")
    return sd


def _preview(items: list[Any], n: int = 4) -> str:
    shown = ", ".join(repr(x) for x in items[:n])
    return f"{shown}, ... ({len(items)} in all)" if len(items) > n else (shown or "none")


def _sizes_from_shapes(sd: Mapping[str, Any], where: str) -> dict[str, int]:
    """``dim``, ``num_res_blocks``, ``num_nac_blocks``, ``input_dim`` from the tensor shapes."""
    keys = [k for k in sd if isinstance(k, str)]
    if not any(k.startswith("eor_blocks.") for k in keys):
        tail = "a checkpoint of another model" if keys else "an empty state dict"
        raise ValueError(
            f"{where}: not an official NACNet checkpoint: {tail}, its state_dict has no "
            f"'eor_blocks.*' keys (has {_preview(keys)})"
        )
    first = "eor_blocks.0.encoder.init_layer.fc_0.weight"
    w = sd.get(first)
    if not torch.is_tensor(w) or w.dim() != 2:
        got = "missing" if w is None else f"a {type(w).__name__} of shape {tuple(getattr(w, 'shape', ()))}"
        raise ValueError(
            f"{where}: not a complete official NACNet state dict: {first!r} (the first set layer, "
            f"expected a (dim, 4) tensor) is {got}"
        )
    blocks = sorted({int(m.group(1)) for k in keys if (m := _BLOCK_KEY.match(k))})
    res = sorted({int(m.group(1)) for k in keys if (m := _RES_KEY.match(k))})
    if blocks != list(range(len(blocks))):
        raise ValueError(f"{where}: NAC blocks of the official state dict are not numbered 0..n-1: {blocks}")
    if res != list(range(len(res))):
        raise ValueError(f"{where}: residual blocks of the official state dict are not numbered 0..n-1: {res}")
    return {
        "dim": int(w.shape[0]),
        "input_dim": int(w.shape[1]),
        "num_res_blocks": len(res),
        "num_nac_blocks": len(blocks),
    }


def convert_state_dict(
    sd: Mapping[str, Any],
    where: str = "checkpoint",
) -> tuple[dict[str, torch.Tensor], dict[str, int], dict[str, Any]]:
    """Port an official ``RobustModel`` state dict to :class:`nacnet.NACNet`'s.

    Args:
        sd: the official state dict (``checkpoint["state_dict"]``).
        where: a name for error messages (the file).
    Returns:
        ``(state_dict, sizes, dropped)``: the nacnet state dict (float32, CPU), the sizes
        inferred from the shapes (``dim``, ``num_res_blocks``, ``num_nac_blocks``,
        ``input_dim``) and ``{"keys": n, "values": n, "heads": [...]}`` of the dropped tensors.
    Raises:
        ValueError: not NACNet's layout (naming the missing, unexpected or mis-shaped keys),
            non-float or non-finite tensors.
    """
    sizes = _sizes_from_shapes(sd, where)
    if sizes["input_dim"] != 4:
        raise ValueError(
            f"{where}: the first set layer takes {sizes['input_dim']} inputs per match; NACNet "
            "for two views takes 4 (x0, y0, x1, y1)"
        )
    layout = official_layout(sizes["dim"], sizes["num_res_blocks"], sizes["num_nac_blocks"], sizes["input_dim"])
    required = {k for k, (_, ours, _) in layout.items() if ours is not None}
    missing = [k for k in layout if k in required and k not in sd]
    # the unused heads may be absent (a cleaned file); any other key is not NACNet's layout
    unexpected = [k for k in sd if k not in layout]
    wrong = []
    for k, (shape, _, _) in layout.items():
        v = sd.get(k)
        if v is None:
            continue
        if not torch.is_tensor(v):
            wrong.append(f"{k}: a {type(v).__name__}, not a tensor")
        elif tuple(v.shape) != shape and k in required:
            wrong.append(f"{k}: {tuple(v.shape)}, expected {shape}")
        elif not v.is_floating_point():
            wrong.append(f"{k}: dtype {v.dtype}, expected floating point")
    if missing or unexpected or wrong:
        parts = []
        if missing:
            parts.append(f"missing {len(missing)} key(s): {_preview(missing, 3)}")
        if unexpected:
            parts.append(f"unexpected {len(unexpected)} key(s): {_preview(unexpected, 3)}")
        if wrong:
            parts.append(f"wrong tensors: {_preview(wrong, 3)}")
        raise ValueError(
            f"{where}: not the official NACNet layout for dim={sizes['dim']}, {sizes['num_res_blocks']} residual "
            f"blocks, {sizes['num_nac_blocks']} NAC blocks (sizes read from the shapes): "
            + "; ".join(parts)
            + " (another architecture, e.g. a different n_mlp_blocks, or an edited / partial file?)"
        )
    out: dict[str, torch.Tensor] = {}
    dropped_keys, dropped_values = 0, 0
    for k, (_, ours, negate) in layout.items():
        v = sd.get(k)
        if ours is None:
            if v is not None:
                dropped_keys += 1
                dropped_values += int(v.numel())
            continue
        t = v.detach().to("cpu", torch.float32).clone()
        if not torch.isfinite(t).all():
            raise ValueError(
                f"{where}: tensor {k!r} has non-finite values (NaN or inf): a corrupt or diverged checkpoint"
            )
        if negate:
            t[1] = -t[1]  # official weight exp(-c1) sigmoid(-c0); nacnet exp(W) sigmoid(-c0): W = -c1
        out[ours] = t
    dropped = {
        "keys": dropped_keys,
        "values": dropped_values,
        "heads": [h for h in DROPPED_HEADS if any(_is_dropped(k) and f".{h}." in k for k in sd)],
    }
    return out, sizes, dropped
