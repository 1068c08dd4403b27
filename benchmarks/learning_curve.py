"""Learning curves of training runs on validation scenes: accuracy against training pairs seen.

For every weights snapshot of one or more runs (``<run>/snapshots/step-*.pt``, written by the
trainer with ``train.snapshots=true``; also ``best.pt`` / ``weights.pt`` are not needed), on the
given validation sets (image-pair folders or OANet HDF5 files, the ``nacnet benchmark`` inputs):

- ``nacnet`` (no RANSAC, the lineage's protocol) and ``nacnet+ransac`` through
  :func:`nacnet.eval.benchmark.run_benchmark` (the same protocol, matches and code as
  ``nacnet benchmark``): mAP@5/10/20 and AUC@5/10/20 over all validation pairs pooled and per set;
- the *outlier weight mass*: the share of the weighted eight-point's confidence that lies on
  GT outliers (OTM labels), per pair, averaged (:mod:`nacnet.training.validation`);
- the classical estimators once, on the same pairs (OpenCV RANSAC and PoseLib on ratio-test
  matches, OpenCV RANSAC on all matches): horizontal lines.

``--steps 1000,2000,...`` evaluates only those snapshots (a pre-registered candidate list);
``--ema`` adds, for runs trained with ``train.ema_decay``, the weight averages under
``<run>/snapshots/ema/`` as a series ``<run>-ema``.

Pairs seen = step x the run's global batch size (from the run's ``config.yaml``), plus the pairs
of the run it was initialised from when ``--offset-pairs RUN=N`` says so. Per-pair records are
cached under ``--out`` (a second call only evaluates new snapshots). Writes ``curve.json``,
``curve.md`` and ``curve.png`` (log-x) atomically.

    python benchmarks/learning_curve.py --run ~/.cache/nacnet/runs/campB-side \\
        --data ../shared/data/strecha_castlep30 --data ../shared/data/middlebury_dino --out out/curve
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np


def _snapshots(
    run: Path, every: int, steps: Sequence[int] | None = None, sub: str = "snapshots"
) -> list[tuple[int, Path]]:
    """(step, path) of the run's snapshots under ``sub``: the given ``steps`` only (each must
    exist), else every ``every``-th and the last."""
    snaps = []
    for p in sorted((run / sub).glob("step-*.pt")):
        m = re.fullmatch(r"step-(\d+)\.pt", p.name)
        if m:
            snaps.append((int(m.group(1)), p))
    if steps:
        have = dict(snaps)
        missing = [s for s in steps if s not in have]
        if missing:
            raise SystemExit(
                f"learning_curve.py: {run / sub} has no snapshot of step(s) {missing} (it has {sorted(have)})"
            )
        return [(s, have[s]) for s in sorted(set(steps))]
    if every > 1 and snaps:
        last = snaps[-1]
        snaps = [s for i, s in enumerate(snaps) if i % every == 0]
        if snaps[-1] != last:
            snaps.append(last)
    return snaps


def _batch_size(run: Path) -> int:
    import yaml

    conf = yaml.safe_load((run / "config.yaml").read_text())
    return int(conf["train"]["batch_size"])


def _pooled(result: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """ "<label> [<input>]" -> {"all": summary over all pairs of all sets, <set>: summary}."""
    from nacnet.eval import report as rep

    out: dict[str, dict[str, Any]] = {}
    records: dict[str, list[dict[str, Any]]] = {}
    for s in result["sets"]:
        for v in s["variants"]:
            if not v["default"]:
                continue
            key = f"{v['label']} [{v['input']}]"
            out.setdefault(key, {})[s["name"]] = v["summary"]
            records.setdefault(key, []).extend(v["pairs"])
    for label, recs in records.items():
        out[label]["all"] = rep.summarize(recs)
    return out


def _outlier_mass(weights: Path, samples: list[dict[str, Any]], precision: str) -> dict[str, float]:
    """Mean share of the confidence on GT outliers: over all samples ("all") and per set."""
    import torch

    from nacnet.data.sample import collate
    from nacnet.pretrained import load_pretrained
    from nacnet.training.validation import predict_batches

    model = load_pretrained(weights, device="cpu", precision=precision)
    rows = []
    for j in range(0, len(samples), 8):
        rows += predict_batches(model, [collate(samples[j : j + 8])], torch.device("cpu"))
    out = {"all": float(np.mean([r["outlier_confidence"] for r in rows]))}
    for src in sorted({r["source"] for r in rows}):
        out[src] = float(np.mean([r["outlier_confidence"] for r in rows if r["source"] == src]))
    return out


def _val_samples(data: Sequence[str], max_pairs: int | None) -> list[dict[str, Any]]:
    from nacnet.data.image_pairs import ImagePairDataset
    from nacnet.training.data import TRAIN_KEYS

    samples = []
    for d in data:
        p = Path(d).expanduser()
        if p.suffix in (".h5", ".hdf5"):
            from nacnet.data.oanet_hdf5 import OANetHDF5Dataset

            ds: Any = OANetHDF5Dataset(p)
        else:
            ds = ImagePairDataset(p)
        n = len(ds) if not max_pairs else min(len(ds), max_pairs)
        for i in range(n):
            s = {k: v for k, v in ds[i].items() if k in TRAIN_KEYS}
            s["name"], s["source"] = str(s.get("name", i)), p.stem if p.is_file() else p.name
            samples.append(s)
    return samples


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", action="append", required=True, help="run folder with snapshots/ (repeatable)")
    ap.add_argument("--data", action="append", required=True, help="validation set (repeatable)")
    ap.add_argument("--out", required=True, help="output folder (cache of per-pair records, curve.*)")
    ap.add_argument("--every", type=int, default=1, help="evaluate every k-th snapshot (and the last)")
    ap.add_argument(
        "--steps",
        default=None,
        help="comma-separated steps: evaluate only these snapshots (e.g. pre-registered candidates)",
    )
    ap.add_argument(
        "--ema",
        action="store_true",
        help="also evaluate the weight averages of runs trained with train.ema_decay "
        "(<run>/snapshots/ema/, as the series '<run>-ema')",
    )
    ap.add_argument(
        "--offset-pairs",
        action="append",
        default=[],
        help="RUN_NAME=N: pairs the run's initial weights had already seen (log-x axis)",
    )
    ap.add_argument("--precision", default="fp32", choices=("fp32", "bf16"))
    ap.add_argument("--max-pairs", type=int, default=None, help="first N pairs of each set")
    args = ap.parse_args(argv)

    from nacnet.eval.benchmark import BenchmarkConfig, run_benchmark
    from nacnet.io import atomic_write_text

    out = Path(args.out).expanduser()
    out.mkdir(parents=True, exist_ok=True)
    offsets = {k: int(v) for k, v in (o.split("=", 1) for o in args.offset_pairs)}
    common = dict(progress=False, max_pairs=args.max_pairs, resume=True)

    classical: dict[str, dict[str, Any]] = {}
    for inp in ("ratio", "all"):
        methods = ("opencv-ransac", "poselib") if inp == "ratio" else ("opencv-ransac",)
        res = run_benchmark(
            args.data,
            BenchmarkConfig(methods=methods, classical_input=inp, **common),
            out_dir=out / f"classical-{inp}",
            command="learning_curve.py (classical)",
        )
        classical.update(_pooled(res))

    samples = _val_samples(args.data, args.max_pairs)
    old = out / "curve.json"
    cached: dict[str, Any] = json.loads(old.read_text())["runs"] if old.is_file() else {}
    # runs evaluated by earlier calls on the same data stay in the record
    prev_data = json.loads(old.read_text()).get("data") if old.is_file() else None
    keep = {k: v for k, v in cached.items() if prev_data == [str(d) for d in args.data]}
    curve: dict[str, Any] = {"data": [str(d) for d in args.data], "classical": classical, "runs": keep}
    steps = [int(s) for s in args.steps.split(",")] if args.steps else None
    series = []
    for run_s in args.run:
        run = Path(run_s).expanduser()
        series.append((run, run.name, "snapshots"))
        if args.ema and (run / "snapshots" / "ema").is_dir():
            series.append((run, f"{run.name}-ema", "snapshots/ema"))
    for run, name, sub in series:
        bs = _batch_size(run)
        rows = []
        done = {r["step"]: r for r in cached.get(name, {}).get("points", [])}
        for step, snap in _snapshots(run, args.every, steps, sub):
            if step in done:
                rows.append(done[step])
                continue
            res = run_benchmark(
                args.data,
                BenchmarkConfig(
                    methods=("nacnet", "nacnet+ransac"), weights=str(snap), precision=args.precision, **common
                ),
                out_dir=out / "runs" / name / f"step-{step:07d}",
                command="learning_curve.py",
            )
            pooled = _pooled(res)
            row = {
                "step": step,
                "pairs_seen": step * bs + offsets.get(name, offsets.get(run.name, 0)),
                "outlier_mass": _outlier_mass(snap, samples, args.precision),
                **pooled,
            }
            rows.append(row)
            nac = [k for k in pooled if k.startswith("nacnet") and "ransac" not in k][0]
            print(
                f"{name} step {step}: mAP@5 {100 * pooled[nac]['all']['mAP@5']:.1f}, outlier mass "
                f"{100 * row['outlier_mass']['all']:.1f} %",
                file=sys.stderr,
            )
            curve["runs"][name] = {"batch_size": bs, "points": rows}
            atomic_write_text(out / "curve.json", json.dumps(curve, indent=1))
        curve["runs"][name] = {"batch_size": bs, "points": rows}
    atomic_write_text(out / "curve.json", json.dumps(curve, indent=1))
    atomic_write_text(out / "curve.md", render(curve))
    plot(curve, out / "curve.png")
    print(render(curve))
    return 0


def _labels(point: dict[str, Any]) -> tuple[str, str]:
    keys = [k for k in point if isinstance(point[k], dict) and "all" in point[k] and k != "outlier_mass"]
    nac = [k for k in keys if "ransac" not in k][0]
    both = [k for k in keys if "ransac" in k][0]
    return nac, both


def render(curve: dict[str, Any]) -> str:
    """Markdown: the classical lines, then per run one row per evaluated snapshot (%)."""
    lines = ["| method | mAP@5 | mAP@10 | mAP@20 | AUC@5 |", "|---|---|---|---|---|"]
    for label, s in curve["classical"].items():
        a = s["all"]
        lines.append(
            f"| {label} | {100 * a['mAP@5']:.1f} | {100 * a['mAP@10']:.1f} | {100 * a['mAP@20']:.1f} "
            f"| {100 * a['AUC@5']:.1f} |"
        )
    for run, r in curve["runs"].items():
        lines += [
            "",
            f"Run `{run}` (batch {r['batch_size']}):",
            "",
            "| step | pairs seen | nacnet mAP@5 / 10 / 20 | AUC@5 | outlier weight mass | nacnet+ransac mAP@5 |",
            "|---|---|---|---|---|---|",
        ]
        for p in r["points"]:
            nac, both = _labels(p)
            a, b = p[nac]["all"], p[both]["all"]
            lines.append(
                f"| {p['step']} | {p['pairs_seen']} | {100 * a['mAP@5']:.1f} / {100 * a['mAP@10']:.1f} / "
                f"{100 * a['mAP@20']:.1f} | {100 * a['AUC@5']:.1f} | {100 * p['outlier_mass']['all']:.2f} % "
                f"| {100 * b['mAP@5']:.1f} |"
            )
    return "\n".join(lines) + "\n"


def plot(curve: dict[str, Any], path: Path) -> None:
    """Three panels against pairs seen (log x): mAP@5, AUC@5, outlier weight mass."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from nacnet.io import atomic_path

    fig, axes = plt.subplots(1, 3, figsize=(16, 4.6))
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, (run, r) in enumerate(curve["runs"].items()):
        pts = [p for p in r["points"] if p["pairs_seen"] > 0]
        if not pts:
            continue
        x = [p["pairs_seen"] for p in pts]
        nac, both = _labels(pts[0])
        c = colors[i % len(colors)]
        for ax, key in ((axes[0], "mAP@5"), (axes[1], "AUC@5")):
            ax.plot(x, [100 * p[nac]["all"][key] for p in pts], "-o", ms=3, color=c, label=f"{run}: nacnet")
            ax.plot(x, [100 * p[both]["all"][key] for p in pts], "--s", ms=3, color=c, label=f"{run}: nacnet+ransac")
        axes[2].plot(x, [100 * p["outlier_mass"]["all"] for p in pts], "-o", ms=3, color=c, label=run)
    for j, (label, s) in enumerate(curve["classical"].items()):
        for ax, key in ((axes[0], "mAP@5"), (axes[1], "AUC@5")):
            ax.axhline(100 * s["all"][key], color="k", ls=[":", "-.", "--"][j % 3], lw=1, label=label)
    for ax, title in zip(axes, ("mAP@5 (%)", "AUC@5 (%)", "outlier weight mass (%)")):
        ax.set_xscale("log")
        ax.set_xlabel("training pairs seen")
        ax.set_title(title)
        ax.grid(True, alpha=0.3)
    axes[2].set_yscale("log")
    axes[0].legend(fontsize=7, loc="best")
    axes[2].legend(fontsize=7, loc="best")
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)


if __name__ == "__main__":
    raise SystemExit(main())
