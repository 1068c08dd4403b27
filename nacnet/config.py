"""Training configuration: defaults <- YAML file <- ``key=value`` overrides.

The whole schema, with every key's default and meaning, is :data:`DEFAULT_CONFIG` below (the
``model`` and ``loss`` sections are the model's and the loss's own defaults,
:data:`nacnet.models.nacnet.default_conf` and :data:`nacnet.losses.default_loss_conf`, where each
key is commented). Resolution, in order (:func:`load_config`):

1. the YAML file (a path, or the name of a shipped config in ``nacnet/configs/``, e.g.
   ``cpu-stage1``); a file may start from another with ``base: <name or path>`` (paths relative
   to the file's folder); the file's keys are merged into the base's, mappings recursively;
2. ``key=value`` overrides with dotted keys (``train.lr=3e-4``, ``model.dim=64``); values are
   parsed as YAML scalars / flow collections (``3e-4`` is a float, ``[1, 2]`` a list, ``null``
   None, ``true`` a bool);
3. merged onto :data:`DEFAULT_CONFIG`: a key that is not in the defaults, at any level, is a
   ``ValueError`` naming the key and its close matches (``train.lrr`` -> did you mean
   ``train.lr``?). The data *sources* are user-named mappings (``data.train.sources.<name>``);
   each one is checked against the schema of its ``type`` (:data:`SOURCE_SCHEMAS`);
4. ``${VAR}`` and ``${VAR:-default}`` in string values are expanded from the environment (an
   unset variable without a default is an error), so data paths are never tied to the
   repository layout (``${NACNET_DATA:-data}/yfcc-sift-2000-train.hdf5``).

The resolved config (a plain dict) is what the trainer uses and what it saves, as YAML, beside
every checkpoint (:func:`save_config`).
"""

from __future__ import annotations

import copy
import difflib
import os
import re
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import fields
from pathlib import Path
from typing import Any

import yaml

from nacnet.data.augment import Augment
from nacnet.data.rendered import RenderedConfig
from nacnet.data.synthetic import SyntheticConfig
from nacnet.io import atomic_write_text
from nacnet.losses import default_loss_conf
from nacnet.models.nacnet import default_conf as default_model_conf

CONFIG_DIR = Path(__file__).resolve().parent / "configs"

# Keys whose value is a mapping of user-chosen names (each checked by its own schema).
_FREE_MAPPINGS = ("data.train.sources", "data.val.sources")

DEFAULT_CONFIG: dict[str, Any] = {
    "name": "nacnet",  # run name: shown in logs, TensorBoard and the weights' meta
    "seed": 0,  # seeds python / numpy / torch and the data schedule
    "model": dict(default_model_conf),  # NACNet(**model); keys: nacnet.models.nacnet.default_conf
    "loss": dict(default_loss_conf),  # NACNetLoss(**loss); keys: nacnet.losses.default_loss_conf
    "data": {
        "root": "${NACNET_SHARED_DATA:-../shared/data}",  # root of the image-pair set folders
        # (``image_pairs`` sources whose ``root`` is null use it)
        "precompute": False,  # compute every sample of the synthetic / image_pairs sources (with
        # cache: true; training and validation) once at the start and keep them in memory, read
        # from / written to a disk cache, so no step computes labels (nacnet.data.precompute);
        # the deprecated name ``prepare`` is accepted (DEPRECATED_KEYS)
        "precompute_cache_dir": None,  # where precomputed samples are cached (null = $NACNET_CACHE
        # or ~/.cache/nacnet; entries under train-samples/); deprecated name ``prepare_cache_dir``
        "train": {
            "sources": {},  # name -> source (SOURCE_SCHEMAS); mixed by their ``weight``
            "max_matches": 0,  # random subset of at most this many matches per pair (0 = all)
            "clean_inliers": False,  # stage 1: GT inliers of the input replaced by x_clean
            "augment": None,  # nacnet.data.augment.Augment(**augment) per sample; null = none
        },
        "val": {
            "sources": {},  # name -> source; all their pairs, in order (weights unused)
            "max_pairs": 0,  # use the first this many pairs of each source (0 = all)
            "max_matches": 0,  # as train.max_matches, fixed subset per pair (0 = all)
            "batch_size": 8,  # pairs per validation forward pass
        },
    },
    "train": {
        "steps": 1000,  # optimizer steps in all (the unit of every schedule below)
        "batch_size": 32,  # global batch in pairs (split evenly over DDP processes)
        "lr": 1e-4,  # Adam learning rate
        "lr_milestones": [],  # steps after which the lr is multiplied by lr_gamma
        "lr_gamma": 0.1,  # lr factor at each milestone
        "adam_betas": [0.9, 0.999],  # Adam betas
        "adam_eps": 1e-8,  # Adam epsilon
        "weight_decay": 0.0,  # Adam (L2) weight decay
        "ema_decay": 0.0,  # decay of an exponential moving average of the weights (0 = off); with it,
        # each validation also scores the average (metrics "ema/..."), snapshots keep it under
        # snapshots/ema/ and the run ends with ema.pt beside weights.pt (the raw model)
        "grad_clip": 0.5,  # max global gradient norm (0 = no clipping)
        "model_loss_start": 0,  # steps trained on the classification loss alone before the
        # model (and noise) losses are switched on (OANet's geometry-loss warm-up)
        "loss_schedule": [],  # loss changes during training: a list of mappings, each with a
        # ``step`` and loss keys (e.g. {step: 2000, beta_in: 3.0}); from that step on those keys
        # override the ``loss`` section (later entries win)
        "init_from": None,  # weights or checkpoint to start from (weights only; fresh optimizer)
        "device": "auto",  # "auto" (CUDA if available, else CPU), "cpu", "cuda", "cuda:1", ...
        "num_workers": 0,  # DataLoader worker processes per training process (0 = in-process)
        "threads": 0,  # torch intra-op threads per process (0 = torch's default); see
        # docs/training.md for OMP_WAIT_POLICY on shared machines
        "deterministic": True,  # torch.use_deterministic_algorithms (warn-only on CUDA)
        "precision": "fp32",  # "fp32" or "bf16": the network's set layers under bf16 autocast
        # (AMX CPUs, bf16 GPUs; geometry stays float32/float64, see nacnet.models.nacnet); a run
        # may be resumed with the other precision (weights and optimizer state are float32)
        "compile": False,  # torch.compile the NAC blocks (NACNet.set_compile; inductor, CPU and
        # CUDA): a one-time compile at the first step, then faster steps; eager where unavailable
        "log_every": 10,  # steps between scalar logs (TensorBoard, tqdm postfix)
        "val_every": 500,  # steps between validations (0 = only at the end)
        "checkpoint_every": 100,  # steps between writes of last.pt
        "snapshots": False,  # also keep the weights of every validated step (out_dir/snapshots/)
        "select_metric": "mAP@5",  # validation metric that picks best.pt (higher is better);
        # "mAP@5" is over all validation pairs, "<source>/mAP@5" over one source
        "out_dir": "${NACNET_RUNS:-runs}/nacnet",  # run folder (config, checkpoints, logs)
        "tensorboard": True,  # write TensorBoard event files under out_dir/tb
        "progress": True,  # tqdm progress bar
    },
}

# Schemas of the data sources, by ``type``.
SOURCE_SCHEMAS: dict[str, dict[str, Any]] = {
    "synthetic": {
        "type": "synthetic",
        "weight": 1.0,  # relative share in the training mix
        "num_pairs": 10000,  # pairs of the set (item i generated from (seed, i))
        "seed": 0,  # the set's seed (use different seeds for training and validation)
        "config": {},  # SyntheticConfig fields (nacnet.data.synthetic), defaults elsewhere
        "cache": True,  # keep generated samples in memory (per process)
        "generator": "numpy",  # "numpy": pairs made one by one on the CPU (the DataLoader); "torch":
        # batches made on the training device inside the training loop
        # (nacnet.data.synthetic_torch: an unbounded stream, num_pairs and cache unused)
    },
    "image_pairs": {
        "type": "image_pairs",
        "weight": 1.0,  # relative share in the training mix
        "root": None,  # folder of set folders (null = data.root) or one set folder
        "sets": [],  # set names under root ([] = every set folder found)
        "exclude": [],  # set names left out (e.g. the validation scenes)
        "max_keypoints": 2000,  # SIFT keypoints per image
        "cache_dir": None,  # SIFT feature / match cache (null = $NACNET_CACHE or ~/.cache/nacnet)
        "cache": True,  # keep samples in memory (per process)
    },
    "rendered": {
        "type": "rendered",
        "weight": 1.0,  # relative share in the training mix
        "root": None,  # photo root: set folders with images/ and photos/<name>/images (null = data.root)
        "sets": [],  # photo sets under root ([] = every set found)
        "exclude": None,  # sets left out (null = the validation scenes found under root,
        # nacnet.data.rendered.VALIDATION_SCENES; [] = none)
        "num_pairs": 10000,  # pairs of the set (item i rendered from (seed, i))
        "seed": 0,  # the set's seed
        "config": {},  # RenderedConfig fields (nacnet.data.rendered), defaults elsewhere
        "disk_cache": True,  # render each pair once into <cache_dir>/rendered/<key>/ (npz)
        "cache_dir": None,  # rendered-pair cache root (null = $NACNET_CACHE or ~/.cache/nacnet)
        "cache": True,  # also keep loaded samples in memory (per process)
    },
    "hdf5": {
        "type": "hdf5",
        "weight": 1.0,  # relative share in the training mix
        "path": None,  # OANet-layout HDF5 file (e.g. ${NACNET_DATA}/yfcc-sift-2000-train.hdf5)
        "ratio_threshold": None,  # keep matches with ratio < this (null = all, the paper's input)
        "max_matches": None,  # first this many matches per pair, after filtering (null = all)
        "mutual_only": False,  # keep mutual nearest neighbours only
        "cache_dir": None,  # ground-truth label cache (null = $NACNET_CACHE or ~/.cache/nacnet)
        "label_cache": True,  # cache the OTM labels (paper Sec. 4.1) on disk (OTM is slow on 2000-match pairs)
    },
}

SYNTHETIC_GENERATORS = ("numpy", "torch")  # values of a synthetic source's ``generator``

# Deprecated key -> its new name (same section). Read with a DeprecationWarning; the resolved
# config holds only the new name.
DEPRECATED_KEYS: dict[str, str] = {
    "data.prepare": "data.precompute",
    "data.prepare_cache_dir": "data.precompute_cache_dir",
}

_OPEN_MAPPINGS = (
    "data.train.augment",  # checked against nacnet.data.augment.Augment's fields
    "data.train.sources.*.config",  # checked against nacnet.data.synthetic.SyntheticConfig's
    "data.val.sources.*.config",
)

_ENV_RE = re.compile(r"\$\{([A-Za-z_][A-Za-z0-9_]*)(?::-([^}]*))?\}")


# ----------------------------------------------------------------------------- helpers


def close_matches_hint(key: str, options: Sequence[str]) -> str:
    """``"; did you mean 'lr'? (known keys: ...)"`` for an unknown ``key``."""
    m = difflib.get_close_matches(key, list(options), n=3, cutoff=0.5)
    hint = f"; did you mean {', '.join(repr(x) for x in m)}?" if m else ""
    return f"{hint} (known keys: {', '.join(sorted(options))})"


def _is_open(path: str) -> bool:
    """True where any keys are accepted here (checked later by their own schema or consumer)."""
    if any(path == f or path.startswith(f + ".") for f in _FREE_MAPPINGS):
        return True
    parts = path.split(".")
    for pattern in _OPEN_MAPPINGS:
        pp = pattern.split(".")
        if len(pp) == len(parts) and all(a == "*" or a == b for a, b in zip(pp, parts)):
            return True
    return False


def _check_type(path: str, default: Any, value: Any) -> Any:
    """Light type check of ``value`` against the default's type; returns the (coerced) value."""
    if default is None or value is None:
        if value is None and isinstance(default, (dict, list, bool, int, float)) and not _is_open(path):
            raise ValueError(f"config key {path!r}: expected {type(default).__name__}, got null")
        return value
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ValueError(f"config key {path!r}: expected true/false, got {value!r}")
        return value
    if isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer():
                return int(value)
            raise ValueError(f"config key {path!r}: expected an integer, got {value!r}")
        return value
    if isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"config key {path!r}: expected a number, got {value!r}")
        return float(value)
    if isinstance(default, str):
        if not isinstance(value, str):
            raise ValueError(f"config key {path!r}: expected a string, got {value!r}")
        return value
    if isinstance(default, (list, tuple)):
        if not isinstance(value, (list, tuple)):
            raise ValueError(f"config key {path!r}: expected a list, got {value!r}")
        return list(value)
    if isinstance(default, Mapping):
        if not isinstance(value, Mapping):
            raise ValueError(f"config key {path!r}: expected a mapping, got {value!r}")
        return value
    return value


def _merge(base: Any, update: Any, path: str, strict: bool) -> Any:
    """Recursively merge ``update`` into a copy of ``base``. With ``strict``, keys of mappings
    that ``base`` does not have are errors (except for open / free mappings)."""
    if not isinstance(base, Mapping) or not isinstance(update, Mapping):
        return copy.deepcopy(update)
    out = copy.deepcopy(dict(base))
    open_ = _is_open(path)
    for k, v in update.items():
        if not isinstance(k, str):
            raise ValueError(f"config key {k!r} under {path or 'the top level'!r}: keys must be strings")
        sub = f"{path}.{k}" if path else k
        if k in out:
            if strict and not open_:
                v = _check_type(sub, out[k], v)
            if isinstance(out[k], Mapping) and isinstance(v, Mapping):
                out[k] = _merge(out[k], v, sub, strict)
            else:
                out[k] = copy.deepcopy(v)
        elif not strict or open_:
            out[k] = copy.deepcopy(v)
        else:
            raise ValueError(f"unknown config key {sub!r}{close_matches_hint(k, list(out))}")
    return out


def _check_sources(conf: dict[str, Any]) -> None:
    for split in ("train", "val"):
        sources = conf["data"][split]["sources"]
        if not isinstance(sources, Mapping):
            raise ValueError(f"config key 'data.{split}.sources': expected a mapping name -> source, got {sources!r}")
        for name in list(sources):
            path = f"data.{split}.sources.{name}"
            src = sources[name]
            if not isinstance(src, Mapping):
                raise ValueError(f"config key {path!r}: expected a mapping with a 'type', got {src!r}")
            kind = src.get("type")
            if kind not in SOURCE_SCHEMAS:
                raise ValueError(f"config key {path}.type: expected one of {sorted(SOURCE_SCHEMAS)}, got {kind!r}")
            schema = SOURCE_SCHEMAS[kind]
            for k in src:
                if k not in schema:
                    raise ValueError(
                        f"unknown config key '{path}.{k}' for a {kind!r} source{close_matches_hint(k, list(schema))}"
                    )
            merged = copy.deepcopy(schema)
            for k, v in src.items():
                merged[k] = _check_type(f"{path}.{k}", schema[k], v) if schema[k] is not None else v
            if kind == "synthetic":
                known = [f.name for f in fields(SyntheticConfig)]
                for k in merged["config"]:
                    if k not in known:
                        raise ValueError(f"unknown config key '{path}.config.{k}'{close_matches_hint(k, known)}")
                if merged["generator"] not in SYNTHETIC_GENERATORS:
                    raise ValueError(
                        f"config key {path}.generator: expected one of {list(SYNTHETIC_GENERATORS)}, "
                        f"got {merged['generator']!r}"
                    )
            if kind == "rendered":
                known = [f.name for f in fields(RenderedConfig)]
                if not isinstance(merged["config"], Mapping):
                    raise ValueError(
                        f"config key {path}.config: expected a mapping of RenderedConfig fields, "
                        f"got {merged['config']!r}"
                    )
                for k in merged["config"]:
                    if k not in known:
                        raise ValueError(f"unknown config key '{path}.config.{k}'{close_matches_hint(k, known)}")
                if merged["exclude"] is not None and not isinstance(merged["exclude"], list):
                    raise ValueError(
                        f"config key {path}.exclude: expected a list of set names or null, got {merged['exclude']!r}"
                    )
            if isinstance(merged.get("weight"), float) and merged["weight"] < 0:
                raise ValueError(f"config key {path}.weight: must be >= 0, got {merged['weight']}")
            sources[name] = merged


def expand_env(value: Any, path: str = "") -> Any:
    """Expand ``${VAR}`` / ``${VAR:-default}`` in every string of a (nested) config value."""
    if isinstance(value, str):

        def sub(m: re.Match) -> str:
            var, default = m.group(1), m.group(2)
            env = os.environ.get(var)
            if env is not None and (env != "" or default is None):
                return env
            if default is not None:
                return default
            raise ValueError(
                f"config key {path!r}: environment variable {var} is not set (in {value!r}; "
                f"set it or write ${{{var}:-default}})"
            )

        return _ENV_RE.sub(sub, value)
    if isinstance(value, Mapping):
        return {k: expand_env(v, f"{path}.{k}" if path else str(k)) for k, v in value.items()}
    if isinstance(value, list):
        return [expand_env(v, f"{path}[{i}]") for i, v in enumerate(value)]
    return value


def parse_value(text: str) -> Any:
    """Parse an override value as a YAML scalar or flow collection (``3e-4``, ``[1, 2]``, ``null``).

    YAML 1.1 reads ``3e-4`` as a string; numbers in exponent notation are parsed as floats here.
    """
    try:
        v = yaml.safe_load(text) if text.strip() else ""
    except yaml.YAMLError as exc:
        raise ValueError(f"cannot parse override value {text!r}: {exc}") from None
    if isinstance(v, str):
        try:
            return float(v) if re.fullmatch(r"[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)", v.strip()) else v
        except ValueError:
            return v
    return v


def _fix_floats(value: Any) -> Any:
    """YAML 1.1 reads ``1e-4`` (no dot) as a string; make such strings floats."""
    if isinstance(value, str) and re.fullmatch(r"[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)", value.strip()):
        return float(value)
    if isinstance(value, Mapping):
        return {k: _fix_floats(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_fix_floats(v) for v in value]
    return value


def parse_overrides(overrides: Sequence[str]) -> dict[str, Any]:
    """``["train.lr=3e-4", "model.dim=64"]`` -> nested dict ``{"train": {"lr": 3e-4}, ...}``."""
    out: dict[str, Any] = {}
    for item in overrides:
        if "=" not in item:
            raise ValueError(f"override {item!r}: expected key=value with a dotted key (e.g. train.lr=3e-4)")
        key, text = item.split("=", 1)
        key = key.strip()
        parts = key.split(".")
        if not key or any(not p for p in parts):
            raise ValueError(f"override {item!r}: invalid key {key!r}")
        node = out
        for p in parts[:-1]:
            nxt = node.setdefault(p, {})
            if not isinstance(nxt, dict):
                raise ValueError(f"override {item!r}: {p!r} was given a value by an earlier override")
            node = nxt
        node[parts[-1]] = parse_value(text)
    return out


def config_path(name_or_path: str | os.PathLike) -> Path:
    """Path of a config file, or of the shipped config of that name (``cpu-stage1``)."""
    p = Path(name_or_path).expanduser()
    if p.is_file():
        return p
    if p.suffix in (".yaml", ".yml") or os.sep in str(name_or_path):
        raise FileNotFoundError(f"config file not found: {p}")
    shipped = CONFIG_DIR / f"{name_or_path}.yaml"
    if shipped.is_file():
        return shipped
    raise FileNotFoundError(
        f"no config file {str(name_or_path)!r} and no shipped config of that name "
        f"(shipped: {', '.join(list_configs()) or 'none'})"
    )


def list_configs() -> list[str]:
    """Names of the shipped configs (``nacnet/configs/*.yaml``)."""
    return sorted(p.stem for p in CONFIG_DIR.glob("*.yaml"))


def read_yaml(path: str | os.PathLike, _seen: tuple[Path, ...] = ()) -> dict[str, Any]:
    """Read a config file, following ``base:`` (merged, the file's keys win). No checks."""
    p = config_path(path).resolve()
    if p in _seen:
        raise ValueError(f"config {p}: 'base' chain loops ({' -> '.join(str(s) for s in _seen)})")
    try:
        conf = yaml.safe_load(p.read_text(encoding="utf-8"))
    except yaml.YAMLError as exc:
        raise ValueError(f"config {p}: not valid YAML ({exc})") from None
    if conf is None:
        conf = {}
    if not isinstance(conf, dict):
        raise ValueError(f"config {p}: expected a mapping at the top level, got {type(conf).__name__}")
    conf = _rename_deprecated(_fix_floats(conf), f"config {p}")
    base = conf.pop("base", None)
    if base is None:
        return conf
    if not isinstance(base, str):
        raise ValueError(f"config {p}: 'base' must be a config name or path, got {base!r}")
    bp = Path(base).expanduser()
    if not bp.is_absolute() and (p.parent / bp).is_file():
        bp = p.parent / bp
    elif not bp.is_file():
        bp = Path(base)  # a shipped name
    return _merge(read_yaml(bp, _seen + (p,)), conf, "", strict=False)


def resolve_config(
    conf: Mapping[str, Any] | None = None, overrides: Sequence[str] | Mapping[str, Any] = ()
) -> dict[str, Any]:
    """Merge ``conf`` (a raw config dict) and ``overrides`` onto the defaults, check the keys and
    types, fill the data sources' defaults and expand environment variables."""
    if conf is not None and not isinstance(conf, Mapping):
        raise ValueError(f"config: expected a mapping, got {type(conf).__name__}")
    ov = parse_overrides(overrides) if not isinstance(overrides, Mapping) else dict(overrides)
    raw = _rename_deprecated(_fix_floats(dict(conf or {})), "the config")
    out = _merge(DEFAULT_CONFIG, raw, "", strict=True)
    out = _merge(out, _rename_deprecated(ov, "the overrides"), "", strict=True)
    _check_sources(out)
    out = expand_env(out)
    _check_values(out)
    return out


def _rename_deprecated(conf: dict[str, Any], where: str) -> dict[str, Any]:
    """``conf`` (a raw config or overrides) with the :data:`DEPRECATED_KEYS` renamed to their new
    names, each with a :exc:`DeprecationWarning`. Both names in one mapping: an error if their
    values differ (a later file or the overrides may still set either name)."""
    out = conf
    for old, new in DEPRECATED_KEYS.items():
        *parents, old_leaf = old.split(".")
        new_leaf = new.split(".")[-1]
        node: Any = out
        for p in parents:
            node = node.get(p) if isinstance(node, Mapping) else None
        if not isinstance(node, Mapping) or old_leaf not in node:
            continue
        warnings.warn(
            f"config key {old!r} is deprecated (in {where}); use {new!r} (the in-memory 'prepare' "
            "step is now called 'precompute'; 'nacnet prepare' writes HDF5 files)",
            DeprecationWarning,
            stacklevel=4,
        )
        if new_leaf in node and node[new_leaf] != node[old_leaf]:
            raise ValueError(
                f"config keys {old!r} (deprecated) and {new!r} are both set, to different values "
                f"({node[old_leaf]!r}, {node[new_leaf]!r}) in {where}; keep only {new!r}"
            )
        if out is conf:
            out = copy.deepcopy(dict(conf))
        node = out
        for p in parents:
            child = dict(node[p])
            node[p] = child
            node = child
        node[new_leaf] = node.pop(old_leaf)
    return out


def _check_values(conf: dict[str, Any]) -> None:
    t = conf["train"]
    for key in ("steps", "batch_size"):
        if t[key] < 1:
            raise ValueError(f"config key 'train.{key}': must be >= 1, got {t[key]}")
    for key in ("log_every", "checkpoint_every"):
        if t[key] < 1:
            raise ValueError(f"config key 'train.{key}': must be >= 1, got {t[key]}")
    for key in ("val_every", "num_workers", "threads", "model_loss_start"):
        if t[key] < 0:
            raise ValueError(f"config key 'train.{key}': must be >= 0, got {t[key]}")
    if not isinstance(t["precision"], str) or t["precision"].lower() not in ("fp32", "bf16"):
        raise ValueError(f"config key 'train.precision': expected 'fp32' or 'bf16', got {t['precision']!r}")
    t["precision"] = t["precision"].lower()
    if t["lr"] <= 0:
        raise ValueError(f"config key 'train.lr': must be > 0, got {t['lr']}")
    if isinstance(t["ema_decay"], bool) or not 0.0 <= t["ema_decay"] < 1.0:
        raise ValueError(
            f"config key 'train.ema_decay': expected a number in [0, 1) (0 = no average; "
            f"e.g. 0.999), got {t['ema_decay']!r}"
        )
    if t["grad_clip"] < 0:
        raise ValueError(f"config key 'train.grad_clip': must be >= 0, got {t['grad_clip']}")
    if any(isinstance(m, bool) or not isinstance(m, int) or m < 1 for m in t["lr_milestones"]):
        raise ValueError(
            f"config key 'train.lr_milestones': expected a list of positive step numbers, got {t['lr_milestones']!r}"
        )
    if len(t["adam_betas"]) != 2:
        raise ValueError(f"config key 'train.adam_betas': expected two numbers, got {t['adam_betas']!r}")
    for split in ("train", "val"):
        if conf["data"][split]["max_matches"] < 0:
            raise ValueError(f"config key 'data.{split}.max_matches': must be >= 0")
    if conf["data"]["val"]["batch_size"] < 1 or conf["data"]["val"]["max_pairs"] < 0:
        raise ValueError("config keys 'data.val.batch_size' >= 1 and 'data.val.max_pairs' >= 0 expected")
    _check_loss_schedule(t["loss_schedule"])
    aug = conf["data"]["train"]["augment"]
    if aug is not None and not isinstance(aug, Mapping):
        raise ValueError(f"config key 'data.train.augment': expected a mapping or null, got {aug!r}")
    known = [f.name for f in fields(Augment)]
    for k in aug or {}:
        if k not in known:
            raise ValueError(f"unknown config key 'data.train.augment.{k}'{close_matches_hint(k, known)}")


def _check_loss_schedule(schedule: Any) -> None:
    for i, entry in enumerate(schedule):
        where = f"config key 'train.loss_schedule[{i}]'"
        if not isinstance(entry, Mapping):
            raise ValueError(f"{where}: expected a mapping with 'step' and loss keys, got {entry!r}")
        step = entry.get("step")
        if isinstance(step, bool) or not isinstance(step, int) or step < 0:
            raise ValueError(f"{where}: 'step' must be a non-negative integer, got {step!r}")
        for k, v in entry.items():
            if k == "step":
                continue
            if k not in default_loss_conf:
                raise ValueError(
                    f"unknown config key 'train.loss_schedule[{i}].{k}' (a loss key)"
                    f"{close_matches_hint(k, list(default_loss_conf))}"
                )
            entry[k] = _check_type(f"train.loss_schedule[{i}].{k}", default_loss_conf[k], v)


def load_config(
    path: str | os.PathLike | None = None, overrides: Sequence[str] | Mapping[str, Any] = ()
) -> dict[str, Any]:
    """The resolved config from a YAML file (path or shipped name; None = defaults only) and
    ``key=value`` overrides. See the module docstring for the order and the checks.

    Raises:
        FileNotFoundError: no such file or shipped config.
        ValueError: invalid YAML, an unknown key (with close matches), a wrong type, an unset
            environment variable.
    """
    raw = read_yaml(path) if path is not None else {}
    return resolve_config(raw, overrides)


def save_config(conf: Mapping[str, Any], path: str | os.PathLike) -> Path:
    """Write a resolved config as YAML, atomically (temp file in the same folder + os.replace)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    text = yaml.safe_dump(_plain(conf), sort_keys=False, default_flow_style=None)
    atomic_write_text(p, text, fsync=True)
    return p


def _plain(v: Any) -> Any:
    if isinstance(v, Mapping):
        return {str(k): _plain(u) for k, u in v.items()}
    if isinstance(v, (list, tuple)):
        return [_plain(u) for u in v]
    return v


def diff_configs(a: Mapping[str, Any], b: Mapping[str, Any], path: str = "") -> list[str]:
    """Dotted keys whose values differ between two resolved configs."""
    out = []
    for k in sorted(set(a) | set(b), key=str):
        sub = f"{path}.{k}" if path else str(k)
        va, vb = a.get(k, "<missing>"), b.get(k, "<missing>")
        if isinstance(va, Mapping) and isinstance(vb, Mapping):
            out += diff_configs(va, vb, sub)
        elif va != vb:
            out.append(sub)
    return out
