#!/usr/bin/env python
"""The paper's ablations at one small, equal training budget (issue 13, item 6).

    python benchmarks/ablations.py --out DIR [--steps1 400] [--steps2 200] [--seeds 0]
        [--variants two-stage one-stage no-noise-head nac1 nac2] [--photo-root ~/.cache/nacnet/photo_sets]
        [--markdown OUT.md] [-- key=value ...]

Every variant trains the paper-faithful model (4-channel input, the CPU size: dim 128, 4
residual blocks) from scratch (random init, ``--seeds``) with ``nacnet train`` on the same data
and the same number of training pairs, then is validated once at the end:

- ``two-stage`` (the paper's protocol): stage 1 (``cpu-stage1``: GT inliers at their noise-free
  positions, noise heads muted, loss on every NAC block) for ``--steps1`` steps, then stage 2
  (``cpu-stage2``: the noisy input, noise heads on, loss on the last block + the noise loss) for
  ``--steps2`` steps from stage 1's final weights;
- ``one-stage``: stage 2's data and loss from the first step, ``--steps1 + --steps2`` steps, with
  stage 1's learning-rate schedule stretched over them;
- ``no-noise-head``: as ``two-stage``, but stage 2 keeps the noise heads muted (``delta = 0``, no
  noise loss): no denoising (reuses ``two-stage``'s stage 1);
- ``nac1`` / ``nac2``: as ``two-stage`` with 1 / 2 NAC blocks instead of 3.

Data (split by scene, as the campaign): training = the campaign's real scenes (``cpu-campaign``'s
``dev`` sets, SIFT-2000 matches, prepared once) + synthetic pairs, half each; validation = the
campaign's validation scenes (the four ``heldout`` sets of ``../shared/data`` and, where built,
the validation photo sets under ``--photo-root``), plus 128 synthetic pairs. Each stage is a run
folder under ``--out`` (resumable: a finished stage is skipped, an interrupted one resumed from
its ``last.pt``). The table (JSON + markdown) has per variant and seed: mAP@5 on the real
validation pairs (pooled) and per source, AUC@5, outlier weight mass, F1, synthetic mAP@5,
training pairs and wall time.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _campaign_sets() -> tuple[str, str]:
    """The campaign's training and held-out scene lists, read from ``cpu-campaign`` (one place)."""
    from nacnet.config import config_path, read_yaml

    c = read_yaml(config_path("cpu-campaign"))
    dev = c["data"]["train"]["sources"]["dev"]["sets"]
    held = c["data"]["val"]["sources"]["heldout"]["sets"]
    return "[" + ", ".join(dev) + "]", "[" + ", ".join(held) + "]"


DEV_SETS, HELDOUT_SETS = _campaign_sets()
PHOTO_VAL_SETS = ("hloc_sacre_coeur", "vggsfm_british_museum", "vggsfm_kitchen")
VARIANTS = ("two-stage", "one-stage", "no-noise-head", "nac1", "nac2")
REAL_SOURCES = ("heldout", "photos")


def common_overrides(args: argparse.Namespace) -> list[str]:
    ov = [
        f"data.train.sources.dev.sets={DEV_SETS}",
        "data.train.sources.dev.weight=0.5",
        "data.train.sources.synthetic.weight=0.5",
        f"data.val.sources.heldout.sets={HELDOUT_SETS}",
        "data.val.sources.synthetic.num_pairs=128",
        "data.prepare=true",
        "train.val_every=0",
        "train.snapshots=false",
        "train.tensorboard=false",
        "train.init_from=null",
    ]
    root = Path(os.path.expanduser(args.photo_root))
    sets = [s for s in PHOTO_VAL_SETS if (root / s / "pairs.txt").is_file()]
    if sets:
        ov.append("data.val.sources.photos={type: image_pairs, root: %s, sets: [%s]}" % (root, ", ".join(sets)))
    return ov + list(args.overrides)


def stages(variant: str, seed: int, args: argparse.Namespace) -> list[tuple[str, str, list[str]]]:
    """(run folder name, config, overrides) of each stage of ``variant``."""
    s1, s2 = args.steps1, args.steps2
    sched1 = [f"train.steps={s1}", f"train.lr_milestones=[{int(0.75 * s1)}]"]
    sched2 = [f"train.steps={s2}", f"train.lr_milestones=[{int(0.8 * s2)}]"]
    seed_ov = [f"seed={seed}"]
    blocks = {"nac1": 1, "nac2": 2}.get(variant, 3)
    model = [f"model.num_nac_blocks={blocks}"]
    tag = f"nac{blocks}" if variant in ("nac1", "nac2") else "nac3"
    stage1 = (f"stage1-{tag}-seed{seed}", "cpu-stage1", model + sched1 + seed_ov)
    if variant == "one-stage":
        steps = s1 + s2
        return [
            (
                f"one-stage-seed{seed}",
                "cpu-stage2",
                model
                + seed_ov
                + [f"train.steps={steps}", "train.lr=1.0e-3", f"train.lr_milestones=[{int(0.75 * steps)}]"],
            )
        ]
    init = f"train.init_from={args.out}/{stage1[0]}/weights.pt"
    if variant == "no-noise-head":
        return [
            stage1,
            (
                f"stage2-nonoise-seed{seed}",
                "cpu-stage2",
                model + sched2 + seed_ov + [init, "model.mute_noise=true", "loss.noise=false"],
            ),
        ]
    return [stage1, (f"stage2-{tag}-seed{seed}", "cpu-stage2", model + sched2 + seed_ov + [init])]


def run_stage(name: str, config: str, overrides: list[str], args: argparse.Namespace) -> dict:
    out = Path(args.out) / name
    summary = out / "summary.json"
    if summary.is_file():
        print(f"{name}: done before, reused", flush=True)
        return json.loads(summary.read_text())
    cmd = [
        sys.executable,
        "-m",
        "nacnet",
        "train",
        "--config",
        config,
        *common_overrides(args),
        *overrides,
        "--out",
        str(out),
    ]
    if (out / "last.pt").is_file():
        cmd.append("--resume")
    print(f"{name}: {' '.join(cmd[3:])}", flush=True)
    t0 = time.time()
    r = subprocess.run(cmd, cwd=REPO)
    if r.returncode:
        raise SystemExit(f"{name}: nacnet train failed (rc {r.returncode})")
    s = json.loads(summary.read_text())
    print(f"{name}: {s['steps']} steps in {time.time() - t0:.0f} s", flush=True)
    return s


def row_of(variant: str, seed: int, summaries: list[dict]) -> dict:
    final = summaries[-1]["final_val"]
    pairs = sum(s["steps_this_run"] * s["batch_size"] for s in summaries)
    wall = sum(s["wall_time_s"] for s in summaries)
    real = [(src, final[f"{src}/num_pairs"]) for src in REAL_SOURCES if f"{src}/num_pairs" in final]
    n = sum(k for _, k in real)

    def pooled(key: str) -> float:
        return sum(final[f"{src}/{key}"] * k for src, k in real) / max(n, 1)

    row = {
        "variant": variant,
        "seed": seed,
        "train_pairs": pairs,
        "wall_s": wall,
        "real_pairs": int(n),
        "mAP@5": pooled("mAP@5"),
        "mAP@10": pooled("mAP@10"),
        "AUC@5": pooled("AUC@5"),
        "outlier_confidence": pooled("outlier_confidence"),
        "f1": pooled("f1"),
        "effective_matches": pooled("effective_matches"),
        "synthetic/mAP@5": final.get("synthetic/mAP@5", float("nan")),
    }
    for src, _ in real:
        row[f"{src}/mAP@5"] = final[f"{src}/mAP@5"]
    return row


def markdown(rows: list[dict]) -> str:
    srcs = [s for s in REAL_SOURCES if any(f"{s}/mAP@5" in r for r in rows)]
    head = (
        "| variant | seed | real mAP@5 / @10 | "
        + " | ".join(f"{s} mAP@5" for s in srcs)
        + " | real AUC@5 | outlier weight mass | F1 | effective matches | synthetic mAP@5 | training pairs | wall (min) |"
    )
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in rows:
        per = " | ".join(f"{100 * r.get(f'{s}/mAP@5', float('nan')):.1f}" for s in srcs)
        lines.append(
            f"| {r['variant']} | {r['seed']} | {100 * r['mAP@5']:.1f} / {100 * r['mAP@10']:.1f} | {per} | "
            f"{100 * r['AUC@5']:.1f} | {100 * r['outlier_confidence']:.1f} % | {100 * r['f1']:.1f} | "
            f"{r['effective_matches']:.0f} | {100 * r['synthetic/mAP@5']:.1f} | {r['train_pairs']} | "
            f"{r['wall_s'] / 60:.1f} |"
        )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", required=True, help="folder of the runs (one per stage) and the results")
    p.add_argument("--steps1", type=int, default=400, help="stage-1 steps (default 400)")
    p.add_argument("--steps2", type=int, default=200, help="stage-2 steps (default 200)")
    p.add_argument("--seeds", type=int, nargs="+", default=[0])
    p.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS)
    p.add_argument(
        "--photo-root",
        default="~/.cache/nacnet/photo_sets",
        help="folder of the photo sets (validation sets used where built)",
    )
    p.add_argument("--markdown", default=None, help="also write the table here")
    p.add_argument("overrides", nargs="*", help="config overrides key=value for every stage (after --)")
    args = p.parse_args(argv)
    if args.steps1 < 4 or args.steps2 < 4:
        p.error("--steps1 and --steps2 must be at least 4")
    args.out = str(Path(args.out).expanduser().resolve())
    Path(args.out).mkdir(parents=True, exist_ok=True)
    rows = []
    for seed in args.seeds:
        for v in args.variants:
            summaries = [run_stage(name, cfg, ov, args) for name, cfg, ov in stages(v, seed, args)]
            rows.append(row_of(v, seed, summaries))
            tmp = Path(args.out) / ".ablations.json.tmp"
            tmp.write_text(
                json.dumps(
                    {"steps1": args.steps1, "steps2": args.steps2, "overrides": args.overrides, "rows": rows}, indent=1
                )
            )
            os.replace(tmp, Path(args.out) / "ablations.json")
    table = markdown(rows)
    print("\n" + table)
    if args.markdown:
        tmp = Path(args.markdown).with_suffix(".tmp")
        tmp.write_text(table)
        os.replace(tmp, args.markdown)
    return 0


if __name__ == "__main__":
    sys.exit(main())
