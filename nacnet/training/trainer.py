"""The training loop: :func:`train` (what ``nacnet train`` runs), one stage of the paper's
two-stage training (Sec. 3.2, "Training": the stage is the config, e.g. ``yfcc-stage1``).

One optimizer step per global batch (``train.batch_size`` pairs, split evenly over the DDP
processes); every schedule is in steps. Per step:

1. forward the batch, :class:`nacnet.losses.NACNetLoss` (paper Sec. 3.1, Eq. 3-7) with the
   ``loss`` section as changed by ``train.loss_schedule`` up to this step (:func:`loss_conf_at`;
   classification only during the first ``train.model_loss_start`` steps);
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

The steps of a run are the methods of ``_TrainRun`` (setup, resume, the loop step, validation,
checkpoints, summary); the run folder's logs are :mod:`nacnet.training.run_log`, the resume
rules :mod:`nacnet.training.resume`, the weights in and out :mod:`nacnet.training.model_state`.
:func:`train_step` is the step the loop runs, and the one tested against the authors' recorded
training steps (``tests/training/test_official_train_steps.py``).
"""

from __future__ import annotations

import json
import logging
import os
import platform
import random
import sys
import time
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.nn.parallel import DistributedDataParallel
from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn
from tqdm.auto import tqdm

from nacnet.config import save_config
from nacnet.data.sample import to_device
from nacnet.data.sources import (
    DEFERRED,
    build_train_dataset,
    build_train_loader,
    build_val_batches,
    complete_batch,
    deferred_streams,
)
from nacnet.io import atomic_write_text
from nacnet.losses import NACNetLoss
from nacnet.models.nacnet import NACNet, bf16_supported
from nacnet.pretrained import save_weights
from nacnet.training import checkpoint as ckpt
from nacnet.training import distributed as ddp
from nacnet.training import run_log
from nacnet.training.model_state import cpu_state, export_model, init_from, save_snapshots
from nacnet.training.resume import RESUME_MUTABLE, check_resumable
from nacnet.training.validation import validate

LOGGER = run_log.LOGGER  # the "nacnet.training" logger

# re-exported: the names of these helpers before they moved
_init_from = init_from
__all__ = [
    "RESUME_MUTABLE",
    "build_optimizer",
    "export_model",
    "loss_conf_at",
    "seed_everything",
    "train",
    "train_step",
]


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
        handlers = run_log.setup_logging(out, info.is_main)
        return _train(conf, out, resume, info)
    finally:
        for h in handlers:
            LOGGER.removeHandler(h)
            h.close()
        torch.set_num_threads(saved[0])
        torch.use_deterministic_algorithms(saved[1], warn_only=saved[2])
        ddp.teardown(info)


def _train(conf: dict[str, Any], out: Path, resume: bool, info: ddp.DistInfo) -> dict[str, Any]:
    """The run on this process once its folder and logging are set up (:class:`_TrainRun`)."""
    return _TrainRun(conf, out, resume, info).run()


class _TrainRun:
    """One call of :func:`train` on this process, after its run folder and logging are set up:
    the steps of a run as methods over explicit state (the module docstring says what each
    does). :meth:`run` calls them in order; the order of everything that draws random numbers
    (seeding, model init, RNG restore, data) is fixed there.

    State: the model (``model``; ``net``, the DDP-wrapped one; ``ema``, the weight average or
    None), ``optimizer`` / ``scheduler`` / ``params``, the data position ``step`` (=
    optimizer steps done) and ``start_step``, ``num_skipped`` / ``skipped_steps``, ``best``
    (selection metric, value, step) and ``last_val`` (the last validation's metrics).
    """

    def __init__(self, conf: dict[str, Any], out: Path, resume: bool, info: ddp.DistInfo) -> None:
        self.conf, self.tc, self.out, self.resume, self.info = conf, conf["train"], out, resume, info
        self.device = info.device
        self.last_path = out / ckpt.LAST
        self.metrics_path = out / "metrics.jsonl"
        self.loss_fns: dict[str, NACNetLoss] = {}
        self.step, self.num_skipped, self.skipped_steps = 0, 0, []
        self.best: dict[str, Any] = {"metric": self.tc["select_metric"], "value": None, "step": None}
        self.last_val: dict[str, float] = {}
        self.ema: AveragedModel | None = None
        self.writer: Any = None

    def run(self) -> dict[str, Any]:
        """Set up, train ``start_step ... train.steps``, write the outputs; the run summary."""
        self._configure_torch()
        state = self._resume_state()
        self._build_model(state)
        self._build_optimizer(state)
        self._start_files(state is not None)
        del state
        self._build_data()
        wall = self._loop()
        if self.val_batches and not self.last_val:  # e.g. resumed after the last step
            self.last_val = self._validate()
        self._save_last(final=True)
        summary = self._summary(wall)
        if self.info.is_main:
            self._write_outputs(summary, wall)
        ddp.barrier(self.info)
        return summary

    # ------------------------------------------------------------------------------ setup

    def _configure_torch(self) -> None:
        tc, device = self.tc, self.device
        if tc["batch_size"] % self.info.world_size:
            raise ValueError(
                f"train.batch_size={tc['batch_size']} is not divisible by the number of processes "
                f"({self.info.world_size})"
            )
        if tc["threads"] > 0:
            torch.set_num_threads(tc["threads"])
        if tc["deterministic"]:
            if device.type == "cuda":
                os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
            torch.use_deterministic_algorithms(True, warn_only=device.type != "cpu")
        seed_everything(self.conf["seed"])

    def _resume_state(self) -> dict[str, Any] | None:
        """``last.pt`` of a resumed run (its config checked), else None; an error for a new run
        in a folder that holds one."""
        if self.resume:
            if self.last_path.is_file():
                state = ckpt.load_checkpoint(self.last_path)
                check_resumable(state["config"], self.conf, self.last_path)
                return state
            if self.info.is_main:
                LOGGER.info("--resume: no %s yet, starting from scratch", self.last_path)
        elif self.last_path.is_file():
            raise ValueError(
                f"{self.out} already holds a run ({self.last_path}); pass --resume to continue it, or choose "
                "another output folder (--out)"
            )
        return None

    def _build_model(self, state: dict[str, Any] | None) -> None:
        """The model (initialised, or the checkpoint's), on the device, with its precision, the
        weight average, torch.compile and the DDP wrapper."""
        tc, info, device = self.tc, self.info, self.device
        model = NACNet(**self.conf["model"])
        if state is None and tc["init_from"]:
            init_from(model, tc["init_from"])
            if info.is_main:
                LOGGER.info("initialised from %s (weights only; fresh optimizer and schedule)", tc["init_from"])
        if state is not None:
            model.load_state_dict(state["model"], strict=True)
        model.to(device)
        model.set_precision(tc["precision"])
        if tc["ema_decay"] > 0 and info.is_main:  # before set_compile: the average is evaluated eagerly
            self.ema = AveragedModel(model, multi_avg_fn=get_ema_multi_avg_fn(tc["ema_decay"]))
            if state is not None:  # same ema_decay as the checkpoint's run (checked above), so it holds one
                self.ema.load_state_dict(state["ema"])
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
        self.model = model
        self.net: torch.nn.Module = model
        if info.enabled:
            self.net = DistributedDataParallel(
                model, device_ids=[device.index] if device.type == "cuda" else None, find_unused_parameters=True
            )

    def _build_optimizer(self, state: dict[str, Any] | None) -> None:
        """Optimizer, schedule and loss functions (a bad loss config fails here, before any data
        is built); from a checkpoint also the step, skipped steps, best metric and RNG states."""
        tc = self.tc
        self.params, self.optimizer, self.scheduler = build_optimizer(self.model, tc)
        self._loss_at(0)
        for entry in tc["loss_schedule"]:
            self._loss_at(entry["step"])
        if state is not None:
            self.optimizer.load_state_dict(state["optimizer"])
            self.scheduler.load_state_dict(state["scheduler"])
            self.step, self.num_skipped = int(state["step"]), int(state["num_skipped"])
            self.skipped_steps = list(state.get("skipped_steps", []))
            self.best = dict(state["best"])
            ckpt.set_rng_state(state["rng"])
            if self.info.is_main:
                LOGGER.info("resumed from %s at step %d", self.last_path, self.step)
        self.start_step = self.step

    def _loss_at(self, s: int) -> NACNetLoss:
        """The loss function in force at step ``s`` (:func:`loss_conf_at`), one per distinct config."""
        lc = loss_conf_at(self.conf, s)
        key = json.dumps(lc, sort_keys=True)
        if key not in self.loss_fns:
            self.loss_fns[key] = NACNetLoss(**lc)
        return self.loss_fns[key]

    def _start_files(self, resumed: bool) -> None:
        """``config.yaml`` and ``metrics.jsonl`` (cut back to the checkpoint's step on a resume)."""
        if self.info.is_main:
            save_config(self.conf, self.out / "config.yaml")
            rows = run_log.read_jsonl(self.metrics_path, self.step) if resumed else []
            run_log.write_jsonl(self.metrics_path, rows)

    def _build_data(self) -> None:
        conf, tc, info = self.conf, self.tc, self.info
        self.dataset = build_train_dataset(conf)
        self.streams = deferred_streams(self.dataset)
        self.loader = build_train_loader(
            self.dataset,
            tc["batch_size"],
            tc["steps"],
            self.start_step,
            info.rank,
            info.world_size,
            tc["num_workers"],
            conf["seed"],
        )
        self.val_batches = build_val_batches(conf) if info.is_main and conf["data"]["val"]["sources"] else []
        if info.is_main and tc["tensorboard"]:
            # lazy: TensorBoard's writer is a heavy import, needed only with train.tensorboard
            from torch.utils.tensorboard import SummaryWriter

            self.writer = SummaryWriter(
                str(self.out / "tb"), purge_step=self.start_step if self.start_step > 0 else None
            )

    # ------------------------------------------------------------------------------ the loop

    def _loop(self) -> float:
        """Train until ``train.steps``; returns the wall time of the loop (s)."""
        tc, info, conf = self.tc, self.info, self.conf
        bar = tqdm(
            total=tc["steps"],
            initial=self.start_step,
            desc=conf["name"],
            unit="step",
            dynamic_ncols=True,
            disable=not (tc["progress"] and info.is_main),
            file=sys.stderr,
        )
        if info.is_main:
            run_log.log_start(
                conf,
                self.model.num_parameters(),
                self.model.compiled,
                self.start_step,
                info.world_size,
                self.device,
                self.out,
            )
        self.t_start = time.time()
        self.t_log, self.pairs_log = time.time(), 0
        self.sums = torch.zeros(4, dtype=torch.float64)
        self.nsum = 0
        self.net.train()
        validating = bool(conf["data"]["val"]["sources"])
        for batch in self.loader:
            losses, gnorm = self._train_one(batch)
            bar.update(1)
            step = self.step
            if step % tc["log_every"] == 0 or step == tc["steps"]:
                bar.set_postfix(self._log_train(losses, gnorm), refresh=False)
            due = (tc["val_every"] and step % tc["val_every"] == 0) or step == tc["steps"]
            if self.val_batches and due:
                self.last_val = self._validate()
            if info.enabled and validating and due:
                ddp.barrier(info)  # the other ranks wait for rank 0's validation
            if step % tc["checkpoint_every"] == 0 and step < tc["steps"]:
                self._save_last()
        bar.close()
        return time.time() - self.t_start

    def _train_one(self, batch: dict[str, Any]) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
        """One step on a loaded batch: the deferred pairs made, :func:`train_step`, the weight
        average or the skipped-step record, the schedule; the step counter advances."""
        tc, info, conf = self.tc, self.info, self.conf
        batch = to_device(batch, self.device)
        if DEFERRED in batch:  # pairs of generator: torch sources, made here on the device
            batch = complete_batch(
                batch,
                self.streams,
                self.step,
                info.rank,
                info.world_size,
                self.device,
                conf["data"]["train"]["max_matches"],
                conf["data"]["train"]["clean_inliers"],
            )
        losses, gnorm, finite = train_step(
            self.net, batch, self._loss_at(self.step), self.optimizer, self.params, tc["grad_clip"], info
        )
        total = losses["total"]
        if finite:
            if self.ema is not None:
                self.ema.update_parameters(self.model)
        else:
            self._record_skipped(total, gnorm)
        with warnings.catch_warnings():  # "scheduler.step() before optimizer.step()" after a skipped step
            warnings.filterwarnings("ignore", message=r"Detected call of `lr_scheduler.step\(\)`")
            self.scheduler.step()
        self.step += 1
        self.pairs_log += tc["batch_size"]
        if self.step == self.start_step + 1 and self.model.compiled and info.is_main:
            LOGGER.info(
                "first step %.1f s (includes the one-time torch.compile of the NAC blocks)", time.time() - self.t_start
            )
        vals = torch.stack([total.detach(), losses["cls"], losses["model"], losses["noise"]]).double().cpu()
        if bool(torch.isfinite(vals).all()):
            self.sums += vals
            self.nsum += 1
        return losses, gnorm

    def _record_skipped(self, total: torch.Tensor, gnorm: torch.Tensor) -> None:
        self.num_skipped += 1
        self.skipped_steps.append(self.step)
        if self.info.is_main:
            LOGGER.warning(
                "step %d: non-finite loss (%s) or gradient norm (%s) on some rank; optimizer step skipped (%d so far)",
                self.step,
                f"{total.item():.4g}",
                f"{gnorm.item():.4g}",
                self.num_skipped,
            )
            run_log.append_jsonl(
                self.metrics_path,
                {"step": self.step, "type": "skipped", "loss": float(total.item()), "grad_norm": float(gnorm.item())},
            )

    def _log_train(self, losses: dict[str, torch.Tensor], gnorm: torch.Tensor) -> dict[str, Any]:
        """The scalar log of the steps since the last one (mean losses over the ranks, lr,
        gradient norm, throughput) to TensorBoard and ``metrics.jsonl``; the progress-bar
        postfix. Resets the running sums."""
        step, info = self.step, self.info
        mean = ddp.mean_over_ranks(self.sums / max(self.nsum, 1), info).cpu()
        now = time.time()
        pairs_per_s = self.pairs_log / max(now - self.t_log, 1e-9)
        self.t_log, self.pairs_log = now, 0
        lr = self.optimizer.param_groups[0]["lr"]
        if self.writer is not None:
            w = self.writer
            for name, v in zip(("total", "cls", "model", "noise"), mean.tolist()):
                w.add_scalar(f"train/loss_{name}", v, step)
            for k, v in losses.items():
                if "/" in k:
                    w.add_scalar(f"train/loss_{k}", float(v), step)
            w.add_scalar("train/lr", lr, step)
            w.add_scalar("train/grad_norm", float(gnorm), step)
            w.add_scalar("train/pairs_per_s", pairs_per_s, step)
            w.add_scalar("train/skipped_steps", self.num_skipped, step)
        if info.is_main:
            run_log.append_jsonl(
                self.metrics_path,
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
        if self.last_val:
            post["val_mAP5"] = f"{self.last_val['mAP@5']:.3f}"
        if self.num_skipped:
            post["skipped"] = self.num_skipped
        self.sums.zero_()
        self.nsum = 0
        return post

    # ------------------------------------------------------------------------------ validation, checkpoints

    def _validate(self) -> dict[str, float]:
        """Validate (rank 0): ``best.pt`` when ``train.select_metric`` improves (ties keep the
        earlier), the weight average scored too, a ``val`` row in ``metrics.jsonl``, snapshots,
        TensorBoard, the log. Returns the model's metrics."""
        tc, step = self.tc, self.step
        t0 = time.time()
        metrics = validate(self.model, self.val_batches, self.device)
        dt = time.time() - t0
        key = tc["select_metric"]
        if key not in metrics:
            raise ValueError(
                f"train.select_metric={key!r} is not a validation metric "
                f"(available: {sorted(k for k in metrics if not k.endswith('num_pairs'))})"
            )
        if self.best["value"] is None or metrics[key] > self.best["value"]:
            self._save_best({"metric": key, "value": metrics[key], "step": step})
        ema = self.ema
        ema_metrics = (
            validate(ema.module, self.val_batches, self.device) if ema is not None and ema.n_averaged > 0 else {}
        )
        run_log.append_jsonl(
            self.metrics_path,
            {
                "step": step,
                "type": "val",
                "time_s": round(time.time() - t0, 2),
                **metrics,
                **{f"ema/{k}": v for k, v in ema_metrics.items()},
            },
        )
        if tc["snapshots"]:  # weights of every validated step, for learning curves on other data later
            try:
                save_snapshots(
                    self.out, step, self.conf, self.model, ema.module if ema_metrics else None, metrics, ema_metrics
                )
            except OSError as exc:
                LOGGER.error("step %d: writing the snapshot failed (%s); training goes on", step, exc)
        if self.writer is not None:
            for prefix, values in (("val", metrics), ("val_ema", ema_metrics)):
                for k, v in values.items():
                    if not k.endswith("num_pairs"):
                        self.writer.add_scalar(f"{prefix}/{k}", v, step)
        run_log.log_validation(step, metrics, ema_metrics, self.best, key, tc["ema_decay"], dt)
        return metrics

    def _checkpoint(self, **extra: Any) -> dict[str, Any]:
        return {
            "format": ckpt.FORMAT,
            "format_version": ckpt.FORMAT_VERSION,
            "model": cpu_state(self.model),
            "model_conf": dict(self.model.conf),
            "step": self.step,
            **extra,
        }

    def _save_best(self, new_best: dict[str, Any]) -> None:
        try:
            ckpt.atomic_save(self._checkpoint(best=new_best, config=self.conf), self.out / ckpt.BEST)
            self.best = new_best
        except OSError as exc:  # e.g. disk full: the previous best.pt is intact
            LOGGER.error(
                "step %d: writing %s failed (%s); the previous best checkpoint is intact",
                self.step,
                self.out / ckpt.BEST,
                exc,
            )

    def _save_last(self, final: bool = False) -> bool:
        """Write last.pt (rank 0); a failed periodic write (e.g. disk full) is logged and training
        goes on (the previous last.pt is intact); a failed final write raises."""
        ok = True
        if self.info.is_main:
            obj = self._checkpoint(
                optimizer=self.optimizer.state_dict(),
                scheduler=self.scheduler.state_dict(),
                rng=ckpt.get_rng_state(),
                best=dict(self.best),
                num_skipped=self.num_skipped,
                skipped_steps=self.skipped_steps[:1000],
                config=self.conf,
                world_size=self.info.world_size,
            )
            if self.ema is not None:
                obj["ema"] = cpu_state(self.ema)
            try:
                ckpt.atomic_save(obj, self.last_path)
            except OSError as exc:
                if final:
                    raise
                ok = False
                LOGGER.error(
                    "step %d: writing %s failed (%s); the previous checkpoint is intact, training goes on",
                    self.step,
                    self.last_path,
                    exc,
                )
        ddp.barrier(self.info)
        return ok

    # ------------------------------------------------------------------------------ the end

    def _summary(self, wall: float) -> dict[str, Any]:
        tc, step, start = self.tc, self.step, self.start_step
        best_path = self.out / ckpt.BEST
        return {
            "name": self.conf["name"],
            "steps": step,
            "start_step": start,
            "steps_this_run": step - start,
            "wall_time_s": round(wall, 2),
            "pairs_per_s": round((step - start) * tc["batch_size"] / max(wall, 1e-9), 3),
            "batch_size": tc["batch_size"],
            "world_size": self.info.world_size,
            "device": str(self.device),
            "precision": tc["precision"],
            "compiled": self.model.compiled,
            "num_skipped": self.num_skipped,
            "skipped_steps": self.skipped_steps[:1000],
            "best": self.best,
            "final_val": self.last_val,
            "peak_rss_mb": round(run_log.peak_rss_mb(), 1),
            "num_parameters": self.model.num_parameters(),
            "torch": torch.__version__,
            "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, {platform.system()}",
            "out_dir": str(self.out),
            "last": str(self.last_path),
            "best_checkpoint": str(best_path) if best_path.is_file() else None,
        }

    def _write_outputs(self, summary: dict[str, Any], wall: float) -> None:
        """Rank 0: ``weights.pt`` (and ``ema.pt``), ``summary.json`` (their paths added to
        ``summary``), the TensorBoard writer closed, the last log line."""
        tc = self.tc
        meta = {
            "name": self.conf["name"],
            "steps": self.step,
            "batch_size": tc["batch_size"],
            "final_val": self.last_val,
            "best": self.best,
            "num_skipped": self.num_skipped,
            "config": self.conf,
        }
        summary["weights"] = str(save_weights(export_model(self.model), self.out / "weights.pt", meta=meta))
        if self.ema is not None and self.ema.n_averaged > 0:
            summary["ema_weights"] = str(
                save_weights(
                    export_model(self.ema.module), self.out / "ema.pt", meta={**meta, "ema_decay": tc["ema_decay"]}
                )
            )
        if self.writer is not None:
            self.writer.close()
        atomic_write_text(self.out / "summary.json", json.dumps(summary, indent=2) + "\n")
        run_log.log_done(summary, wall)
