"""Campaign 2 (issue 22): the scene-scaling curve - validation accuracy against the number of
real training scenes, at one equal training budget, from one synthetic-only start.

    # 1. the common start (stage 1, coordinate-synthetic pairs only, random initialization)
    nacnet train --nproc 2 --config docs/models/campaign2/stage1-synthetic.yaml
    # 2. one config per point of the curve (committed: docs/models/campaign2/scaling/)
    python benchmarks/scene_scaling.py configs
    # 3. the runs (e.g. two at a time, one process and one thread each, on a 2-core CPU)
    NACNET_REGISTRY_SETS=~/.cache/nacnet/registry_sets nacnet train \
        --config docs/models/campaign2/scaling/scenes-03-seed0.yaml
    # 4. each run's final weights on the registry's validation pairs (nacnet, +refine, +poselib)
    python benchmarks/validation_registry.py --sets ~/.cache/nacnet/registry_sets \
        --out OUT/scenes-03-seed0 --weights RUN/weights.pt --stage nacnet   (and --stage modes)
    # 5. table, figure and trend
    python benchmarks/scene_scaling.py report --runs ~/.cache/nacnet/runs/campaign2-scaling \
        --evals OUT --classical OUT/classical --out docs/models/campaign2

The subsets are nested (each contains the one before) and each mixes kinds (building, object,
driving, indoor, internet landmark): :data:`SUBSETS`. Every scene of a run has the same share of
the real part of the mix (0.8 / number of scenes; coordinate synthetic 0.2), so the number of
scenes, not the number of pairs of a few large scenes, is what changes along the curve.

Pre-registered reading (written before the runs): each point is the run's **final** step (no
selection on validation), scored on the registry's 433 fixed validation pairs (127 true-GT + 306
photo-set pairs); the trend is a least-squares line of mAP@5 against log10(number of scenes) over
every run (both seeds where two exist), extrapolated to the mAP@5 of OpenCV RANSAC on ratio-test
matches measured in the same evaluation.

Budget: 1,000 optimizer steps of 16 pairs (16,000 training pairs) per run, the same for every
point - what fits two rounds of two parallel single-thread runs into one 3-hour session on the
2-core CPU (about 7 pairs/s per run). It is a low budget (the shipped model saw ~260,000 pairs), so
the curve measures what more scenes buy early in training; a larger budget is a rerun of the same
configs with ``--steps``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from nacnet.io import atomic_write_text

# Nested subsets of the registry's 21 training scenes (datasets/registry.json, role "training"),
# in the order they are added: each step adds scenes of several kinds.
ORDER: tuple[tuple[str, str, str], ...] = (
    # (scene, type, kind)
    ("strecha_herzjesusp25", "gt", "building"),
    ("bundler_et", "photos", "object"),
    ("kitti_seq1", "photos", "driving"),
    # -> 3
    ("ericxu_bonsai", "photos", "indoor"),
    ("vork_statue_of_liberty", "photos", "internet landmark"),
    ("instantngp_fox", "gt", "object"),
    # -> 6
    ("opensfm_lund", "photos", "building"),
    ("lund_door", "gt", "building"),
    ("ethiopianhead", "gt", "object"),
    ("photogrammetry_saharov", "photos", "object"),
    ("alicevision_monstree", "photos", "object"),
    ("dim_cyprus", "photos", "building"),
    # -> 12
    ("astrovision_vesta", "gt", "object"),
    ("nle_tower", "photos", "building"),
    ("vggsfm_statue", "photos", "object"),
    ("vork_duck_queen", "photos", "object"),
    ("scodive_tea_box", "photos", "object"),
    ("nerfdb_beer", "photos", "object"),
    ("vork_blowtorch", "photos", "object"),
    ("zhouyou_milk", "photos", "object"),
    ("alexander_bust", "photos", "object"),
    # -> 21
)
SUBSETS: tuple[int, ...] = (3, 6, 12, 21)
SEEDS: dict[int, tuple[int, ...]] = {3: (0, 1), 6: (0,), 12: (0,), 21: (0, 1)}
STEPS = 1000  # optimizer steps of every run (x 16 pairs = 16,000 training pairs; see the module docstring)
SYNTHETIC_SHARE = 0.2
START = "${NACNET_RUNS:-~/.cache/nacnet/runs}/campaign2-stage1-synthetic/weights.pt"
REGISTRY_ROOT = "${NACNET_REGISTRY_SETS:-~/.cache/nacnet/registry_sets}"
VAL_GT = ["strecha_castlep30", "sceaux_castle", "middlebury_dino", "bundler_kermit"]
VAL_PHOTOS = [
    "hloc_sacre_coeur",
    "vggsfm_british_museum",
    "kitti_seq2",
    "vork_mother_child",
    "vggsfm_kitchen",
    "gsdata_room",
    "odm_cmvs_hall",
    "snowmiku_plush",
]


def run_name(n: int, seed: int) -> str:
    return f"scenes-{n:02d}-seed{seed}"


def scaling_config(n: int, seed: int, steps: int = STEPS) -> dict[str, Any]:
    """The resolved-style training config of one point of the curve (``n`` scenes, ``seed``)."""
    if n < 1 or n > len(ORDER):
        raise ValueError(f"number of scenes must be in 1..{len(ORDER)}, got {n}")
    sources: dict[str, Any] = {
        "synthetic": {"type": "synthetic", "weight": SYNTHETIC_SHARE, "num_pairs": 4000, "seed": 1000}
    }
    share = round((1.0 - SYNTHETIC_SHARE) / n, 6)
    for scene, typ, _ in ORDER[:n]:
        src: dict[str, Any] = {"type": "image_pairs", "weight": share, "sets": [scene]}
        if typ == "photos":
            src["root"] = REGISTRY_ROOT
        sources[scene] = src
    return {
        "name": run_name(n, seed),
        "seed": seed,
        "model": {
            "dim": 128,
            "num_res_blocks": 4,
            "num_nac_blocks": 3,
            "mute_noise": False,
            "side_info": ["ratio", "mutual"],
        },
        "loss": {
            "blocks": "last",
            "noise": True,
            "beta_in": 10.0,
            "beta_out": 10.0,
            "weight_noise": 100.0,
            "weight_mass": 1.0,
            "model_clamp": 0.1,
        },
        "data": {
            "root": "${NACNET_SHARED_DATA:-../shared/data}",
            "precompute": True,
            "train": {
                "sources": sources,
                "max_matches": 1000,
                "clean_inliers": False,
                "augment": {"subset": [500, 1000], "swap_prob": 0.5, "tilt_prob": 0.5, "max_tilt_deg": 15},
            },
            "val": {
                "sources": {
                    "heldout": {"type": "image_pairs", "sets": VAL_GT},
                    "photos": {"type": "image_pairs", "root": REGISTRY_ROOT, "sets": VAL_PHOTOS},
                    "synthetic": {"type": "synthetic", "num_pairs": 64, "seed": 9000},
                },
                "batch_size": 8,
            },
        },
        "train": {
            "steps": steps,
            "batch_size": 16,
            "lr": 1.0e-4,
            "lr_milestones": [int(0.8 * steps)],
            "lr_gamma": 0.3,
            "ema_decay": 0.999,
            "grad_clip": 0.5,
            "val_every": 500,
            "checkpoint_every": 100,
            "log_every": 10,
            "threads": 1,
            "precision": "fp32",
            "snapshots": True,
            "select_metric": "photos/mAP@5",
            "init_from": START,
            "progress": False,
            "out_dir": "${NACNET_RUNS:-~/.cache/nacnet/runs}/campaign2-scaling/" + run_name(n, seed),
        },
    }


def write_configs(out: Path, steps: int = STEPS) -> list[Path]:
    """Write one YAML per (subset, seed) of :data:`SUBSETS` / :data:`SEEDS` under ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for n in SUBSETS:
        for seed in SEEDS[n]:
            p = out / f"{run_name(n, seed)}.yaml"
            scenes = ", ".join(s for s, _, _ in ORDER[:n])
            head = (
                f"# Campaign 2 scene-scaling run (issue 22): {n} training scenes, seed {seed}.\n"
                f"# Written by `python benchmarks/scene_scaling.py configs`; scenes: {scenes}.\n"
            )
            atomic_write_text(p, head + yaml.safe_dump(scaling_config(n, seed, steps), sort_keys=False))
            paths.append(p)
    return paths


# --------------------------------------------------------------------------- report


def _combined(rec: dict[str, Any], prefix: str = "") -> dict[str, float]:
    """Pair-weighted mean of the per-source validation metrics over the 433 registry pairs
    (sources ``heldout`` and ``photos``; every metric is a mean over pairs, so the mean of the
    union is the pair-weighted mean of the sources')."""
    out = {}
    n = {s: rec[f"{prefix}{s}/num_pairs"] for s in ("heldout", "photos")}
    for k in ("mAP@5", "AUC@5", "outlier_confidence", "effective_matches", "f1"):
        out[k] = sum(rec[f"{prefix}{s}/{k}"] * n[s] for s in n) / sum(n.values())
    out["num_pairs"] = float(sum(n.values()))
    return out


def final_validation(run_dir: Path) -> dict[str, Any] | None:
    """The last validation record of a run's metrics.jsonl (None if it has none)."""
    f = run_dir / "metrics.jsonl"
    if not f.is_file():
        return None
    last = None
    for line in f.read_text().splitlines():
        r = json.loads(line)
        if r.get("type") == "val":
            last = r
    return last


def _eval_map(eval_dir: Path, stage: str, method: str) -> tuple[float, float] | None:
    """mAP@5 / AUC@5 (fractions) of ``method`` over the 433 registry pairs of one eval stage."""
    from nacnet.eval.metrics import pose_auc, pose_map

    f = eval_dir / stage / "results.json"
    if not f.is_file():
        return None
    errs = []
    for s in json.loads(f.read_text())["sets"]:
        if Path(s["path"]).name == "wide_baseline":
            continue
        for v in s["variants"]:
            if v["method"] == method and v.get("default", True):
                errs += [max(float(r["err_R"]), float(r["err_t"])) for r in v["pairs"]]
    if not errs:
        return None
    e = np.asarray(errs)
    return pose_map(e, (5,))["mAP@5"], pose_auc(e, (5,))["AUC@5"]


def parse_line(text: str) -> tuple[str, tuple[float, float]]:
    """``"LABEL=MAP/AUC"`` (percent, e.g. ``"opencv-ransac (ratio)=86.1/66.6"``) -> (label, fractions)."""
    label, sep, vals = text.rpartition("=")
    parts = vals.split("/")
    try:
        m, a = (float(v) / 100 for v in parts)
    except ValueError:
        m = a = float("nan")
    if not sep or not label or len(parts) != 2 or not (0 <= m <= 1 and 0 <= a <= 1):
        raise ValueError(
            f"classical line must be LABEL=MAP/AUC in percent (e.g. 'poselib (ratio)=92.4/78.6'), got {text!r}"
        )
    return label, (m, a)


def _count(v: float) -> str:
    """A scene count as text: an integer up to 10,000, else powers of ten (``4.4e+12``)."""
    return f"{v:.0f}" if v <= 1e4 else f"{v:.2g}"


def report(
    runs: Path,
    evals: Path | None,
    classical: Path | None,
    out: Path,
    lines: dict[str, tuple[float, float]] | None = None,
) -> str:
    """Table (Markdown), figure (PNG) and trend of the scaling runs found under ``runs``.

    The classical horizontal lines come from ``classical`` (a ``validation_registry.py`` output
    with stage ``ratio``, same pairs) and/or ``lines`` (label -> (mAP@5, AUC@5) fractions, e.g.
    recorded in benchmarks/RESULTS.md for the same 433 pairs); the trend's target is the line
    labelled ``opencv-ransac (ratio)``."""
    rows = []
    for n in SUBSETS:
        for seed in SEEDS[n]:
            name = run_name(n, seed)
            rec = final_validation(runs / name)
            if rec is None:
                continue
            row: dict[str, Any] = {"scenes": n, "seed": seed, "step": rec["step"], "time_s": rec.get("time_s")}
            row.update({f"raw/{k}": v for k, v in _combined(rec).items()})
            if "ema/heldout/num_pairs" in rec:
                row.update({f"ema/{k}": v for k, v in _combined(rec, "ema/").items()})
            if evals is not None:
                for stage, method in (("nacnet", "nacnet"), ("modes", "nacnet+refine"), ("modes", "nacnet+poselib")):
                    r = _eval_map(evals / name, stage, method)
                    if r is not None:
                        row[f"{method}/mAP@5"], row[f"{method}/AUC@5"] = r
            rows.append(row)
    if not rows:
        raise ValueError(f"no finished scaling run under {runs}")
    lines_h = dict(lines or {})
    if classical is not None:
        for m in ("opencv-ransac", "poselib"):
            r = _eval_map(classical, "ratio", m)
            if r is not None:
                lines_h[m + " (ratio)"] = r
    key = "ema/mAP@5" if "ema/mAP@5" in rows[0] else "raw/mAP@5"
    x = np.log10([r["scenes"] for r in rows])
    y = np.array([100 * r[key] for r in rows])
    fit = None
    if len(set(x.tolist())) >= 2:
        slope, icpt = np.polyfit(x, y, 1)
        fit = {"slope_per_decade": float(slope), "intercept": float(icpt), "metric": key}
        target = lines_h.get("opencv-ransac (ratio)")
        if target is not None and slope > 0:
            fit["scenes_to_reach_opencv_ransac"] = float(10 ** ((100 * target[0] - icpt) / slope))
    cols = [
        ("scenes", "{:d}"),
        ("seed", "{:d}"),
        ("step", "{:d}"),
        ("raw/mAP@5", "pct"),
        ("ema/mAP@5", "pct"),
        ("ema/AUC@5", "pct"),
        ("ema/outlier_confidence", "pct"),
        ("ema/effective_matches", "{:.1f}"),
        ("nacnet/mAP@5", "pct"),
        ("nacnet+refine/mAP@5", "pct"),
        ("nacnet+poselib/mAP@5", "pct"),
    ]
    md = ["| " + " | ".join(c for c, _ in cols) + " |", "|" + "---|" * len(cols)]
    for r in rows:
        cells = []
        for c, f in cols:
            v = r.get(c)
            cells.append("-" if v is None else (f"{100 * v:.1f}" if f == "pct" else f.format(v)))
        md.append("| " + " | ".join(cells) + " |")
    for lab, (m, a) in lines_h.items():
        md.append(f"\nReference line, same registry pairs: {lab} mAP@5 {100 * m:.1f} / AUC@5 {100 * a:.1f}")
    if fit:
        md.append(
            f"\nTrend ({key}): {fit['slope_per_decade']:.1f} points per tenfold scenes, "
            f"{fit['intercept']:.1f} at one scene"
            + (
                f"; reaches OpenCV RANSAC (ratio) at ~{_count(fit['scenes_to_reach_opencv_ransac'])} scenes"
                if "scenes_to_reach_opencv_ransac" in fit
                else ""
            )
        )
    text = "\n".join(md) + "\n"
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "scene-scaling.md", text)
    atomic_write_text(
        out / "scene-scaling.json", json.dumps({"rows": rows, "classical": lines_h, "fit": fit}, indent=1) + "\n"
    )
    _figure(rows, lines_h, fit, key, out / "scene-scaling.png")
    return text


def _figure(
    rows: list[dict[str, Any]], lines_h: dict[str, tuple[float, float]], fit: Any, key: str, path: Path
) -> None:
    import matplotlib  # optional dependency (the "viz" extra)

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import NullFormatter

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    ax = axes[0]
    series = [(key, "nacnet mAP@5, linear (validation)", "o-"), (key.replace("mAP@5", "AUC@5"), "nacnet AUC@5", "x-")]
    series += [(m, m, s) for m, s in (("nacnet+refine/mAP@5", "s-"), ("nacnet+poselib/mAP@5", "^-"))]
    for k, lab, style in series:
        pts = [(r["scenes"], 100 * r[k]) for r in rows if r.get(k) is not None]
        if pts:
            xs, ys = zip(*pts)
            ax.plot(xs, ys, style[0], label=lab)
    if fit:
        xx = np.array([min(r["scenes"] for r in rows), max(r["scenes"] for r in rows)])
        ax.plot(xx, fit["intercept"] + fit["slope_per_decade"] * np.log10(xx), "k:", label="trend (linear)")
    for (lab, (m, _)), c in zip(lines_h.items(), ("tab:red", "tab:purple", "tab:gray", "tab:olive", "tab:cyan")):
        ax.axhline(100 * m, color=c, ls="--", label=lab)
    ax.set_xscale("log")
    ax.set_xticks(SUBSETS)
    ax.set_xticklabels([str(s) for s in SUBSETS])
    ax.xaxis.set_minor_formatter(NullFormatter())
    ax.set_xlabel("real training scenes")
    ax.set_ylabel("mAP@5 (%), 433 registry validation pairs")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    ax = axes[1]
    k = key.replace("mAP@5", "outlier_confidence")
    mass = [(r["scenes"], 100 * r[k]) for r in rows if r.get(k) is not None]
    if mass:
        xs, ys = zip(*mass)
        ax.plot(xs, ys, "o", label="outlier weight mass (%)")
    k = key.replace("mAP@5", "effective_matches")
    pts = [(r["scenes"], r[k]) for r in rows if r.get(k) is not None]
    if pts:
        xs, ys = zip(*pts)
        ax2 = ax.twinx()
        ax2.plot(xs, ys, "s", color="tab:green", label="effective matches")
        ax2.set_ylabel("effective matches (1 / sum w^2), squares")
        ax2.set_ylim(bottom=0, top=1.5 * max(ys))
    ax.set_xscale("log")
    ax.set_xticks(SUBSETS)
    ax.set_xticklabels([str(s) for s in SUBSETS])
    ax.xaxis.set_minor_formatter(NullFormatter())
    ax.set_xlabel("real training scenes")
    ax.set_ylabel("outlier weight mass (%), circles")
    ax.set_ylim(bottom=0, top=max([1.0] + [1.5 * y for _, y in mass]))
    ax.grid(alpha=0.3)
    fig.suptitle("Campaign 2: accuracy without RANSAC against the number of training scenes")
    fig.tight_layout()
    tmp = path.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    tmp.replace(path)


def reference(weights: str, config: Path, out: Path) -> dict[str, Any]:
    """Score ``weights`` (a shipped name or a .pt path) with the training runs' own validation:
    the validation sources of the scaling ``config`` (same pairs, same match subsets, same
    protocol as every point of the curve), so a reference model such as the shipped default sits
    on the same axis as the runs. Writes ``out`` (JSON: per-source metrics and the pair-weighted
    combination over the 433 registry pairs)."""
    import torch

    from nacnet.config import load_config
    from nacnet.data.sources import build_val_batches
    from nacnet.pretrained import load_pretrained
    from nacnet.training.validation import validate

    conf = load_config(config)
    model = load_pretrained(weights, device="cpu", precision="fp32")
    per_source = validate(model, build_val_batches(conf), torch.device("cpu"))
    rec = {"weights": weights, "config": str(config), **per_source}
    rec["combined"] = _combined(per_source)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out, json.dumps(rec, indent=1) + "\n")
    return rec


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("configs", help="write the run configs")
    c.add_argument("--out", type=Path, default=Path("docs/models/campaign2/scaling"))
    c.add_argument("--steps", type=int, default=STEPS)
    r = sub.add_parser("report", help="table, figure and trend of finished runs")
    r.add_argument("--runs", type=Path, required=True, help="folder of the run folders")
    r.add_argument("--evals", type=Path, default=None, help="folder of validation_registry.py outputs per run")
    r.add_argument("--classical", type=Path, default=None, help="validation_registry.py output with --stage ratio")
    r.add_argument(
        "--line",
        action="append",
        default=[],
        metavar="LABEL=MAP/AUC",
        help="a classical line in percent (repeatable), e.g. 'opencv-ransac (ratio)=86.1/66.6'",
    )
    r.add_argument("--out", type=Path, default=Path("docs/models/campaign2"))
    f = sub.add_parser("reference", help="score a model with the runs' own validation (e.g. the shipped default)")
    f.add_argument("--weights", required=True, help="shipped name or .pt path")
    f.add_argument("--config", type=Path, default=Path("docs/models/campaign2/scaling/scenes-03-seed0.yaml"))
    f.add_argument("--out", type=Path, required=True, help="JSON file")
    a = ap.parse_args()
    if a.cmd == "reference":
        rec = reference(a.weights, a.config, a.out)
        print(json.dumps(rec["combined"], indent=1))
    elif a.cmd == "configs":
        for p in write_configs(a.out, a.steps):
            print(p)
    else:
        try:
            lines = dict(parse_line(t) for t in a.line)
        except ValueError as exc:
            ap.error(str(exc))
        print(report(a.runs.expanduser(), a.evals, a.classical, a.out, lines))


if __name__ == "__main__":
    main()
