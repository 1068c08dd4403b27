"""The fixed validation pairs of the scene registry (issue 20): classical methods and nacnet, per kind.

    nacnet prepare --from registry datasets --out ~/.cache/nacnet/registry_sets
    python benchmarks/validation_registry.py --sets ~/.cache/nacnet/registry_sets --out out/val20 \
        [--stage ratio|all|nacnet|table]

Stages (each a ``nacnet.eval.benchmark.run_benchmark`` over every validation set, resumable
per pair):
``ratio``: OpenCV RANSAC / LO-RANSAC / MAGSAC++ and PoseLib on ratio-test (0.8) matches (their
default thresholds); ``nacnet``: the shipped default weights on all SIFT-2000 nearest-neighbour
matches (no RANSAC, the lineage's protocol: the weighted eight-point's linear pose); ``modes``: the
same network with the API's default refinement (``nacnet+refine``, issue 28) and the hybrid mode
(``nacnet+poselib``, issue 24); ``all``: the three OpenCV methods on all matches
(PoseLib on all matches is left out: at its default 100,000 iterations it took 15 s a pair on the
loaded 2-core machine, more than every other stage together); ``table``: the per-kind table
(mAP@5 / AUC@5 over the pairs of each kind, from the per-pair records of the runs),
wide-baseline group separately. Without ``--stage``: ratio, nacnet, modes, all, table. ``--partial``
skips validation sets not built yet (for a run started while the registry is still being built;
the final run goes without it, so that a missing set is an error).

The validation sets: ``datasets/validation/validation.json`` (per kind, the scenes; photo scenes
read from ``--sets``, the shared GT sets from ``--shared-data``) and ``--sets/wide_baseline``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

from nacnet.data.registry import WIDE_SET, default_registry, default_shared_data, load_registry

CLASSICAL = ("opencv-ransac", "opencv-lo-ransac", "opencv-magsac", "poselib")
ALL_MATCHES = ("opencv-ransac", "opencv-lo-ransac", "opencv-magsac")


def validation_sets(
    registry: Path, sets_root: Path, shared: Path, partial: bool = False
) -> list[tuple[str, str, Path]]:
    """``(kind, scene, set folder)`` of every validation scene, then the wide-baseline set
    (``partial``: leave out the sets not built yet instead of raising)."""
    scenes = load_registry(registry)
    val = json.loads((registry / "validation" / "validation.json").read_text())
    out = []
    for g in val["groups"]:
        for n in g["scenes"]:
            folder = shared / scenes[n].folder if scenes[n].type == "gt" else sets_root / n
            if not (folder / "pairs.txt").is_file():
                if partial:
                    print(f"not built yet, left out: {folder}")
                    continue
                raise FileNotFoundError(
                    f"{folder}/pairs.txt: build the registry sets first "
                    "(nacnet prepare --from registry datasets --out ...)"
                )
            out.append((g["kind"], n, folder))
    if (sets_root / WIDE_SET / "pairs.txt").is_file() or not partial:
        out.append(("wide baseline (true GT)", WIDE_SET, sets_root / WIDE_SET))
    return out


def run_stage(stage: str, sets: list[tuple[str, str, Path]], out: Path, weights: str | None = None) -> None:
    """Run one stage of the benchmark; ``weights`` (name or path) replaces the shipped default for the
    nacnet stages (``nacnet``, ``modes``)."""
    from nacnet.eval.benchmark import BenchmarkConfig, run_benchmark

    cfg = {
        "ratio": BenchmarkConfig(methods=CLASSICAL),
        "all": BenchmarkConfig(methods=ALL_MATCHES, classical_input="all"),
        "nacnet": BenchmarkConfig(methods=("nacnet",)),
        "modes": BenchmarkConfig(methods=("nacnet+refine", "nacnet+poselib")),
    }[stage]
    if weights is not None:
        cfg = dataclasses.replace(cfg, weights=weights)
    cmd = " ".join([Path(sys.argv[0]).name] + sys.argv[1:]) + f"  (stage {stage})"
    run_benchmark([str(p) for _, _, p in sets], cfg, out_dir=out / stage, command=cmd)


def _map_auc(errs: np.ndarray) -> tuple[float, float]:
    from nacnet.eval.metrics import pose_auc, pose_map

    return pose_map(errs, (5,))["mAP@5"], pose_auc(errs, (5,))["AUC@5"]


def table(sets: list[tuple[str, str, Path]], out: Path) -> str:
    kind_of = {p.name: k for k, _, p in sets}
    errs: dict[tuple[str, str], list[float]] = {}
    for stage in ("ratio", "all", "nacnet", "modes"):
        f = out / stage / "results.json"
        if not f.is_file():
            continue
        res = json.loads(f.read_text())
        for s in res["sets"]:
            kind = kind_of.get(Path(s["path"]).name)
            if kind is None:
                continue
            for v in s["variants"]:
                if not v.get("default", True):
                    continue
                label = v["method"] + (
                    "" if v["method"] == "nacnet" else f" ({'ratio' if stage == 'ratio' else 'all'})"
                )
                for r in v["pairs"]:
                    errs.setdefault((label, kind), []).append(max(float(r["err_R"]), float(r["err_t"])))
    kinds = list(dict.fromkeys(k for k, _, _ in sets))
    labels = list(dict.fromkeys(lab for lab, _ in errs))
    n_of = {k: max((len(errs.get((lab, k), [])) for lab in labels), default=0) for k in kinds}
    main_kinds = [k for k in kinds if not k.startswith("wide")]
    head = (
        "| method | "
        + " | ".join(f"{k} ({n_of[k]})" for k in main_kinds)
        + f" | all kinds ({sum(n_of[k] for k in main_kinds)}) | "
        + " | ".join(f"{k} ({n_of[k]})" for k in kinds if k.startswith("wide"))
        + " |"
    )
    lines = [head, "|" + "---|" * (len(kinds) + 2)]
    for lab in labels:
        cells = []
        for k in main_kinds:
            e = np.array(errs.get((lab, k), []))
            cells.append("-" if len(e) == 0 else "{:.1f} / {:.1f}".format(*(100 * np.array(_map_auc(e)))))
        e = np.concatenate([np.array(errs.get((lab, k), [])) for k in main_kinds])
        cells.append("{:.1f} / {:.1f}".format(*(100 * np.array(_map_auc(e)))) if len(e) else "-")
        for k in kinds:
            if k.startswith("wide"):
                e = np.array(errs.get((lab, k), []))
                cells.append("-" if len(e) == 0 else "{:.1f} / {:.1f}".format(*(100 * np.array(_map_auc(e)))))
        lines.append(f"| {lab} | " + " | ".join(cells) + " |")
    text = "\n".join(lines) + "\n"
    (out / "table.md").write_text(text)
    return text


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sets", type=Path, required=True, help="the registry sets (nacnet prepare --from registry --out)")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--registry", type=Path, default=None)
    ap.add_argument("--shared-data", type=Path, default=None)
    ap.add_argument("--stage", choices=("ratio", "all", "nacnet", "modes", "table"), default=None)
    ap.add_argument(
        "--weights", default=None, help="nacnet weights (name or .pt path) for the nacnet stages; default: shipped"
    )
    ap.add_argument("--partial", action="store_true", help="leave out validation sets not built yet")
    a = ap.parse_args()
    sets = validation_sets(
        a.registry or default_registry(), a.sets.expanduser(), a.shared_data or default_shared_data(), partial=a.partial
    )
    stages = [a.stage] if a.stage else ["ratio", "nacnet", "modes", "all", "table"]
    for st in stages:
        if st == "table":
            print(table(sets, a.out))
        else:
            run_stage(st, sets, a.out, a.weights)


if __name__ == "__main__":
    main()
