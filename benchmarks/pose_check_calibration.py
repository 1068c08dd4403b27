"""Measure the pseudo-GT check of ``nacnet prepare --from photos`` on sets with true GT.

For every pair of the given set folders (``pairs.txt`` with GT poses): ratio-test SIFT-4000
matches, PoseLib 5-point LO-RANSAC (:mod:`nacnet.data.pose_check`), then the agreement numbers
(err_R, err_t vs the estimate, support ratio) of (a) the true GT pose and (b) wrong poses near
it: ``--wrong`` perturbations per pair in each of two magnitude bands (R off 1-3 deg and t off
2-5 deg; R off 3-10 deg and t off 5-20 deg, the shared sets' null test). Writes one JSON record
per pair and prints, for a grid of rules, the share of true-GT pairs kept and of wrong poses
kept. Example::

    nice -n 10 .venv/bin/python benchmarks/pose_check_calibration.py ../shared/data \\
        --json ~/.cache/nacnet/benchmarks/pose_check_calibration.json

(at most ``--max-pairs-per-set`` pairs per set, evenly spaced over its pairs.txt, default 60).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from tqdm import tqdm

from nacnet.data.image_pairs import list_sets, read_pairs_file
from nacnet.data.pose_check import CheckRule, compare, estimate_pose, passes, perturb, ratio_matches

BANDS = {"small": ((1.0, 3.0), (2.0, 5.0)), "null": ((3.0, 10.0), (5.0, 20.0))}


def measure(root: str, wrong: int, seed: int, cache_dir: str | None, max_pairs: int | None) -> list[dict]:
    rng = np.random.default_rng(seed)
    records = []
    for folder in list_sets(root):
        pairs = read_pairs_file(folder / "pairs.txt", image_root=folder)
        if max_pairs is not None and len(pairs) > max_pairs:  # evenly spaced over the file
            pairs = [pairs[i] for i in np.linspace(0, len(pairs) - 1, max_pairs).round().astype(int)]
        for p in tqdm(pairs, desc=folder.name):
            k0, k1 = ratio_matches(p.path0, p.path1, cache_dir=cache_dir)
            est = estimate_pose(k0, k1, p.K0, p.K1)
            rec = {
                "set": folder.name,
                "pair": [p.path0.name, p.path1.name],
                "gt": compare(p.R, p.t, est, k0, k1, p.K0, p.K1),
            }
            for band, (rd, td) in BANDS.items():
                rec[band] = [compare(*perturb(p.R, p.t, rng, rd, td), est, k0, k1, p.K0, p.K1) for _ in range(wrong)]
            records.append(rec)
    return records


def table(records: list[dict]) -> str:
    lines = [
        "| rule | true GT kept | wrong kept (R 1-3, t 2-5 deg) | wrong kept (R 3-10, t 5-20 deg) |",
        "|---|---|---|---|",
    ]
    for ratio in (0.5, 0.7, 0.8, 0.9, 0.95):
        for max_R in (1.0, 2.0, 3.0, 5.0, None):
            for max_t in (None, 10.0, 20.0):
                rule = CheckRule(min_support_ratio=ratio, max_err_R=max_R, max_err_t=max_t)
                gt = np.mean([passes(r["gt"], rule)[0] for r in records])
                cells = [f"{100 * gt:.1f}%"]
                for band in BANDS:
                    w = [passes(c, rule)[0] for r in records for c in r[band]]
                    cells.append(f"{100 * np.mean(w):.2f}%")
                lines.append(f"| {rule.describe()} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def per_set(records: list[dict], rule: CheckRule) -> str:
    lines = [
        "| set | pairs | true GT kept | median err_R / err_t of PoseLib vs GT (deg) | median support ratio | "
        "wrong kept (small) | wrong kept (null) |",
        "|---|---|---|---|---|---|---|",
    ]
    for name in sorted({r["set"] for r in records}):
        rs = [r for r in records if r["set"] == name]
        ok = [passes(r["gt"], rule)[0] for r in rs]
        eR = [r["gt"]["err_R"] for r in rs if r["gt"]["err_R"] is not None]
        et = [r["gt"]["err_t"] for r in rs if r["gt"]["err_t"] is not None]
        sr = [r["gt"]["support_ratio"] for r in rs if r["gt"]["support_ratio"] is not None]
        ws = {b: np.mean([passes(c, rule)[0] for r in rs for c in r[b]]) for b in BANDS}
        lines.append(
            f"| {name} | {len(rs)} | {100 * np.mean(ok):.1f}% | {np.median(eR):.2f} / {np.median(et):.2f} | "
            f"{np.median(sr):.3f} | {100 * ws['small']:.2f}% | {100 * ws['null']:.2f}% |"
        )
    return "\n".join(lines)


def support_quantiles(records: list[dict]) -> str:
    gt = np.array([r["gt"]["support_ratio"] for r in records if r["gt"]["support_ratio"] is not None])
    out = [
        f"true GT support ratio: 1 / 5 / 10 / 50 % quantiles {np.round(np.percentile(gt, [1, 5, 10, 50]), 3).tolist()}"
    ]
    for band in BANDS:
        w = np.array([c["support_ratio"] for r in records for c in r[band] if c["support_ratio"] is not None])
        out.append(
            f"wrong poses ({band}, {len(w)}): support ratio median {np.median(w):.3f}, 99 % {np.percentile(w, 99):.3f}, "
            f"max {w.max():.3f}"
        )
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("root", help="folder of set folders with pairs.txt (e.g. ../shared/data)")
    ap.add_argument("--json", required=True, help="per-pair records (reused if present)")
    ap.add_argument("--wrong", type=int, default=10, help="wrong poses per pair and band (default 10)")
    ap.add_argument("--max-pairs-per-set", type=int, default=60, help="evenly spaced pairs per set (default 60)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--cache-dir", default=None)
    args = ap.parse_args(argv)
    path = Path(args.json).expanduser()
    if path.is_file():
        records = json.loads(path.read_text())
    else:
        records = measure(args.root, args.wrong, args.seed, args.cache_dir, args.max_pairs_per_set)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(records))
    print(table(records))
    print()
    print(per_set(records, CheckRule()))
    print()
    print(support_quantiles(records))
    return 0


if __name__ == "__main__":
    sys.exit(main())
