"""The authors' published NACNet checkpoints (PyTorch Lightning ``.ckpt``) as nacnet models.

The official code (github.com/drormoran/NACNet, MIT licence) saves its ``RobustModel`` with
Lightning's ``ModelCheckpoint``: a dict with ``state_dict`` (keys ``eor_blocks.{k}....``),
``optimizer_states``, ``lr_schedulers``, ``callbacks``, ``epoch``, ``global_step`` and
``pytorch-lightning_version``. This module recognizes that layout, converts it to a
:class:`nacnet.NACNet` in memory and writes it as a nacnet weights file with a model card.
Everything is read with ``torch.load(weights_only=True)``: no code from the file runs (only
``argparse.Namespace`` is allowed besides torch's plain types, for checkpoints whose
``hyper_parameters`` hold the training arguments).

The port (``../shared/reference/official_nacnet/README.md`` has the full table):

- ``encoder.init_layer`` -> ``input_layer``; ``encoder.blocks.{j}.b1/b2`` ->
  ``res_blocks.{j}.layer1/layer2``; in each set layer ``fc_0`` (per match) -> ``A``, ``fc_1``
  (per-pair mean) -> ``B``, ``layer_norm`` -> ``norm``;
- ``class_head.mlp.mlp_layers.{0,2}`` -> ``cls_head.{0,2}``, **row 1 of layer 2 negated**: the
  official eight-point weight is ``exp(-c1) sigmoid(-c0)``, nacnet's ``exp(W) sigmoid(-c0)``;
- ``noise_head.mlp.mlp_layers.{0,2}`` -> ``noise_head.{0,2}``;
- ``reg_head`` (pose regression) and ``features_head`` (3D points) are never used by the
  published models and have no counterpart: they are dropped, and the card says so.

Sizes (``dim``, ``num_res_blocks``, ``num_nac_blocks``) come from the tensor shapes. Two things
are not in the state dict: the **stage** (stage 1 = noise head muted, stage 2 = active) and
the **noise scale** (``stereo_geod_th``, 3e-3 in every official conf). They are taken, in this
order, from an explicit argument, the checkpoint's ``hyper_parameters`` (if it has them), the
experiment folder's ``lightning_logs/version_*/hparams.yaml`` beside ``chckpt/`` (the official
``train.py`` writes it there), the Adam state (stage only: a muted noise head gets exactly zero
gradients, so its Adam moments stay exactly 0), and finally the published models' values
(stage 2, 3e-3). What was inferred and what was assumed is recorded in ``meta``.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import hashlib
import json
import os
import re
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
import yaml

from nacnet import __version__
from nacnet.io import atomic_write_text
from nacnet.models.nacnet import NACNet
from nacnet.official_port import (  # re-exported: public names of this module (the state-dict port)
    DROPPED_HEADS,
    _state_dict_of,
    convert_state_dict,
    looks_like_checkpoint,
    official_layout,
    torch_load,
)
from nacnet.weights_file import FORMAT, FORMAT_VERSION, _load_error, save_weights

__all__ = [
    "CITATION",
    "DROPPED_HEADS",
    "OFFICIAL_REPO",
    "PUBLISHED_NOISE_SCALE",
    "PUBLISHED_STAGE",
    "convert_checkpoint",
    "convert_file",
    "convert_state_dict",
    "infer_stage",
    "load_official",
    "looks_like_checkpoint",
    "model_card",
    "official_layout",
    "read_official",
    "torch_load",
]

OFFICIAL_REPO = "https://github.com/drormoran/NACNet"
PUBLISHED_STAGE = 2  # the published models are evaluated with the stage-2 confs (noise head on)
PUBLISHED_NOISE_SCALE = 3e-3  # stereo_geod_th of every official conf (noise_norm_func "max_noise")
CITATION = """@inproceedings{moran2024consensus,
  title     = {Consensus Learning with Deep Sets for Essential Matrix Estimation},
  author    = {Moran, Dror and Margalit, Yuval and Trostianetsky, Guy and Khatib, Fadi and Galun, Meirav and Basri, Ronen},
  booktitle = {Advances in Neural Information Processing Systems (NeurIPS)},
  year      = {2024}
}"""


# ----------------------------------------------------------------------------------------------
# stage and noise scale


def _flat_hparams(hp: Any) -> dict[str, Any]:
    """The training args of a ``hyper_parameters`` entry (``{"args": Namespace}``, a dict of the
    args, or a Namespace), as a plain dict; {} if none."""
    if isinstance(hp, argparse.Namespace):
        hp = vars(hp)
    if not isinstance(hp, Mapping):
        return {}
    inner = hp.get("args")
    if isinstance(inner, (argparse.Namespace, Mapping)):
        return {**{k: v for k, v in hp.items() if k != "args"}, **_flat_hparams(inner)}
    return dict(hp)


def _from_args(args: Mapping[str, Any], source: str) -> dict[str, Any]:
    """Stage / noise scale that a dict of official training args implies, with the evidence."""
    found: dict[str, Any] = {}
    if "noise_loss_weight" in args:
        try:
            w = float(args["noise_loss_weight"])
        except (TypeError, ValueError):
            w = None
        if w is not None:
            found["stage"] = 1 if w == 0 else 2
            found["stage_source"] = f"{source}: noise_loss_weight = {w:g}"
    elif isinstance(args.get("noise_free"), bool):
        found["stage"] = 1 if args["noise_free"] else 2
        found["stage_source"] = f"{source}: noise_free = {args['noise_free']}"
    if "stereo_geod_th" in args and args.get("noise_norm_func", "max_noise") == "max_noise":
        try:
            found["noise_scale"] = float(args["stereo_geod_th"])
            found["noise_scale_source"] = (
                f"{source}: stereo_geod_th = {found['noise_scale']:g} (noise_norm_func max_noise)"
            )
        except (TypeError, ValueError):
            pass
    unsupported = {
        k: v
        for k, v in (
            ("noise_norm_func", "max_noise"),
            ("encoder_type", "SetNet"),
            ("setnet_beta", 1),
            ("pred_from_samples", True),
        )
        if k in args and args[k] != v
    }
    if unsupported:
        raise ValueError(
            f"{source}: the checkpoint was trained with {unsupported}; nacnet implements the published "
            "configuration only (noise_norm_func max_noise, encoder_type SetNet, setnet_beta 1, "
            "pred_from_samples True)"
        )
    return found


def _hparams_yaml(path: Path) -> tuple[dict[str, Any], str] | None:
    """The official experiment folder's ``hparams.yaml`` (``<exp>/chckpt/<file>.ckpt`` ->
    ``<exp>/lightning_logs/version_*/hparams.yaml``), if there is exactly one consistent one."""
    if path.parent.name != "chckpt":
        return None
    files = sorted((path.parent.parent / "lightning_logs").glob("version_*/hparams.yaml"))
    if not files:
        return None
    found = []
    for f in files:
        try:
            data = yaml.safe_load(f.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, yaml.YAMLError):
            continue
        if isinstance(data, Mapping):
            found.append((dict(data), f))
    keys = ("noise_loss_weight", "noise_free", "stereo_geod_th")
    if not found or len({json.dumps([d.get(k) for k in keys], default=str) for d, _ in found}) != 1:
        return None  # none readable, or the versions disagree: not evidence
    return found[0][0], str(found[0][1])


def _from_adam(ckpt: Mapping[str, Any], sd: Mapping[str, Any]) -> dict[str, Any]:
    """Stage from the Adam moments of the noise heads (stage 1: exactly 0, the head is muted)."""
    opt = ckpt.get("optimizer_states")
    if not isinstance(opt, (list, tuple)) or len(opt) != 1 or not isinstance(opt[0], Mapping):
        return {}
    state, groups = opt[0].get("state"), opt[0].get("param_groups")
    if not isinstance(state, Mapping) or not isinstance(groups, (list, tuple)):
        return {}
    try:
        params = [int(i) for g in groups for i in g["params"]]
        decays = [float(g.get("weight_decay", 0.0)) for g in groups]
    except (KeyError, TypeError, ValueError):
        return {}
    keys = list(sd)
    if sorted(params) != list(range(len(keys))) or any(decays):
        return {}  # not one entry per state-dict tensor in order, or weight decay (moments not 0)
    noise = [i for i, k in enumerate(keys) if isinstance(k, str) and re.match(r"^eor_blocks\.\d+\.noise_head\.", k)]
    moments = []
    for i in noise:
        s = state.get(i)
        if isinstance(s, Mapping) and torch.is_tensor(s.get("exp_avg")):
            moments.append(float(s["exp_avg"].abs().max()) if s["exp_avg"].numel() else 0.0)
    if not moments:
        return {}
    peak = max(moments)
    if peak > 0:
        return {"stage": 2, "stage_source": f"Adam state: the noise heads were trained (max |exp_avg| {peak:.1e})"}
    if len(moments) == len(noise):
        return {
            "stage": 1,
            "stage_source": "Adam state: every noise-head parameter has Adam moments exactly 0 "
            "(a muted head gets zero gradients: noise-free stage 1)",
        }
    return {}


def _run_name(ckpt: Mapping[str, Any]) -> tuple[str | None, str | None]:
    """(run_name, version) from the official ModelCheckpoint's ``.../<run>/<version>/chckpt`` path."""
    cbs = ckpt.get("callbacks")
    if not isinstance(cbs, Mapping):
        return None, None
    for st in cbs.values():
        d = st.get("dirpath") if isinstance(st, Mapping) else None
        if isinstance(d, str):
            parts = Path(d).parts
            if len(parts) >= 3 and parts[-1] == "chckpt":
                return parts[-3], parts[-2]
    return None, None


def infer_stage(
    ckpt: Mapping[str, Any],
    path: str | os.PathLike | None = None,
    *,
    stage: int | None = None,
    noise_scale: float | None = None,
) -> dict[str, Any]:
    """Stage (1 or 2) and noise scale of an official checkpoint, with where each came from.

    Args:
        ckpt: the loaded checkpoint dict (or a bare state dict).
        path: its file (for the experiment folder's ``hparams.yaml``), optional.
        stage, noise_scale: explicit values; they win over anything inferred.
    Returns:
        ``{"stage", "stage_source", "noise_scale", "noise_scale_source", "assumed": [...],
        "hints": [...]}``; ``assumed`` lists what fell back to the published models' values.
    """
    if stage is not None and stage not in (1, 2):
        raise ValueError(f"stage must be 1 (noise-free, noise head muted) or 2 (noise head active), got {stage!r}")
    if noise_scale is not None and not (float(noise_scale) > 0 and float(noise_scale) < float("inf")):
        raise ValueError(
            f"noise_scale must be a positive number (official: stereo_geod_th = 3e-3), got {noise_scale!r}"
        )
    sd = _state_dict_of(ckpt, str(path or "checkpoint"))
    sources: list[dict[str, Any]] = []
    hp = _flat_hparams(ckpt.get("hyper_parameters")) if isinstance(ckpt, Mapping) else {}
    if hp:
        sources.append(_from_args(hp, "the checkpoint's hyper_parameters"))
    if path is not None:
        y = _hparams_yaml(Path(path))
        if y is not None:
            sources.append(_from_args(y[0], y[1]))
    if isinstance(ckpt, Mapping) and sd is not ckpt:
        sources.append(_from_adam(ckpt, sd))
    out: dict[str, Any] = {"assumed": [], "hints": []}
    inferred_stage = next((s for s in sources if "stage" in s), None)
    inferred_scale = next((s for s in sources if "noise_scale" in s), None)
    if stage is not None:
        out["stage"], out["stage_source"] = int(stage), "given explicitly"
        if inferred_stage and inferred_stage["stage"] != stage:
            out["hints"].append(
                f"the given stage {stage} differs from the inferred one "
                f"({inferred_stage['stage_source']}: stage {inferred_stage['stage']})"
            )
    elif inferred_stage:
        out["stage"], out["stage_source"] = inferred_stage["stage"], inferred_stage["stage_source"]
    else:
        out["stage"] = PUBLISHED_STAGE
        out["stage_source"] = (
            "assumed: the file does not record it (no hyper_parameters, no experiment-folder "
            "hparams.yaml, no usable Adam state); stage 2 (noise head active) as the published "
            "models are evaluated (official eval_runs.py with the stage-2 confs)"
        )
        out["assumed"].append("stage 2")
    if noise_scale is not None:
        out["noise_scale"], out["noise_scale_source"] = float(noise_scale), "given explicitly"
    elif inferred_scale:
        out["noise_scale"], out["noise_scale_source"] = (
            inferred_scale["noise_scale"],
            inferred_scale["noise_scale_source"],
        )
    else:
        out["noise_scale"] = PUBLISHED_NOISE_SCALE
        out["noise_scale_source"] = (
            "assumed: not recorded in the file; 3e-3, the stereo_geod_th of every official "
            "conf (noise head output x 3e-3)"
        )
        out["assumed"].append("noise_scale 3e-3")
    ms = ckpt.get("lr_schedulers") if isinstance(ckpt, Mapping) else None
    if isinstance(ms, (list, tuple)) and ms and isinstance(ms[0], Mapping) and "milestones" in ms[0]:
        out["hints"].append(
            f"lr scheduler milestones {dict(ms[0]['milestones'])} (official stage-2 confs set 8, "
            "the noise-free conf none; not used to decide)"
        )
    return out


# ----------------------------------------------------------------------------------------------
# conversion


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def convert_checkpoint(
    ckpt: Any,
    path: str | os.PathLike | None = None,
    *,
    stage: int | None = None,
    noise_scale: float | None = None,
    warn: bool = True,
) -> dict[str, Any]:
    """An official checkpoint (already loaded) as a nacnet weights dict.

    Args:
        ckpt: what ``torch.load`` returned for the ``.ckpt`` (or a bare official state dict).
        path: the file it came from (name, sha256 and the experiment folder go into ``meta``).
        stage: 1 (noise-free: noise head muted) or 2 (noise head active); None: inferred, else 2.
        noise_scale: the noise-head output scale; None: inferred, else 3e-3.
        warn: emit a ``UserWarning`` when the stage had to be assumed.
    Returns:
        ``{"format": "nacnet-weights", "format_version", "model_conf", "state_dict", "meta"}``,
        the layout of :func:`nacnet.pretrained.read_weights`.
    """
    where = str(path) if path is not None else "checkpoint"
    sd = _state_dict_of(ckpt, where)
    state, sizes, dropped = convert_state_dict(sd, where)
    st = infer_stage(ckpt, path, stage=stage, noise_scale=noise_scale)
    # only the keys that the official model fixes (other keys keep nacnet's defaults)
    conf = {
        **{k: sizes[k] for k in ("dim", "num_res_blocks", "num_nac_blocks", "input_dim")},
        "noise_scale": float(st["noise_scale"]),
        "leaky_slope": 0.1,
        "layer_norm_eps": 1e-5,
        "mute_noise": st["stage"] == 1,
    }
    run_name, version = _run_name(ckpt) if isinstance(ckpt, Mapping) else (None, None)
    meta: dict[str, Any] = {
        "name": f"official:{Path(path).name}" if path is not None else "official NACNet checkpoint",
        "source": f"official NACNet checkpoint ({OFFICIAL_REPO}, PyTorch Lightning), converted by nacnet {__version__}",
        "stage": st["stage"],
        "stage_source": st["stage_source"],
        "noise_scale": float(st["noise_scale"]),
        "noise_scale_source": st["noise_scale_source"],
        "assumed": st["assumed"]
        + [
            "architecture constants of the official code: Softplus beta 1 (setnet_beta), "
            "LayerNorm eps 1e-5, LeakyReLU slope 0.1 in the noise head"
        ],
        "hints": st["hints"],
        "dropped": {
            **dropped,
            "why": "reg_head (pose regression) and features_head (3D points) are never used by "
            "the published models (pred_from_samples, loss SED); nacnet has no counterpart",
        },
        "sign_convention": "row 1 of blocks.k.cls_head.2 (weight and bias) negated: official eight-point weight "
        "exp(-c1) sigmoid(-c0), nacnet exp(W) sigmoid(-c0) with W = -c1",
        "num_parameters": int(sum(v.numel() for v in state.values())),
        "citation": CITATION,
        "licence": "official NACNet code: MIT, Copyright (c) 2024 drormoran; for the terms of the trained weights "
        f"see {OFFICIAL_REPO}",
        "data": {
            "trained by": f"the authors ({OFFICIAL_REPO})",
            "official run name": run_name or "not recorded",
            "note": "YFCC100M / SUN3D training splits as prepared by OANet; the in-scene test files "
            "(*-testknown.hdf5) share their scenes",
        },
    }
    if isinstance(ckpt, Mapping) and sd is not ckpt:
        for key, name in (
            ("pytorch-lightning_version", "lightning_version"),
            ("epoch", "epoch"),
            ("global_step", "global_step"),
        ):
            v = ckpt.get(key)
            if isinstance(v, (int, float, str)) and not isinstance(v, bool):
                meta[name] = v if not isinstance(v, str) else str(v)
    if run_name:
        meta["official_run_name"], meta["official_version"] = run_name, version
    if path is not None:
        p = Path(path)
        meta["source_file"] = p.name
        meta["source_sha256"] = _sha256(p)
        meta["source_bytes"] = int(p.stat().st_size)
    if warn and "stage 2" in st["assumed"]:
        warnings.warn(
            f"{where}: the checkpoint does not record its training stage; assumed stage 2 (noise head "
            "active, as the published models). For a stage-1 (noise-free) checkpoint convert it with "
            "`nacnet convert CKPT OUT.pt --stage 1` (Python: nacnet.official.load_official(path, stage=1))",
            UserWarning,
            stacklevel=3,
        )
    return {"format": FORMAT, "format_version": FORMAT_VERSION, "model_conf": conf, "state_dict": state, "meta": meta}


def read_official(
    path: str | os.PathLike, *, stage: int | None = None, noise_scale: float | None = None, warn: bool = True
) -> dict[str, Any]:
    """Load an official ``.ckpt`` (``weights_only=True``) and convert it: a nacnet weights dict.

    Raises ``FileNotFoundError`` for a missing file and ``ValueError`` for a truncated or
    unreadable one, or one that is not NACNet's (see :func:`convert_checkpoint`).
    """
    p = Path(path).expanduser()
    if not p.exists():
        raise FileNotFoundError(f"checkpoint not found: {p}")
    if p.is_dir():
        raise IsADirectoryError(f"expected a checkpoint file, got a directory: {p}")
    try:
        obj = torch_load(p)
    except Exception as exc:  # truncated, not a torch file, unpickling refused
        raise ValueError(f"{p}: not a readable official NACNet checkpoint ({_load_error(p, exc)})") from None
    return convert_checkpoint(obj, p, stage=stage, noise_scale=noise_scale, warn=warn)


def load_official(
    path: str | os.PathLike,
    *,
    stage: int | None = None,
    noise_scale: float | None = None,
    device: str | torch.device | None = None,
):
    """An official ``.ckpt`` as a :class:`nacnet.NACNet` in ``eval()`` mode (``meta`` attached).

    ``nacnet.load_pretrained(path)`` does the same with ``stage`` / ``noise_scale`` inferred
    (default stage 2, 3e-3); use this to set them.
    """
    obj = read_official(path, stage=stage, noise_scale=noise_scale)
    model = NACNet(**obj["model_conf"])
    model.load_state_dict(obj["state_dict"], strict=True)
    model.meta = obj["meta"]
    if device is None:
        device = "cuda" if torch.cuda.is_available() else "cpu"
    return model.to(device).eval()


def model_card(meta: Mapping[str, Any], conf: Mapping[str, Any], out_name: str) -> str:
    """The Markdown model card of a converted checkpoint."""
    stage = meta["stage"]
    arch = {k: conf[k] for k in ("dim", "num_res_blocks", "num_nac_blocks", "input_dim", "noise_scale", "mute_noise")}
    lines = [
        f"# Model card: `{out_name}` (converted official NACNet checkpoint)",
        "",
        f"Converted from the authors' PyTorch Lightning checkpoint by nacnet (`nacnet convert`) on "
        f"{meta.get('converted_at', 'an unrecorded date')}. The network is numerically the official one: "
        "the conversion renames tensors, negates one row (see below) and drops two unused heads.",
        "",
        "## Source",
        "",
        f"- file: `{meta.get('source_file', '?')}` ({meta.get('source_bytes', '?')} bytes)",
        f"- sha256: `{meta.get('source_sha256', '?')}`",
        f"- written by: the official code ({OFFICIAL_REPO}), PyTorch Lightning "
        f"{meta.get('lightning_version', '?')}, epoch {meta.get('epoch', '?')}, global step {meta.get('global_step', '?')}",
        f"- official run name / version (from the checkpoint callback's folder): "
        f"{meta.get('official_run_name', 'not recorded')} / {meta.get('official_version', 'not recorded')}",
        "",
        "## Inferred configuration",
        "",
        f"`NACNet({', '.join(f'{k}={v!r}' for k, v in arch.items())})`: {meta['num_parameters']:,} parameters.",
        "",
        "- sizes: read from the tensor shapes (`dim` from the first set layer, residual and NAC blocks counted)",
        f"- **stage {stage}** ({'noise-free: noise head muted' if stage == 1 else 'noise head active'}): "
        f"{meta['stage_source']}",
        f"- noise scale {meta['noise_scale']:g}: {meta['noise_scale_source']}",
    ]
    for a in meta.get("assumed", []):
        lines.append(f"- assumed: {a}")
    for h in meta.get("hints", []):
        lines.append(f"- note: {h}")
    d = meta.get("dropped", {})
    lines += [
        "",
        "## What the conversion changed",
        "",
        f"- dropped: {', '.join(f'`{h}`' for h in d.get('heads', [])) or 'nothing (no unused heads in the file)'} "
        f"({d.get('keys', 0)} tensors, {d.get('values', 0):,} values): {d.get('why', '')}",
        f"- {meta['sign_convention']}",
        "- optimizer, scheduler, loop and callback states are not kept (inference only)",
        "",
        "## Use",
        "",
        "```python",
        "import nacnet",
        f'model = nacnet.load_pretrained("{out_name}")',
        "```",
        "",
        f"CLI: `--weights {out_name}`. The matches must be of the kind the model was trained on: a SIFT model "
        "expects SIFT-2000 nearest-neighbour matches (what `nacnet.match_images` makes), a SuperPoint model "
        "SuperPoint matches made the same way (nacnet does not compute them: pass your own keypoints to "
        '`estimate_relative_pose`). See docs/usage.md, "Using the authors\' models".',
        "",
        "## Cite",
        "",
        "```bibtex",
        meta.get("citation", CITATION),
        "```",
        "",
        f"Licence: {meta.get('licence', '')}.",
        "",
    ]
    return "\n".join(lines)


def convert_file(
    src: str | os.PathLike, out: str | os.PathLike, *, stage: int | None = None, noise_scale: float | None = None
) -> tuple[Path, Path, dict[str, Any]]:
    """``nacnet convert``: write ``out`` (a nacnet weights file) and its model card ``out.md``.

    Returns ``(weights_path, card_path, weights_dict)``. Both files are written atomically.
    """
    out = Path(out).expanduser()
    obj = read_official(src, stage=stage, noise_scale=noise_scale, warn=False)
    obj["meta"]["converted_at"] = _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    model = NACNet(**obj["model_conf"])
    model.load_state_dict(obj["state_dict"], strict=True)
    save_weights(model, out, obj["meta"])
    card = out.with_suffix(".md")
    atomic_write_text(card, model_card(obj["meta"], obj["model_conf"], out.name))
    return out, card, obj
