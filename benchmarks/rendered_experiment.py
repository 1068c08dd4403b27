#!/usr/bin/env python
"""Issue 21's experiment, small version: equal-budget fine-tuning of ``nacnet-cpu-v5`` on
real + coordinate-synthetic pairs (today's recipe) vs real + rendered pairs vs rendered pairs
alone, scored on the validation scenes without RANSAC.

    OMP_NUM_THREADS=1 nice -n 10 python benchmarks/rendered_experiment.py [--steps 150] [--batch 8] \\
        [--lr 3e-5] [--rendered-pairs 120] [--rendered-cache out/rendered-bench] [--out out/rendered-exp]

Every run starts from ``nacnet/weights/nacnet-cpu-v5.pt`` with v5's own config
(``docs/models/nacnet-cpu-v5-run/config.yaml``: model, loss, augmentation, ``max_matches``
1000) and differs from the others only in ``data.train.sources``:

- ``real+coord``: the dev scenes (``image_pairs``, weight 0.8) + coordinate synthetic (0.2);
- ``real+rendered``: the dev scenes (0.8) + ``rendered`` pairs (0.2);
- ``rendered``: ``rendered`` pairs alone.

The rendered set is ``--rendered-pairs`` items, seed 0, default ``RenderedConfig``, photos of every
set except the validation scenes, read from the cache ``benchmarks/rendered_pairs.py`` fills
(same key: rendered again only if the code changed). fp32, one thread, ``--steps`` steps of
``--batch`` pairs at ``--lr``, no intermediate validation. Validation: the four GT validation
scenes of ``../shared/data`` (``strecha_castlep30``, ``middlebury_dino``, ``sceaux_castle``,
``bundler_kermit``; all matches, no RANSAC): mAP@5, AUC@5, outlier weight mass (the confidence
mass on GT outliers), precision / recall of the predicted inliers, per scene; v5 itself first.
Prints a Markdown table (metrics in %) and writes ``--out``/results.json; a second call with the
same ``--out`` skips the runs already there and prints the table again.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import sys
import time
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[1]

VAL_SETS = ["strecha_castlep30", "middlebury_dino", "sceaux_castle", "bundler_kermit"]


def base_config(a) -> dict:
    raw = yaml.safe_load((REPO / "docs/models/nacnet-cpu-v5-run/config.yaml").read_text())
    raw["name"] = "rendered-exp"
    raw["data"]["root"] = a.root
    raw["data"]["val"]["sources"] = {s: {"type": "image_pairs", "sets": [s]} for s in VAL_SETS}
    raw["data"]["val"]["batch_size"] = 4
    t = raw["train"]
    t.update(
        steps=a.steps,
        batch_size=a.batch,
        lr=a.lr,
        lr_milestones=[],
        init_from=str(REPO / "nacnet/weights/nacnet-cpu-v5.pt"),
        device="cpu",
        threads=1,
        precision="fp32",
        val_every=0,
        checkpoint_every=max(1, a.steps // 3),
        snapshots=False,
        tensorboard=False,
        progress=False,
        select_metric="mAP@5",
    )
    return raw


def sources(a) -> dict[str, dict]:
    dev = {
        "type": "image_pairs",
        "weight": 0.8,
        "sets": ["instantngp_fox", "lund_door", "strecha_herzjesusp25", "astrovision_vesta", "ethiopianhead"],
    }
    coord = {"type": "synthetic", "weight": 0.2, "num_pairs": 4000, "seed": 1000}
    ren = {"type": "rendered", "weight": 0.2, "num_pairs": a.rendered_pairs, "seed": 0, "cache_dir": a.rendered_cache}
    return {
        "real+coord": {"dev": dev, "synthetic": coord},
        "real+rendered": {"dev": dev, "rendered": ren},
        "rendered": {"rendered": dict(ren, weight=1.0)},
    }


def row(metrics: dict) -> dict:
    """The pooled metrics over every validation pair (all scenes)."""
    return {k: metrics[k] for k in ("mAP@5", "AUC@5", "outlier_confidence", "precision", "recall", "num_pairs")}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, default=150)
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--lr", type=float, default=3e-5)
    p.add_argument("--rendered-pairs", type=int, default=120)
    p.add_argument("--rendered-cache", default=str(REPO / "out" / "rendered-bench"))
    p.add_argument("--root", default=os.environ.get("NACNET_SHARED_DATA", str(REPO.parent / "shared" / "data")))
    p.add_argument("--out", default=str(REPO / "out" / "rendered-exp"))
    p.add_argument("--runs", nargs="*", default=None, help="subset of the runs (default: all)")
    a = p.parse_args()

    import torch

    torch.set_num_threads(1)
    from nacnet.config import resolve_config
    from nacnet.pretrained import load_pretrained
    from nacnet.training import train
    from nacnet.training.data import build_val_batches
    from nacnet.training.validation import validate

    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    res_path = out / "results.json"
    results = json.loads(res_path.read_text()) if res_path.exists() else {}
    results.setdefault(
        "setup",
        {
            "steps": a.steps,
            "batch": a.batch,
            "lr": a.lr,
            "rendered_pairs": a.rendered_pairs,
            "command": " ".join(sys.argv),
            "loadavg_start": os.getloadavg(),
        },
    )
    base = base_config(a)
    if "v5" not in results:
        t0 = time.time()
        conf = resolve_config(copy.deepcopy(base))
        model = load_pretrained(str(REPO / "nacnet/weights/nacnet-cpu-v5.pt"), device="cpu", precision="fp32")
        m = validate(model, build_val_batches(conf), torch.device("cpu"))
        results["v5"] = {"metrics": m, "wall_s": time.time() - t0}
        res_path.write_text(json.dumps(results, indent=1))
        print("v5", row(m), flush=True)
    for name, srcs in sources(a).items():
        if (a.runs and name not in a.runs) or name in results:
            continue
        raw = copy.deepcopy(base)
        raw["name"] = f"rendered-exp-{name}"
        raw["data"]["train"]["sources"] = copy.deepcopy(srcs)
        t0 = time.time()
        summary = train(resolve_config(raw), out_dir=out / name.replace("+", "_"))
        results[name] = {
            "metrics": summary["final_val"],
            "wall_s": time.time() - t0,
            "pairs_per_s": summary.get("pairs_per_s"),
        }
        res_path.write_text(json.dumps(results, indent=1))
        print(name, row(summary["final_val"]), flush=True)
    results["setup"].setdefault("loadavg_end", os.getloadavg())
    res_path.write_text(json.dumps(results, indent=1))

    print(
        "\n| model | mAP@5 (all) | AUC@5 | outlier weight mass | precision | recall | "
        + " | ".join(f"{s} mAP@5" for s in VAL_SETS)
        + " |"
    )
    print("|---" * (6 + len(VAL_SETS)) + "|")
    for name in ["v5", "real+coord", "real+rendered", "rendered"]:
        if name not in results:
            continue
        m = results[name]["metrics"]
        r = row(m)
        print(
            f"| {name} | {100 * r['mAP@5']:.1f} ({r['num_pairs']:.0f}) | {100 * r['AUC@5']:.1f} | "
            f"{100 * r['outlier_confidence']:.2f} % | {r['precision']:.3f} | {r['recall']:.3f} | "
            + " | ".join(f"{100 * m[f'{s}/mAP@5']:.1f}" for s in VAL_SETS)
            + " |"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
