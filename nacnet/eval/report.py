"""Benchmark report: per-method summaries, Markdown tables, cumulative error curves, atomic writes.

Used by the benchmark (:mod:`nacnet.eval.benchmark`, :mod:`nacnet.eval.bench_report`); kept separate so that the metrics of a report can be
checked on hand-made per-pair records without running any estimator.

A *pair record* is a plain dict (JSON-serializable) with at least

- ``err_R``, ``err_t``: rotation / translation error in degrees (180 / 90 on failure);
- ``success``: bool;
- ``time_s``: wall time of the estimation alone (float, seconds);
- ``peak_mib``: extra peak memory of the estimation (MiB, float) or None when not measured;
- ``precision``, ``recall``, ``f1``: the pair's inlier-mask scores (see
  :func:`nacnet.eval.metrics.classification_scores`) or None when the pair has no labels.

:func:`summarize` turns a list of records into the numbers of one table row.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from nacnet.eval.metrics import pose_auc, pose_error, pose_map
from nacnet.io import atomic_path, atomic_write_text  # noqa: F401  (atomic_write_text is part of this API)

MAP_THRESHOLDS = (5, 10, 20)
AUC_THRESHOLDS = (5, 10, 20)
CURVE_MAX_DEG = 20.0  # x-range of the cumulative error plot

# Columns of the main table: (header, summary key, format). Percentages are shown x100.
_COLUMNS: tuple[tuple[str, str, str], ...] = (
    ("mAP@5", "mAP@5", "pct"),
    ("mAP@10", "mAP@10", "pct"),
    ("mAP@20", "mAP@20", "pct"),
    ("AUC@5", "AUC@5", "pct"),
    ("AUC@10", "AUC@10", "pct"),
    ("AUC@20", "AUC@20", "pct"),
    ("med. err R / t (deg)", "_med_err", "raw"),
    ("fail", "failures", "int"),
    ("P / R / F1", "_prf", "raw"),
    ("ms/pair med / p90", "_time", "raw"),
    ("peak MiB", "peak_mib", "mib"),
)


def summarize(records: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Summary numbers of one method on one set from its per-pair records (see module docstring).

    Returns a dict with ``num_pairs``; ``mAP@5/10/20`` (OANet: fraction of *all* pairs with
    ``max(err_R, err_t) < 5k`` deg, averaged over k up to T/5) and ``AUC@5/10/20`` (SuperGlue),
    both in [0, 1]; ``median_err_R``, ``median_err_t`` (deg, over all pairs, failures counted as
    180 / 90); ``failures`` (count of ``success`` False); ``precision``, ``recall``, ``f1`` (means
    over the pairs with labels, None if none has); ``time_median_ms``, ``time_p90_ms`` (estimation
    alone); ``peak_mib`` (max over pairs of the measured extra peak memory, None if unmeasured);
    ``mean_num_input`` (mean number of matches given to the method, None if not recorded).
    """
    n = len(records)
    out: dict[str, Any] = {"num_pairs": n}
    err_R = np.array([float(r["err_R"]) for r in records], dtype=np.float64)
    err_t = np.array([float(r["err_t"]) for r in records], dtype=np.float64)
    err = pose_error(err_R, err_t) if n else np.zeros(0)
    out.update(pose_map(err, MAP_THRESHOLDS))
    out.update(pose_auc(err, AUC_THRESHOLDS))
    out["median_err_R"] = float(np.median(err_R)) if n else None
    out["median_err_t"] = float(np.median(err_t)) if n else None
    out["failures"] = int(sum(not bool(r["success"]) for r in records))
    for key in ("precision", "recall", "f1"):
        vals = [float(r[key]) for r in records if r.get(key) is not None]
        out[key] = float(np.mean(vals)) if vals else None
    times = np.array([float(r["time_s"]) for r in records], dtype=np.float64)
    out["time_median_ms"] = float(np.median(times) * 1e3) if n else None
    out["time_p90_ms"] = float(np.percentile(times, 90) * 1e3) if n else None
    peaks = [float(r["peak_mib"]) for r in records if r.get("peak_mib") is not None]
    out["peak_mib"] = float(max(peaks)) if peaks else None
    inputs = [float(r["num_input"]) for r in records if r.get("num_input") is not None]
    out["mean_num_input"] = float(np.mean(inputs)) if inputs else None
    return out


def cumulative_curve(
    errors: Sequence[float], max_deg: float = CURVE_MAX_DEG, num: int = 301
) -> tuple[np.ndarray, np.ndarray]:
    """``(thresholds (num,), recall (num,))``: fraction of pairs with error <= threshold, for
    thresholds in ``[0, max_deg]``."""
    e = np.sort(np.nan_to_num(np.asarray(errors, dtype=np.float64), nan=np.inf))
    xs = np.linspace(0.0, max_deg, num)
    if len(e) == 0:
        return xs, np.zeros_like(xs)
    return xs, np.searchsorted(e, xs, side="right") / len(e)


# ----------------------------------------------------------------------------------------------
# Markdown


def _fmt(value: Any, kind: str) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "n/a"
    if kind == "pct":
        return f"{100.0 * value:.1f}"
    if kind == "int":
        return str(int(value))
    if kind == "mib":
        return f"{value:.1f}"
    return str(value)


def _cell(summary: Mapping[str, Any], key: str, kind: str) -> str:
    if key == "_med_err":
        if summary.get("median_err_R") is None:
            return "n/a"
        return f"{summary['median_err_R']:.2f} / {summary['median_err_t']:.2f}"
    if key == "_prf":
        if summary.get("precision") is None:
            return "n/a"
        return " / ".join(f"{100.0 * summary[k]:.1f}" for k in ("precision", "recall", "f1"))
    if key == "_time":
        if summary.get("time_median_ms") is None:
            return "n/a"
        return f"{summary['time_median_ms']:.1f} / {summary['time_p90_ms']:.1f}"
    return _fmt(summary.get(key), kind)


def markdown_table(rows: Sequence[Mapping[str, Any]]) -> str:
    """A Markdown table with one line per row; each row holds ``label``, ``input``,
    ``threshold`` (str) and ``summary`` (from :func:`summarize`)."""
    header = ["method", "input", "threshold"] + [c[0] for c in _COLUMNS]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for row in rows:
        s = row["summary"]
        cells = [str(row["label"]), str(row["input"]), str(row["threshold"])]
        cells += [_cell(s, key, kind) for _, key, kind in _COLUMNS]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


# ----------------------------------------------------------------------------------------------
# Atomic output


def _json_default(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON-serializable: {type(o).__name__}")


def atomic_write_json(path: str | os.PathLike, obj: Any) -> Path:
    """Write ``obj`` as indented JSON, atomically (NaN/inf are written as null)."""
    return atomic_write_text(path, json.dumps(finite(obj), indent=1, default=_json_default) + "\n")


def finite(o: Any) -> Any:
    """Replace non-finite floats by None (JSON has no NaN)."""
    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, dict):
        return {k: finite(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [finite(v) for v in o]
    return o


def plot_curves(
    curves: Mapping[str, Mapping[str, Sequence[float]]], path: str | os.PathLike, max_deg: float = CURVE_MAX_DEG
) -> Path:
    """Save a PNG of cumulative pose-error curves, one panel per set.

    Args:
        curves: ``{set name: {method label: per-pair errors max(err_R, err_t) in deg}}``.
        path: output PNG (written atomically).
        max_deg: x-axis range.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    sets = list(curves)
    if not sets:
        raise ValueError("plot_curves: no sets to plot")
    ncols = min(3, len(sets))
    nrows = int(math.ceil(len(sets) / ncols))
    fig, axes = plt.subplots(nrows, ncols, figsize=(5.0 * ncols, 4.0 * nrows), squeeze=False)
    for ax in axes.flat[len(sets) :]:
        ax.set_visible(False)
    for ax, name in zip(axes.flat, sets):
        for i, (label, errors) in enumerate(curves[name].items()):
            xs, ys = cumulative_curve(errors, max_deg)
            # alternating line styles keep identical curves (e.g. USAC_ACCURATE / USAC_DEFAULT) visible
            ax.plot(xs, 100.0 * ys, label=label, linewidth=1.5, linestyle=("-", "--", "-.", ":")[i % 4])
        ax.set_title(f"{name} ({len(next(iter(curves[name].values()), []))} pairs)")
        ax.set_xlabel("pose error max(err_R, err_t) [deg]")
        ax.set_ylabel("pairs with error <= x [%]")
        ax.set_xlim(0.0, max_deg)
        ax.set_ylim(0.0, 100.0)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    p = Path(path)
    try:
        with atomic_path(p) as tmp:
            fig.savefig(tmp, dpi=110, format="png")
    finally:
        plt.close(fig)
    return p
