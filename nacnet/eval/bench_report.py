"""The benchmark's report: run metadata (date, machine, versions, command, settings), the
threshold-sweep summary, the Markdown text and the atomic writing of the results files.

The Markdown (:func:`render_markdown`) has a header (date, machine, versions, command, protocol),
one table per set (default-threshold rows, :func:`nacnet.eval.report.markdown_table`), under it
the RANSAC-free rows on their *trusted* subset (quality >= :data:`nacnet.quality.QUALITY_MIN`)
beside the full set, notes, and with a sweep the sweep tables. The metrics are those of
:func:`nacnet.eval.report.summarize` (mAP@T as OANet, AUC@T as SuperGlue; paper Sec. 4.1).
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import os
import platform
import shlex
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from nacnet import __version__
from nacnet.eval import report as rep
from nacnet.eval.bench_config import CLASSICAL_METHODS, NETWORK_METHODS, RANSAC_FREE_METHODS, BenchmarkConfig, Variant
from nacnet.eval.memory import PeakMemory
from nacnet.quality import QUALITY_MIN

__all__ = [
    "machine_info",
    "versions",
    "build_meta",
    "sweep_summary",
    "identical_notes",
    "render_markdown",
    "write_results",
]


def machine_info() -> dict[str, Any]:
    """CPU model, cores, system, GPU name and the load average (1 / 5 / 15 min) now."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    try:
        load = os.getloadavg()
    except OSError:
        load = None
    gpu = torch.cuda.get_device_name() if torch.cuda.is_available() else None
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "system": f"{platform.system()} {platform.machine()}",
        "gpu": gpu,
        "load_avg": list(load) if load else None,
    }


def versions() -> dict[str, str]:
    """Versions of nacnet, Python, numpy, OpenCV, torch and PoseLib (``"not installed"``)."""
    v = {
        "nacnet": __version__,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "opencv": cv2.__version__,
        "torch": torch.__version__,
    }
    try:
        import poselib  # lazy: poselib is optional

        v["poselib"] = getattr(poselib, "__version__", "?")
    except ImportError:
        v["poselib"] = "not installed"
    return v


def identical_notes(variants: Sequence[Variant], records: Mapping[str, Sequence[Mapping[str, Any]]]) -> list[str]:
    """Notes on variants whose poses are bit-identical on every pair (e.g. USAC_ACCURATE vs
    USAC_DEFAULT)."""
    notes = []
    for i, a in enumerate(variants):
        for b in variants[i + 1 :]:
            ra, rb = records[a.label], records[b.label]
            if not ra or len(ra) != len(rb) or a.method == b.method:
                continue
            same = all(x["success"] == y["success"] and x["R"] == y["R"] and x["t"] == y["t"] for x, y in zip(ra, rb))
            if same and any(x["success"] for x in ra):
                notes.append(f"`{b.label}` gave bit-identical poses (R, t) to `{a.label}` on all {len(ra)} pairs.")
    return notes


def _config_dict(config: BenchmarkConfig) -> dict[str, Any]:
    """The settings as JSON-ready values (tuples as lists)."""
    d = dataclasses.asdict(config)
    d["methods"] = list(config.methods)
    d["thresholds_px"] = dict(config.thresholds_px)
    d["sweep_thresholds_px"] = list(config.sweep_thresholds_px)
    return d


def sweep_summary(result: Mapping[str, Any]) -> dict[str, Any]:
    """Best threshold per (method, set) by mAP@5 (ties: AUC@5, then the smaller threshold), and the
    mean mAP@5 over sets per (method, threshold)."""
    best: dict[str, dict[str, Any]] = {}
    mean: dict[str, dict[str, float]] = {}
    per: dict[str, dict[float, list[float]]] = {}
    pooled: dict[str, dict[float, list[dict[str, Any]]]] = {}
    for s in result["sets"]:
        rows = [r for r in s["variants"] if r["method"] in CLASSICAL_METHODS]
        for m in dict.fromkeys(r["method"] for r in rows):
            cand = [r for r in rows if r["method"] == m]
            top = max(cand, key=lambda r: (r["summary"]["mAP@5"], r["summary"]["AUC@5"], -r["threshold_px"]))
            best.setdefault(m, {})[s["name"]] = {"threshold_px": top["threshold_px"], "mAP@5": top["summary"]["mAP@5"]}
            for r in cand:
                per.setdefault(m, {}).setdefault(r["threshold_px"], []).append(r["summary"]["mAP@5"])
                pooled.setdefault(m, {}).setdefault(r["threshold_px"], []).extend(r["pairs"])
    for m, d in per.items():
        mean[m] = {f"{th:g}": float(np.mean(v)) for th, v in sorted(d.items())}
    pool = {m: {f"{th:g}": rep.summarize(recs)["mAP@5"] for th, recs in sorted(d.items())} for m, d in pooled.items()}
    return {"best_per_set": best, "mean_mAP@5_over_sets": mean, "pooled_mAP@5": pool}


# ----------------------------------------------------------------------------------------------
# Report text


def build_meta(
    config: BenchmarkConfig,
    *,
    command: str | None,
    started: float,
    counts: Mapping[str, int],
    model_info: Mapping[str, Any] | None,
    mem: Mapping[str, PeakMemory],
    variants: Sequence[Variant],
) -> dict[str, Any]:
    """The ``meta`` of a result: date, command (default ``sys.argv``), machine, versions, wall time
    since ``started`` (``time.time()``), pair estimates computed / resumed, settings, model,
    threads, and the memory probe of each kind of row that ran."""
    return {
        "date": _dt.datetime.now().astimezone().strftime("%Y-%m-%d %H:%M:%S %Z"),
        "command": command if command is not None else " ".join(shlex.quote(a) for a in sys.argv),
        "machine": machine_info(),
        "versions": versions(),
        "wall_time_s": time.time() - started,
        "pair_estimates": dict(counts),
        "config": _config_dict(config),
        "model": model_info,
        "threads": {"opencv": 1, "torch": torch.get_num_threads()},
        "memory": {
            k: p.kind
            for k, p in mem.items()
            if any((v.method in NETWORK_METHODS) == (k == "network") for v in variants)
        },
    }


def write_results(out: Path, result: Mapping[str, Any]) -> None:
    """``results.md``, ``results.json`` and ``curves.png`` (the default rows' cumulative error
    curves per set) in ``out``, each written atomically."""
    out.mkdir(parents=True, exist_ok=True)
    rep.atomic_write_text(out / "results.md", result["markdown"])
    rep.atomic_write_json(out / "results.json", result)
    curves = {}
    for s in result["sets"]:
        curves[s["name"]] = {
            r["label"]: [max(p["err_R"], p["err_t"]) for p in r["pairs"]] for r in s["variants"] if r["default"]
        }
    rep.plot_curves(curves, out / "curves.png")


def _pct(v: float | None) -> str:
    return "n/a" if v is None else f"{100 * v:.1f}"


def render_markdown(result: Mapping[str, Any]) -> str:
    """The Markdown report of a :func:`~nacnet.eval.benchmark.run_benchmark` result: header (date, machine, versions,
    command, protocol), one table per set (default-threshold rows), notes, and with a sweep the
    sweep tables."""
    meta = result["meta"]
    cfg = meta["config"]
    mach = meta["machine"]
    ver = meta["versions"]
    load = mach.get("load_avg")
    lines = [
        "# nacnet benchmark",
        "",
        f"- Date: {meta['date']}; wall time {meta['wall_time_s']:.0f} s"
        + (
            f" ({meta['pair_estimates']['resumed']} of {sum(meta['pair_estimates'].values())} pair estimates reused "
            "from the resume store)"
            if meta.get("pair_estimates", {}).get("resumed")
            else ""
        ),
        f"- Machine: {mach['cpu']}, {mach['cores']} cores, {mach['system']}"
        + (f", GPU {mach['gpu']}" if mach.get("gpu") else "")
        + (f"; load average at the end {load[0]:.2f} / {load[1]:.2f} / {load[2]:.2f} (1 / 5 / 15 min)" if load else ""),
        "- Versions: " + ", ".join(f"{k} {v}" for k, v in ver.items()),
        f"- Command: `{meta['command']}`",
        f"- Inputs: classical methods get {'ratio-test filtered matches (ratio < %g)' % cfg['ratio'] if cfg['classical_input'] == 'ratio' else 'all matches (unfiltered)'}; "
        f"nacnet gets {'ratio-test filtered matches (ratio < %g)' % cfg['ratio'] if cfg['nacnet_input'] == 'ratio' else 'all matches (unfiltered)'}. "
        "Image folders: SIFT-2000 nearest-neighbour matches (nacnet.data.matching, cached).",
        f"- Protocol: OpenCV findEssentialMat on normalized coordinates (threshold px / mean focal), "
        f"prob {cfg['opencv_prob']:g}, maxIters {cfg['opencv_max_iters']}, 1 thread, then recoverPose; "
        f"PoseLib estimate_relative_pose in pixels (max_iterations {cfg['poselib_max_iters'] or 'default'}); "
        f"seed {cfg['seed']}. MAGSAC++'s threshold is its maximum noise scale.",
        "- Metrics: mAP@T as OANet (mean of the fractions of all pairs with max(err_R, err_t) < 5, 10, .. T deg), "
        "AUC@T as SuperGlue, in %; median errors over all pairs (failures as 180 / 90 deg); "
        "P / R / F1 (%) of the method's inlier mask against the OTM labels (paper Sec. 4.1) over all matches of the pair, "
        "averaged over pairs; time: estimation alone (not SIFT), batch 1; peak MiB: "
        + "; ".join(f"{k}: {v}" for k, v in meta["memory"].items())
        + ".",
    ]
    if meta.get("model"):
        m = meta["model"]
        lines.append(
            f"- nacnet precision: {m.get('precision', 'fp32')} (the network's forward pass; pose and "
            "checks in float64)."
        )
        side = (m.get("model_conf") or {}).get("side_info") or []
        lines.append(
            f"- nacnet weights: `{m.get('weights')}` ({m.get('num_parameters')} parameters"
            + (f"; side information {', '.join(side)} as extra input channels" if side else "")
            + f"), device {cfg['device']}, torch threads {meta['threads']['torch']}."
        )
        if isinstance(m.get("training_data"), dict):
            lines.append(
                "- nacnet training data (from the weights file; sets seen in training are no test sets): "
                + "; ".join(f"{k}: {v}" for k, v in m["training_data"].items())
                + "."
            )
    if cfg.get("max_pairs"):
        lines.append(f"- Only the first {cfg['max_pairs']} pairs of each set.")
    lines.append("")
    for s in result["sets"]:
        lines.append(f"## {s['name']}")
        lines.append("")
        desc = [
            f"{s['num_pairs']} pairs"
            + (f" of {s['num_pairs_total']}" if s["num_pairs"] != s["num_pairs_total"] else "")
        ]
        if s.get("mean_matches") is not None:
            desc.append(
                f"{s['mean_matches']:.0f} matches per pair"
                + (
                    f" ({s['mean_matches_ratio']:.0f} with ratio < {cfg['ratio']:g})"
                    if s.get("mean_matches_ratio") is not None
                    else ""
                )
            )
        if s.get("mean_gt_inlier_ratio_all") is not None:
            desc.append(
                f"mean GT-inlier ratio {s['mean_gt_inlier_ratio_all']:.3f} (all)"
                + (
                    f" / {s['mean_gt_inlier_ratio_ratio']:.3f} (ratio-filtered)"
                    if s.get("mean_gt_inlier_ratio_ratio") is not None
                    else ""
                )
            )
        lines.append(f"`{s['path']}` ({s['kind']}): " + "; ".join(desc) + ".")
        lines.append("")
        lines.append(rep.markdown_table([{**r, "label": r["method"]} for r in s["variants"] if r["default"]]))
        lines.append("")
        lines += _trusted_lines(s)
        for note in s.get("notes", []):
            lines.append(f"- {note}")
        if s.get("notes"):
            lines.append("")
    if "sweep" in result:
        lines += _render_sweep(result)
    return "\n".join(lines).rstrip() + "\n"


def _trusted_lines(s: Mapping[str, Any]) -> list[str]:
    """Under a set's table: each RANSAC-free row on its trusted subset (quality >= QUALITY_MIN),
    beside the full set (never instead of it)."""
    out = []
    for r in s["variants"]:
        recs = [p for p in r["pairs"] if p.get("quality") is not None]
        if r["method"] not in RANSAC_FREE_METHODS or not recs:
            continue
        trusted = [p for p in recs if p["success"] and p["quality"] >= QUALITY_MIN]
        err = [max(p["err_R"], p["err_t"]) for p in trusted]
        if trusted:
            sm = rep.summarize(trusted)
            out.append(
                f"- {r['method']}, trusted subset (quality >= {QUALITY_MIN:g}): {len(trusted)} of {len(recs)} "
                f"pairs; on them mAP@5 {_pct(sm['mAP@5'])}, AUC@5 {_pct(sm['AUC@5'])}; "
                f"{100 * np.mean(np.array(err) > 20):.1f} % of them > 20 deg off, "
                f"{100 * np.mean(np.array(err) < 5):.1f} % < 5 deg (full set: table above)."
            )
        else:
            out.append(f"- {r['method']}, trusted subset (quality >= {QUALITY_MIN:g}): 0 of {len(recs)} pairs.")
    return out + ([""] if out else [])


def _render_sweep(result: Mapping[str, Any]) -> list[str]:
    sw = result["sweep"]
    sets = [s["name"] for s in result["sets"]]
    lines = ["## Threshold sweep", ""]
    lines.append("Best threshold per set by mAP@5 (ties: AUC@5, then the smaller threshold): `px (mAP@5 %)`.")
    lines.append("")
    lines.append("| method | " + " | ".join(sets) + " |")
    lines.append("|" + "---|" * (len(sets) + 1))
    for m, d in sw["best_per_set"].items():
        cells = [f"{d[s]['threshold_px']:g} ({_pct(d[s]['mAP@5'])})" if s in d else "n/a" for s in sets]
        lines.append(f"| {m} | " + " | ".join(cells) + " |")
    lines.append("")
    ths = sorted({th for d in sw["mean_mAP@5_over_sets"].values() for th in d}, key=float)
    n_pairs = sum(s["num_pairs"] for s in result["sets"])
    for key, title in (
        ("mean_mAP@5_over_sets", f"Mean mAP@5 (%) over the {len(sets)} set(s)"),
        ("pooled_mAP@5", f"mAP@5 (%) pooled over all {n_pairs} pairs (each pair counts once)"),
    ):
        lines.append(f"{title}, per threshold (px):")
        lines.append("")
        lines.append("| method | " + " | ".join(f"{t} px" for t in ths) + " |")
        lines.append("|" + "---|" * (len(ths) + 1))
        for m, d in sw[key].items():
            lines.append(f"| {m} | " + " | ".join(_pct(d.get(t)) for t in ths) + " |")
        lines.append("")
    for s in result["sets"]:
        rows = [r for r in s["variants"] if r["method"] in CLASSICAL_METHODS]
        lines.append(f"### {s['name']}: all thresholds")
        lines.append("")
        lines.append(rep.markdown_table(rows))
        lines.append("")
    return lines
