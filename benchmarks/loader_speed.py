#!/usr/bin/env python
"""Pairs per second of the training data pipeline on its own (no model), per source kind.

    python benchmarks/loader_speed.py [--config cpu-stage1] [--batches 20] [--batch 16] [KEY=VALUE ...]
    python benchmarks/loader_speed.py --generators-only [--device cuda] [--batches 5] [--batch 32]

Builds the training stream of a config exactly as ``nacnet train`` does
(:func:`nacnet.training.data.build_train_dataset` / ``build_train_loader``: sources, mixing,
``max_matches`` subsets, augmentations, collate, in-process as ``train.num_workers: 0``) and
times ``--batches`` batches twice: the first pass (samples generated / read, labels computed,
in-memory caches filled) and a second pass over the same items (the in-memory caches: what a
training run sees after its first epoch). Also times each source alone (weight 1, the others 0).
One torch thread. Prints pairs/s per pass and the machine load. Pairs of ``generator: torch``
synthetic sources are made as the trainer makes them (:func:`nacnet.training.data.complete_batch`,
on ``--device``).

Then the synthetic generators alone, with the ``SyntheticConfig`` of the config's first synthetic
training source (defaults if none; ``max_matches`` not applied): the NumPy generator
(:class:`nacnet.data.synthetic.SyntheticPairs`, one pair at a time, fresh pairs: what an
uncached step costs) and the batched torch generator
(:func:`nacnet.data.synthetic_torch.generate_batch`, ``--batch`` pairs per call, one warm-up
call untimed) on the CPU and, when available, on CUDA (``--device``; synchronized before the
clock stops). Both include the OTM labels (OTM) and the virtual points, i.e. a complete
training sample. ``--generators-only`` skips the stream timings.
"""

from __future__ import annotations

import argparse
import copy
import os
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def time_stream(conf, batches: int, device: str = "cpu") -> tuple[float, float]:
    import torch

    from nacnet.training.data import DEFERRED, build_train_dataset, build_train_loader, complete_batch, deferred_streams

    ds = build_train_dataset(conf)
    streams = deferred_streams(ds)
    bs = conf["train"]["batch_size"]
    d = conf["data"]["train"]
    out = []
    for _ in range(2):
        loader = build_train_loader(ds, bs, batches, 0, num_workers=0, seed=conf["seed"])
        t0 = time.perf_counter()
        n = 0
        for step, b in enumerate(loader):
            if DEFERRED in b:
                b = complete_batch(b, streams, step, 0, 1, device, d["max_matches"], d["clean_inliers"])
            n += len(b["name"])
        if torch.device(device).type == "cuda":
            torch.cuda.synchronize()
        out.append(n / (time.perf_counter() - t0))
    return out[0], out[1]


def time_generators(syn_conf, batch: int, batches: int, devices: list[str]) -> list[tuple[str, float]]:
    """Pairs/s of the NumPy generator (one pair at a time) and of the torch generator (``batch``
    pairs per call) on each device, labels included."""
    import torch

    from nacnet.data.synthetic import SyntheticPairs
    from nacnet.data.synthetic_torch import generate_batch

    rows = []
    ds = SyntheticPairs(syn_conf, num_pairs=batch * batches, seed=0)
    t0 = time.perf_counter()
    for i in range(len(ds)):
        ds[i]
    rows.append(("numpy (SyntheticPairs, 1 pair per call, CPU)", len(ds) / (time.perf_counter() - t0)))
    for dev in devices:
        generate_batch(batch, syn_conf, seed=0, index=10**6, device=dev)  # warm-up (CUDA context, kernels)
        sync = torch.cuda.synchronize if torch.device(dev).type == "cuda" else (lambda: None)
        sync()
        t0 = time.perf_counter()
        for j in range(batches):
            generate_batch(batch, syn_conf, seed=0, index=j, device=dev)
        sync()
        rows.append(
            (f"torch (generate_batch, {batch} pairs per call, {dev})", batch * batches / (time.perf_counter() - t0))
        )
    return rows


def main(argv=None) -> int:
    import torch

    from nacnet.config import load_config

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", default="cpu-stage1")
    p.add_argument("--batches", type=int, default=20)
    p.add_argument("--batch", type=int, default=16)
    p.add_argument(
        "--device",
        default=None,
        help="device of the torch generator (default: cuda if available, else cpu; the CPU is always timed too)",
    )
    p.add_argument("--generators-only", action="store_true", help="time only the synthetic generators")
    p.add_argument("overrides", nargs="*")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    conf = load_config(args.config, list(args.overrides) + [f"train.batch_size={args.batch}", "train.progress=false"])
    device = args.device or ("cuda" if torch.cuda.is_available() else "cpu")
    load0 = os.getloadavg()
    rows = []
    if not args.generators_only:
        rows.append(
            ("mix (" + ", ".join(conf["data"]["train"]["sources"]) + ")",) + time_stream(conf, args.batches, device)
        )
        for name in conf["data"]["train"]["sources"]:
            c = copy.deepcopy(conf)
            for other, src in c["data"]["train"]["sources"].items():
                src["weight"] = 1.0 if other == name else 0.0
            rows.append(
                (f"{name} alone ({c['data']['train']['sources'][name]['type']})",)
                + time_stream(c, args.batches, device)
            )
    from nacnet.data.synthetic import SyntheticConfig

    syn = [s for s in conf["data"]["train"]["sources"].values() if s["type"] == "synthetic"]
    syn_conf = SyntheticConfig.from_dict(syn[0]["config"] if syn else None)
    gen_rows = time_generators(syn_conf, args.batch, args.batches, sorted({"cpu", device}))
    load1 = os.getloadavg()
    print(
        f"config {args.config}, batch {args.batch}, {args.batches} batches, max_matches "
        f"{conf['data']['train']['max_matches']}, augment {conf['data']['train']['augment']}; "
        f"load average before {tuple(round(v, 2) for v in load0)}, after {tuple(round(v, 2) for v in load1)}"
    )
    if rows:
        print("| stream | first pass pairs/s | cached pass pairs/s |\n|---|---|---|")
        for name, a, b in rows:
            print(f"| {name} | {a:.1f} | {b:.1f} |")
    print(f"\nsynthetic generators alone (num_matches {list(syn_conf.num_matches)}, labels included)")
    print("| generator | pairs/s |\n|---|---|")
    for name, v in gen_rows:
        print(f"| {name} | {v:.1f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
