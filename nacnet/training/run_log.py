"""The logs of a run folder: ``train.log`` (and the console), ``metrics.jsonl``, the peak memory.

- :func:`setup_logging`: rank 0's handlers of the ``nacnet.training`` logger: ``train.log`` in
  the run folder and stderr through ``tqdm.write`` (so the progress bar stays intact);
- ``metrics.jsonl``: one JSON object a line, each with a ``step`` and a ``type`` (``train``:
  mean losses since the last log, lr, gradient norm, throughput; ``val``: validation metrics,
  :mod:`nacnet.training.validation`; ``skipped``: a step skipped for a non-finite loss or
  gradient). Rows are appended (:func:`append_jsonl`); a line cut by a kill is skipped when the
  file is read back (:func:`read_jsonl`), and a resumed run rewrites the file, cut back to its
  checkpoint's step, atomically (:func:`write_jsonl`);
- the log lines of the start of a run, of a validation and of its end.
"""

from __future__ import annotations

import json
import logging
import os
import resource
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from tqdm.auto import tqdm

from nacnet.io import atomic_write_text

LOGGER = logging.getLogger("nacnet.training")


class _TqdmHandler(logging.Handler):
    def emit(self, record: logging.LogRecord) -> None:
        try:
            tqdm.write(self.format(record), file=sys.stderr)
        except Exception:  # pragma: no cover - logging must never break training
            self.handleError(record)


def setup_logging(out_dir: Path, is_main: bool) -> list[logging.Handler]:
    """Attach the run's handlers to :data:`LOGGER` (rank 0 only; other ranks log nothing).
    Returns them, for the caller to remove and close at the end of the run."""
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


def peak_rss_mb() -> float:
    """Peak resident memory of this process, MB (Linux ``ru_maxrss`` is in KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def read_jsonl(path: Path, max_step: int) -> list[dict[str, Any]]:
    """The rows of ``path`` with ``step <= max_step`` ([] if there is no file); lines that are
    not JSON (a line cut by a kill) are skipped."""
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


def write_jsonl(path: Path, rows: list[dict[str, Any]]) -> None:
    """Replace ``path`` by ``rows``, one JSON object a line, atomically."""
    atomic_write_text(path, "".join(json.dumps(r) + "\n" for r in rows))


def append_jsonl(path: Path, row: dict[str, Any]) -> None:
    """Append one row (an append, not an atomic replace: a kill can cut only the last line,
    which :func:`read_jsonl` skips)."""
    with open(path, "a", encoding="utf-8") as f:
        f.write(json.dumps(row) + "\n")


def log_start(
    conf: Mapping[str, Any], num_parameters: int, compiled: bool, start_step: int, world_size: int, device, out
) -> None:
    """The log lines of a run's start: its size and place, precision and threads, and a warning
    for several spin-waiting OpenMP threads on a CPU (see docs/training.md)."""
    tc = conf["train"]
    LOGGER.info(
        "training %s: %d parameters, steps %d..%d, global batch %d, %d process(es) on %s, out %s",
        conf["name"],
        num_parameters,
        start_step,
        tc["steps"],
        tc["batch_size"],
        world_size,
        device,
        out,
    )
    policy = os.environ.get("OMP_WAIT_POLICY")
    LOGGER.info(
        "precision %s%s, torch threads per process %d, OMP_WAIT_POLICY=%s, load average %s",
        tc["precision"],
        ", compiled NAC blocks" if compiled else "",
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


def log_validation(
    step: int,
    metrics: Mapping[str, float],
    ema_metrics: Mapping[str, float],
    best: Mapping[str, Any],
    key: str,
    ema_decay: float,
    seconds: float,
) -> None:
    """The log lines of one validation: the selection metric ``key`` with the best so far, the
    main metrics, and those of the weight average if it was scored."""
    LOGGER.info(
        "step %d: validation %s=%.4f (best %.4f at step %s), mAP@5/10/20 %.3f/%.3f/%.3f, "
        "precision %.3f, recall %.3f, F1 %.3f, outlier confidence %.3f (%d pairs, %.1fs)",
        step,
        key,
        metrics[key],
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
        seconds,
    )
    if ema_metrics:
        LOGGER.info(
            "step %d: weight average (ema_decay %g) mAP@5/10/20 %.3f/%.3f/%.3f, outlier confidence %.3f",
            step,
            ema_decay,
            ema_metrics["mAP@5"],
            ema_metrics["mAP@10"],
            ema_metrics["mAP@20"],
            ema_metrics["outlier_confidence"],
        )


def log_done(summary: Mapping[str, Any], wall: float) -> None:
    """The last log line of a run (from its summary)."""
    best = summary["best"]
    LOGGER.info(
        "done: %d steps (%d this run) in %.1fs, %.2f pairs/s, %d skipped step(s), best %s=%s at "
        "step %s, peak RSS %.0f MB",
        summary["steps"],
        summary["steps_this_run"],
        wall,
        summary["pairs_per_s"],
        summary["num_skipped"],
        best["metric"],
        best["value"],
        best["step"],
        summary["peak_rss_mb"],
    )
