#!/usr/bin/env python
"""Pairs per second of the training data pipeline on its own (no model), per source kind.

    python benchmarks/loader_speed.py [--config cpu-stage1] [--batches 20] [--batch 16] [KEY=VALUE ...]

Builds the training stream of a config exactly as ``nacnet train`` does
(:func:`nacnet.training.data.build_train_dataset` / ``build_train_loader``: sources, mixing,
``max_matches`` subsets, augmentations, collate, in-process as ``train.num_workers: 0``) and
times ``--batches`` batches twice: the first pass (samples generated / read, labels computed,
in-memory caches filled) and a second pass over the same items (the in-memory caches: what a
training run sees after its first epoch). Also times each source alone (weight 1, the others 0).
One torch thread. Prints pairs/s per pass and the machine load.
"""

from __future__ import annotations

import argparse
import copy
import os
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def time_stream(conf, batches: int) -> tuple[float, float]:
    from nacnet.training.data import build_train_dataset, build_train_loader

    ds = build_train_dataset(conf)
    bs = conf["train"]["batch_size"]
    out = []
    for _ in range(2):
        loader = build_train_loader(ds, bs, batches, 0, num_workers=0, seed=conf["seed"])
        t0 = time.perf_counter()
        n = 0
        for b in loader:
            n += len(b["name"])
        out.append(n / (time.perf_counter() - t0))
    return out[0], out[1]


def main(argv=None) -> int:
    import torch

    from nacnet.config import load_config

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", default="cpu-stage1")
    p.add_argument("--batches", type=int, default=20)
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("overrides", nargs="*")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    conf = load_config(args.config, list(args.overrides) + [f"train.batch_size={args.batch}", "train.progress=false"])
    load0 = os.getloadavg()
    rows = [("mix (" + ", ".join(conf["data"]["train"]["sources"]) + ")",) + time_stream(conf, args.batches)]
    for name in conf["data"]["train"]["sources"]:
        c = copy.deepcopy(conf)
        for other, src in c["data"]["train"]["sources"].items():
            src["weight"] = 1.0 if other == name else 0.0
        rows.append((f"{name} alone ({c['data']['train']['sources'][name]['type']})",) + time_stream(c, args.batches))
    load1 = os.getloadavg()
    print(f"config {args.config}, batch {args.batch}, {args.batches} batches, max_matches "
          f"{conf['data']['train']['max_matches']}, augment {conf['data']['train']['augment']}; "
          f"load average before {tuple(round(v, 2) for v in load0)}, after {tuple(round(v, 2) for v in load1)}")
    print("| stream | first pass pairs/s | cached pass pairs/s |\n|---|---|---|")
    for name, a, b in rows:
        print(f"| {name} | {a:.1f} | {b:.1f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
