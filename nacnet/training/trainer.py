"""The training loop: :func:`train` (what ``nacnet train`` runs).

One optimizer step per global batch (``train.batch_size`` pairs, split evenly over the DDP
processes); every schedule is in steps. Per step:

1. forward the batch, :class:`nacnet.losses.NACNetLoss` with the ``loss`` section as changed by
   ``train.loss_schedule`` up to this step (:func:`loss_conf_at`; classification only during the
   first ``train.model_loss_start`` steps);
2. backward, global gradient norm clipped at ``train.grad_clip``;
3. if the loss or the gradient norm is not finite (on any rank: the flag is all-reduced so the
   ranks stay in sync), the optimizer step is skipped, counted and logged; otherwise Adam steps;
4. the learning-rate schedule (x ``lr_gamma`` after each of ``lr_milestones``) advances; a
   skipped step still counts as a step, so the schedule stays tied to the data position.

Every ``checkpoint_every`` steps ``last.pt`` is written atomically (rank 0; the other ranks wait
at a barrier); every ``val_every`` steps and at the end the model is validated (rank 0) and
``best.pt`` written when ``select_metric`` improves. At the end ``weights.pt`` (the final model,
:func:`nacnet.pretrained.save_weights`) and ``summary.json``. With ``train.ema_decay`` = d > 0
an exponential moving average of the weights is kept beside the model (rank 0,
:class:`torch.optim.swa_utils.AveragedModel`: after each optimizer step that was not skipped,
``ema <- d * ema + (1 - d) * w``, starting from the weights after the first step); each
validation also scores it (metrics ``ema/<name>``), snapshots keep it under ``snapshots/ema/``,
``last.pt`` carries it and the run ends with ``ema.pt``. It never changes the training itself.
The run folder also holds ``config.yaml`` (the resolved config), ``metrics.jsonl`` (validations
and skipped steps), ``train.log`` and TensorBoard events under ``tb/``.

``resume=True`` continues from ``last.pt`` exactly: model, optimizer, scheduler, step (= data
position, :mod:`nacnet.data.mix`), RNG states, best metric, skipped-step count. An interrupted
run resumed this way ends with the same weights as an uninterrupted one (bit-identical on CPU in
our tests, with the same number of threads).
"""

from __future__ import annotations

import json
import logging
import os
import platform
import random
import resource
import sys
import time
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from nacnet.config import diff_configs, save_config
from nacnet.data.sample import to_device
from nacnet.data.sources import (
    DEFERRED,
    build_train_dataset,
    build_train_loader,
    build_val_batches,
    complete_batch,
    deferred_streams,
)
from nacnet.losses import NACNetLoss
from nacnet.models.nacnet import NACNet, bf16_supported
from nacnet.training import checkpoint as ckpt
from nacnet.training import distributed as ddp
from nacnet.training.validation import validate

LOGGER = logging.getLogger("nacnet.training")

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


class _TqdmHandler(logging.Handler):
    def emit(self, record: logging.LogRecord) -> None:
        from tqdm.auto import tqdm

        try:
            tqdm.write(self.format(record), file=sys.stderr)
        except Exception:  # pragma: no cover - logging must never break training
            self.handleError(record)


def _setup_logging(out_dir: Path, is_main: bool) -> list[logging.Handler]:
    handlers: list[logging.Handler] = []
    if not is_main:
        return handlers
    fmt = logging.Formatter("%(asctime)s %(levelname)s %(message)s", "%Y-%m-%d %H:%M:%S")
    fh = logging.FileHandler(out_dir / "train.log", encoding="utf-8")
    fh.setFormatter(fmt)
    sh = _TqdmHandler()
    sh.setFormatter(logging.Formatter("nacnet train: %(message)s"))
    for h in (fh, sh):
        LOGGER.addHandler(h)
        handlers.append(h)
    LOGGER.setLevel(logging.INFO)
    LOGGER.propagate = False
    return handlers


def seed_everything(seed: int) -> None:
    """Seed python, numpy and torch (CPU and CUDA) global generators."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def _lr_factor(milestones: list[int], gamma: float):
    ms = sorted(milestones)

    def factor(step: int) -> float:
        return gamma ** sum(1 for m in ms if step >= m)

    return factor


def build_optimizer(
    model: torch.nn.Module, tc: Mapping[str, Any]
) -> tuple[list[torch.nn.Parameter], torch.optim.Optimizer, torch.optim.lr_scheduler.LambdaLR]:
    """The trainer's optimizer over ``model``'s trainable parameters, from the ``train`` section
    ``tc``: Adam (``lr``, ``adam_betas``, ``adam_eps``, ``weight_decay``) and a per-step schedule
    that multiplies the lr by ``lr_gamma`` at each of ``lr_milestones`` (the official code's
    ``MultiStepLR``, counted in steps). Returns ``(params, optimizer, scheduler)``."""
    params = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.Adam(
        params, lr=tc["lr"], betas=tuple(tc["adam_betas"]), eps=tc["adam_eps"], weight_decay=tc["weight_decay"]
    )
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, _lr_factor(tc["lr_milestones"], tc["lr_gamma"]))
    return params, optimizer, scheduler


def train_step(
    net: torch.nn.Module,
    batch: Mapping[str, Any],
    loss_fn: NACNetLoss,
    optimizer: torch.optim.Optimizer,
    params: list[torch.nn.Parameter],
    grad_clip: float,
    info: ddp.DistInfo,
) -> tuple[dict[str, torch.Tensor], torch.Tensor, bool]:
    """One optimizer step (steps 1-3 of the module docstring; the schedule and the weight
    average are the caller's).

    Forward ``batch`` (a collated batch: ``x (B, N, 4)`` normalized coordinates, ``mask``,
    ``labels``, ``x_clean``, ``E``, ``virtual``) through ``net``, ``loss_fn``, zero the gradients
    (``set_to_none``), backward, clip the global gradient 2-norm of ``params`` at ``grad_clip``
    (0: no clipping, the norm is only measured), and step ``optimizer`` unless the loss or the
    norm is non-finite on some rank (then the gradients are dropped and nothing changes).

    Returns:
        ``(losses, grad_norm, finite)``: ``loss_fn``'s dict, the gradient norm before clipping
        (0-dim tensor) and whether the optimizer stepped (the same on every rank).
    """
    pred = net(batch)
    losses = loss_fn(pred, batch)
    total = losses["total"]
    optimizer.zero_grad(set_to_none=True)
    total.backward()
    if grad_clip > 0:
        gnorm = torch.nn.utils.clip_grad_norm_(params, grad_clip)
    else:
        grads = [p.grad.detach().norm() for p in params if p.grad is not None]
        gnorm = torch.linalg.vector_norm(torch.stack(grads)) if grads else torch.zeros(())
    finite = bool(torch.isfinite(total).item()) and bool(torch.isfinite(gnorm).item())
    finite = ddp.all_true(finite, info)
    if finite:
        optimizer.step()
    else:
        optimizer.zero_grad(set_to_none=True)
    return losses, gnorm, finite


def loss_conf_at(conf: Mapping[str, Any], step: int) -> dict[str, Any]:
    """The loss config in force at ``step``: the ``loss`` section, updated by every
    ``train.loss_schedule`` entry with ``entry["step"] <= step`` (in step order, later entries
    win), with the model and noise weights 0 before ``train.model_loss_start``."""
    out = dict(conf["loss"])
    tc = conf["train"]
    for entry in sorted(tc.get("loss_schedule", []), key=lambda e: e["step"]):
        if entry["step"] <= step:
            out.update({k: v for k, v in entry.items() if k != "step"})
    if step < tc.get("model_loss_start", 0):
        out.update(weight_model=0.0, weight_noise=0.0)
    return out


def _lookup(conf: Mapping[str, Any], dotted: str) -> Any:
    node: Any = conf
    for part in dotted.split("."):
        if not isinstance(node, Mapping) or part not in node:
            return _MISSING
        node = node[part]
    return node


_MISSING = object()


def _new_key_at_default(old: Mapping[str, Any], new: Mapping[str, Any], key: str) -> bool:
    """True when ``key`` did not exist in the config of the run being resumed (a key added to the
    schema by a later nacnet version) and has its default value now: it cannot change the result,
    so a long run survives upgrades of the code between its pieces."""
    from nacnet.config import DEFAULT_CONFIG, SOURCE_SCHEMAS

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


def _unwrap(model: torch.nn.Module) -> NACNet:
    return getattr(model, "module", model)  # type: ignore[return-value]


def _init_from(model: NACNet, path: str) -> None:
    """Load the weights of ``path`` into ``model`` (same architecture). One difference is
    allowed: ``model`` reads side-information channels (``model.side_info``) that the source
    model lacks. The source's input set layers are then widened with zero columns for the new
    channels, so the new model starts as exactly the source's function of the coordinates."""
    from nacnet.pretrained import read_weights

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


def _cpu_state(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    """A detached CPU copy of ``module.state_dict()`` (what checkpoints store)."""
    return {k: v.detach().cpu().clone() for k, v in module.state_dict().items()}


def export_model(model: NACNet) -> NACNet:
    """The model as a weights file should hold it. Weights files do not record ``mute_noise``
    (:func:`nacnet.pretrained.save_weights`), so for a model trained with muted noise heads
    (stage 1) a copy is returned whose noise heads' output layers are zero: ``delta = 0``
    exactly, the muted model's behaviour, with ``mute_noise`` off."""
    import copy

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


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


def _read_jsonl(path: Path, max_step: int) -> list[dict[str, Any]]:
    if not path.is_file():
        return []
    rows = []
    for line in path.read_text(encoding="utf-8").splitlines():
        try:
            r = json.loads(line)
        except json.JSONDecodeError:
            continue  # a line cut by a kill
        if int(r.get("step", 0)) <= max_step:
            rows.append(r)
    return rows


def _write_jsonl(path: Path, rows: list[dict[str, Any]]) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text("".join(json.dumps(r) + "\n" for r in rows), encoding="utf-8")
    os.replace(tmp, path)


def _append_jsonl(path: Path, row: dict[str, Any]) -> None:
    with open(path, "a", encoding="utf-8") as f:
        f.write(json.dumps(row) + "\n")


def train(conf: Mapping[str, Any], out_dir: str | os.PathLike | None = None, resume: bool = False) -> dict[str, Any]:
    """Train NACNet with a resolved config (:func:`nacnet.config.load_config`).

    Args:
        conf: the resolved config.
        out_dir: run folder (default ``conf["train"]["out_dir"]``).
        resume: continue from ``out_dir/last.pt`` if it exists (else start from scratch, with a
            log message), after checking that the config matches the saved one (up to
            :data:`RESUME_MUTABLE` keys).
    Returns:
        The run summary (also written to ``out_dir/summary.json`` by rank 0): steps, wall time,
        throughput (pairs/s), peak memory, skipped steps, best metric and step, final
        validation metrics, paths of the outputs.
    """
    conf = json.loads(json.dumps(conf))  # a plain, private copy
    tc = conf["train"]
    out = Path(os.path.expanduser(str(out_dir if out_dir is not None else tc["out_dir"])))
    conf["train"]["out_dir"] = str(out)
    info = ddp.setup(tc["device"])
    handlers: list[logging.Handler] = []
    # global torch settings changed by a run, restored afterwards (train() may run in-process)
    saved = (
        torch.get_num_threads(),
        torch.are_deterministic_algorithms_enabled(),
        torch.is_deterministic_algorithms_warn_only_enabled(),
    )
    try:
        if info.is_main:
            out.mkdir(parents=True, exist_ok=True)
            ckpt.remove_stale_temp(out)
        ddp.barrier(info)
        handlers = _setup_logging(out, info.is_main)
        return _train(conf, out, resume, info)
    finally:
        for h in handlers:
            LOGGER.removeHandler(h)
            h.close()
        torch.set_num_threads(saved[0])
        torch.use_deterministic_algorithms(saved[1], warn_only=saved[2])
        ddp.teardown(info)


def _train(conf: dict[str, Any], out: Path, resume: bool, info: ddp.DistInfo) -> dict[str, Any]:
    tc = conf["train"]
    device = info.device
    if tc["batch_size"] % info.world_size:
        raise ValueError(
            f"train.batch_size={tc['batch_size']} is not divisible by the number of processes ({info.world_size})"
        )
    if tc["threads"] > 0:
        torch.set_num_threads(tc["threads"])
    if tc["deterministic"]:
        if device.type == "cuda":
            os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
        torch.use_deterministic_algorithms(True, warn_only=device.type != "cpu")
    seed_everything(conf["seed"])

    # --- resume or fresh start
    last_path = out / ckpt.LAST
    state: dict[str, Any] | None = None
    if resume:
        if last_path.is_file():
            state = ckpt.load_checkpoint(last_path)
            diff = [
                k
                for k in diff_configs(state["config"], conf)
                if k not in RESUME_MUTABLE and not _new_key_at_default(state["config"], conf, k)
            ]
            if diff:
                raise ValueError(
                    f"--resume: the config differs from the one of {last_path} in {diff}; "
                    "resume with the same config (or start a new run folder)"
                )
        elif info.is_main:
            LOGGER.info("--resume: no %s yet, starting from scratch", last_path)
    elif last_path.is_file():
        raise ValueError(
            f"{out} already holds a run ({last_path}); pass --resume to continue it, or choose "
            "another output folder (--out)"
        )

    model = NACNet(**conf["model"])
    if state is None and tc["init_from"]:
        _init_from(model, tc["init_from"])
        if info.is_main:
            LOGGER.info("initialised from %s (weights only; fresh optimizer and schedule)", tc["init_from"])
    if state is not None:
        model.load_state_dict(state["model"], strict=True)
    model.to(device)
    model.set_precision(tc["precision"])
    ema = None
    if tc["ema_decay"] > 0 and info.is_main:  # before set_compile: the average is evaluated eagerly
        from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn

        ema = AveragedModel(model, multi_avg_fn=get_ema_multi_avg_fn(tc["ema_decay"]))
        if state is not None:  # same ema_decay as the checkpoint's run (checked above), so it holds one
            ema.load_state_dict(state["ema"])
    if tc["compile"]:
        model.set_compile(True)  # one warning and eager where torch.compile is unavailable
    if tc["precision"] == "bf16" and not bf16_supported(device):
        if device.type != "cpu":
            raise ValueError(f"train.precision=bf16: {device} has no bf16 support; use train.precision=fp32")
        if info.is_main:
            LOGGER.warning(
                "train.precision=bf16: this CPU has no bf16 matrix instructions (AMX / AVX512-BF16); "
                "bf16 is emulated and likely slower than fp32"
            )
    net: torch.nn.Module = model
    if info.enabled:
        from torch.nn.parallel import DistributedDataParallel

        net = DistributedDataParallel(
            model, device_ids=[device.index] if device.type == "cuda" else None, find_unused_parameters=True
        )
    params, optimizer, scheduler = build_optimizer(model, tc)
    loss_fns: dict[str, NACNetLoss] = {}

    def loss_at(s: int) -> NACNetLoss:
        lc = loss_conf_at(conf, s)
        key = json.dumps(lc, sort_keys=True)
        if key not in loss_fns:
            loss_fns[key] = NACNetLoss(**lc)
        return loss_fns[key]

    loss_at(0)  # a bad loss config fails before any data is built
    for entry in tc["loss_schedule"]:
        loss_at(entry["step"])

    step, num_skipped, skipped_steps = 0, 0, []
    best = {"metric": tc["select_metric"], "value": None, "step": None}
    if state is not None:
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        step, num_skipped = int(state["step"]), int(state["num_skipped"])
        skipped_steps = list(state.get("skipped_steps", []))
        best = dict(state["best"])
        ckpt.set_rng_state(state["rng"])
        if info.is_main:
            LOGGER.info("resumed from %s at step %d", last_path, step)
    start_step = step
    if info.is_main:
        save_config(conf, out / "config.yaml")
    metrics_path = out / "metrics.jsonl"
    if info.is_main:
        _write_jsonl(metrics_path, _read_jsonl(metrics_path, step) if state is not None else [])
    del state

    # --- data
    dataset = build_train_dataset(conf)
    streams = deferred_streams(dataset)
    loader = build_train_loader(
        dataset, tc["batch_size"], tc["steps"], start_step, info.rank, info.world_size, tc["num_workers"], conf["seed"]
    )
    val_batches = build_val_batches(conf) if info.is_main and conf["data"]["val"]["sources"] else []

    writer = None
    if info.is_main and tc["tensorboard"]:
        from torch.utils.tensorboard import SummaryWriter

        writer = SummaryWriter(str(out / "tb"), purge_step=start_step if start_step > 0 else None)

    def save_last(final: bool = False) -> bool:
        """Write last.pt (rank 0); a failed periodic write (e.g. disk full) is logged and training
        goes on (the previous last.pt is intact); a failed final write raises."""
        ok = True
        if info.is_main:
            obj = {
                "format": ckpt.FORMAT,
                "format_version": ckpt.FORMAT_VERSION,
                "model": _cpu_state(model),
                "model_conf": dict(model.conf),
                "step": step,
                "optimizer": optimizer.state_dict(),
                "scheduler": scheduler.state_dict(),
                "rng": ckpt.get_rng_state(),
                "best": dict(best),
                "num_skipped": num_skipped,
                "skipped_steps": skipped_steps[:1000],
                "config": conf,
                "world_size": info.world_size,
            }
            if ema is not None:
                obj["ema"] = _cpu_state(ema)
            try:
                ckpt.atomic_save(obj, last_path)
            except OSError as exc:
                if final:
                    raise
                ok = False
                LOGGER.error(
                    "step %d: writing %s failed (%s); the previous checkpoint is intact, training goes on",
                    step,
                    last_path,
                    exc,
                )
        ddp.barrier(info)
        return ok

    def run_validation() -> dict[str, float]:
        nonlocal best
        t0 = time.time()
        metrics = validate(model, val_batches, device)
        dt = time.time() - t0
        key = tc["select_metric"]
        if key not in metrics:
            raise ValueError(
                f"train.select_metric={key!r} is not a validation metric "
                f"(available: {sorted(k for k in metrics if not k.endswith('num_pairs'))})"
            )
        value = metrics[key]
        if best["value"] is None or value > best["value"]:
            new_best = {"metric": key, "value": value, "step": step}
            try:
                ckpt.atomic_save(
                    {
                        "format": ckpt.FORMAT,
                        "format_version": ckpt.FORMAT_VERSION,
                        "model": _cpu_state(model),
                        "model_conf": dict(model.conf),
                        "step": step,
                        "best": new_best,
                        "config": conf,
                    },
                    out / ckpt.BEST,
                )
                best = new_best
            except OSError as exc:  # e.g. disk full: the previous best.pt is intact
                LOGGER.error(
                    "step %d: writing %s failed (%s); the previous best checkpoint is intact",
                    step,
                    out / ckpt.BEST,
                    exc,
                )
        ema_metrics = validate(ema.module, val_batches, device) if ema is not None and ema.n_averaged > 0 else {}
        _append_jsonl(
            metrics_path,
            {
                "step": step,
                "type": "val",
                "time_s": round(time.time() - t0, 2),
                **metrics,
                **{f"ema/{k}": v for k, v in ema_metrics.items()},
            },
        )
        if tc["snapshots"]:  # weights of every validated step, for learning curves on other data later
            from nacnet.pretrained import save_weights

            try:
                save_weights(
                    export_model(model),
                    out / "snapshots" / f"step-{step:07d}.pt",
                    meta={"step": step, "run": conf["name"], "val": metrics},
                )
                if ema_metrics:
                    save_weights(
                        export_model(ema.module),
                        out / "snapshots" / "ema" / f"step-{step:07d}.pt",
                        meta={"step": step, "run": conf["name"], "ema_decay": tc["ema_decay"], "val": ema_metrics},
                    )
            except OSError as exc:
                LOGGER.error("step %d: writing the snapshot failed (%s); training goes on", step, exc)
        if writer is not None:
            for k, v in metrics.items():
                if not k.endswith("num_pairs"):
                    writer.add_scalar(f"val/{k}", v, step)
            for k, v in ema_metrics.items():
                if not k.endswith("num_pairs"):
                    writer.add_scalar(f"val_ema/{k}", v, step)
        LOGGER.info(
            "step %d: validation %s=%.4f (best %.4f at step %s), mAP@5/10/20 %.3f/%.3f/%.3f, "
            "precision %.3f, recall %.3f, F1 %.3f, outlier confidence %.3f (%d pairs, %.1fs)",
            step,
            key,
            value,
            best["value"],
            best["step"],
            metrics["mAP@5"],
            metrics["mAP@10"],
            metrics["mAP@20"],
            metrics["precision"],
            metrics["recall"],
            metrics["f1"],
            metrics["outlier_confidence"],
            int(metrics["num_pairs"]),
            dt,
        )
        if ema_metrics:
            LOGGER.info(
                "step %d: weight average (ema_decay %g) mAP@5/10/20 %.3f/%.3f/%.3f, outlier confidence %.3f",
                step,
                tc["ema_decay"],
                ema_metrics["mAP@5"],
                ema_metrics["mAP@10"],
                ema_metrics["mAP@20"],
                ema_metrics["outlier_confidence"],
            )
        return metrics

    from tqdm.auto import tqdm

    bar = tqdm(
        total=tc["steps"],
        initial=start_step,
        desc=conf["name"],
        unit="step",
        dynamic_ncols=True,
        disable=not (tc["progress"] and info.is_main),
        file=sys.stderr,
    )
    if info.is_main:
        LOGGER.info(
            "training %s: %d parameters, steps %d..%d, global batch %d, %d process(es) on %s, out %s",
            conf["name"],
            model.num_parameters(),
            start_step,
            tc["steps"],
            tc["batch_size"],
            info.world_size,
            device,
            out,
        )
        policy = os.environ.get("OMP_WAIT_POLICY")
        LOGGER.info(
            "precision %s%s, torch threads per process %d, OMP_WAIT_POLICY=%s, load average %s",
            tc["precision"],
            ", compiled NAC blocks" if model.compiled else "",
            torch.get_num_threads(),
            policy if policy is not None else "(unset)",
            "/".join(f"{v:.2f}" for v in os.getloadavg()) if hasattr(os, "getloadavg") else "n/a",
        )
        if device.type == "cpu" and torch.get_num_threads() > 1 and (policy or "").upper() != "PASSIVE":
            LOGGER.warning(
                "%d torch threads with OpenMP's spin-wait policy: on a machine shared with other "
                "processes a step can run 10-40x slower; set OMP_WAIT_POLICY=PASSIVE before starting "
                "Python, or use train.threads=1 (with torchrun for several processes); see "
                "docs/training.md",
                torch.get_num_threads(),
            )
    t_start = time.time()
    t_log, pairs_log = time.time(), 0
    last_val: dict[str, float] = {}
    sums = torch.zeros(4, dtype=torch.float64)
    nsum = 0
    pairs_per_s = 0.0
    net.train()
    for batch in loader:
        batch = to_device(batch, device)
        if DEFERRED in batch:  # pairs of generator: torch sources, made here on the device
            batch = complete_batch(
                batch,
                streams,
                step,
                info.rank,
                info.world_size,
                device,
                conf["data"]["train"]["max_matches"],
                conf["data"]["train"]["clean_inliers"],
            )
        losses, gnorm, finite = train_step(net, batch, loss_at(step), optimizer, params, tc["grad_clip"], info)
        total = losses["total"]
        if finite:
            if ema is not None:
                ema.update_parameters(model)
        else:
            num_skipped += 1
            skipped_steps.append(step)
            if info.is_main:
                LOGGER.warning(
                    "step %d: non-finite loss (%s) or gradient norm (%s) on some rank; optimizer step "
                    "skipped (%d so far)",
                    step,
                    f"{total.item():.4g}",
                    f"{gnorm.item():.4g}",
                    num_skipped,
                )
                _append_jsonl(
                    metrics_path,
                    {"step": step, "type": "skipped", "loss": float(total.item()), "grad_norm": float(gnorm.item())},
                )
        with warnings.catch_warnings():  # "scheduler.step() before optimizer.step()" after a skipped step
            warnings.filterwarnings("ignore", message=r"Detected call of `lr_scheduler.step\(\)`")
            scheduler.step()
        step += 1
        pairs_log += tc["batch_size"]
        if step == start_step + 1 and model.compiled and info.is_main:
            LOGGER.info(
                "first step %.1f s (includes the one-time torch.compile of the NAC blocks)", time.time() - t_start
            )
        vals = torch.stack([total.detach(), losses["cls"], losses["model"], losses["noise"]]).double().cpu()
        if bool(torch.isfinite(vals).all()):
            sums += vals
            nsum += 1
        bar.update(1)

        if step % tc["log_every"] == 0 or step == tc["steps"]:
            mean = ddp.mean_over_ranks(sums / max(nsum, 1), info).cpu()
            now = time.time()
            pairs_per_s = pairs_log / max(now - t_log, 1e-9)
            t_log, pairs_log = now, 0
            lr = optimizer.param_groups[0]["lr"]
            if writer is not None:
                for name, v in zip(("total", "cls", "model", "noise"), mean.tolist()):
                    writer.add_scalar(f"train/loss_{name}", v, step)
                for k, v in losses.items():
                    if "/" in k:
                        writer.add_scalar(f"train/loss_{k}", float(v), step)
                writer.add_scalar("train/lr", lr, step)
                writer.add_scalar("train/grad_norm", float(gnorm), step)
                writer.add_scalar("train/pairs_per_s", pairs_per_s, step)
                writer.add_scalar("train/skipped_steps", num_skipped, step)
            if info.is_main:
                _append_jsonl(
                    metrics_path,
                    {
                        "step": step,
                        "type": "train",
                        "loss": mean[0].item(),
                        "cls": mean[1].item(),
                        "model": mean[2].item(),
                        "noise": mean[3].item(),
                        "lr": lr,
                        "grad_norm": float(gnorm),
                        "pairs_per_s": round(pairs_per_s, 3),
                    },
                )
            post = {"loss": f"{mean[0]:.3f}", "lr": f"{lr:.1e}", "pairs/s": f"{pairs_per_s:.1f}"}
            if last_val:
                post["val_mAP5"] = f"{last_val['mAP@5']:.3f}"
            if num_skipped:
                post["skipped"] = num_skipped
            bar.set_postfix(post, refresh=False)
            sums.zero_()
            nsum = 0

        if val_batches and ((tc["val_every"] and step % tc["val_every"] == 0) or step == tc["steps"]):
            last_val = run_validation()
        if (
            info.enabled
            and conf["data"]["val"]["sources"]
            and ((tc["val_every"] and step % tc["val_every"] == 0) or step == tc["steps"])
        ):
            ddp.barrier(info)  # the other ranks wait for rank 0's validation
        if step % tc["checkpoint_every"] == 0 and step < tc["steps"]:
            save_last()
    bar.close()
    wall = time.time() - t_start
    if val_batches and not last_val:  # e.g. resumed after the last step
        last_val = run_validation()

    save_last(final=True)
    summary: dict[str, Any] = {
        "name": conf["name"],
        "steps": step,
        "start_step": start_step,
        "steps_this_run": step - start_step,
        "wall_time_s": round(wall, 2),
        "pairs_per_s": round((step - start_step) * tc["batch_size"] / max(wall, 1e-9), 3),
        "batch_size": tc["batch_size"],
        "world_size": info.world_size,
        "device": str(device),
        "precision": tc["precision"],
        "compiled": model.compiled,
        "num_skipped": num_skipped,
        "skipped_steps": skipped_steps[:1000],
        "best": best,
        "final_val": last_val,
        "peak_rss_mb": round(_peak_rss_mb(), 1),
        "num_parameters": model.num_parameters(),
        "torch": torch.__version__,
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, {platform.system()}",
        "out_dir": str(out),
        "last": str(last_path),
        "best_checkpoint": str(out / ckpt.BEST) if (out / ckpt.BEST).is_file() else None,
    }
    if info.is_main:
        from nacnet.pretrained import save_weights

        meta = {
            "name": conf["name"],
            "steps": step,
            "batch_size": tc["batch_size"],
            "final_val": last_val,
            "best": best,
            "num_skipped": num_skipped,
            "config": conf,
        }
        summary["weights"] = str(save_weights(export_model(model), out / "weights.pt", meta=meta))
        if ema is not None and ema.n_averaged > 0:
            summary["ema_weights"] = str(
                save_weights(export_model(ema.module), out / "ema.pt", meta={**meta, "ema_decay": tc["ema_decay"]})
            )
        if writer is not None:
            writer.close()
        tmp = out / ".summary.json.tmp"
        tmp.write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
        os.replace(tmp, out / "summary.json")
        LOGGER.info(
            "done: %d steps (%d this run) in %.1fs, %.2f pairs/s, %d skipped step(s), best %s=%s at "
            "step %s, peak RSS %.0f MB",
            step,
            step - start_step,
            wall,
            summary["pairs_per_s"],
            num_skipped,
            best["metric"],
            best["value"],
            best["step"],
            summary["peak_rss_mb"],
        )
    ddp.barrier(info)
    return summary
