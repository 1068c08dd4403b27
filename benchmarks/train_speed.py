#!/usr/bin/env python
"""Training throughput of NACNet by model size, matches per pair, precision and compilation.

    python benchmarks/train_speed.py [--dims 128 256 512] [--matches 512 1000] [--batch 8]
        [--variants fp32 bf16 bf16+compile] [--procs 1 2] [--steps 3] [--threads 1] [--json OUT.json]

Each cell (dim, matches, variant) runs in its own child process (so its peak memory is its
own): the model (dim 128: 4 residual blocks, as the CPU configs; 256 and 512: 6, as the paper),
3 NAC blocks, Adam, the stage-1 loss on all blocks (classification + model loss), a fixed batch
of ``--batch`` pairs of random matches with a padding mask (the network's time does not depend
on the data). Two untimed warm-up steps (the second one after the compile), then the median of
``--steps`` timed steps. Printed per cell: s/step, pairs/s, the ratio to fp32 eager of the same
(dim, matches) in the same run, the first step (compile included), peak RSS. The machine load
(``os.getloadavg``) before and after is printed with the table.

``--procs 2`` adds cells with two DistributedDataParallel processes (``gloo``, ``--threads``
torch threads each) sharing the same global batch (``--batch / 2`` pairs per process), as
``torchrun --nproc_per_node=2 -m nacnet train`` runs; s/step is rank 0's median (the gradient
all-reduce makes the ranks wait for each other) and the peak RSS is the sum of both processes.
The ratio column is always to fp32 eager with one process.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def child(dim: int, n: int, batch: int, variant: str, steps: int, threads: int) -> dict:
    import resource

    import torch
    import torch.distributed as dist

    from nacnet import NACNet
    from nacnet.losses import NACNetLoss

    torch.set_num_threads(threads)
    torch.manual_seed(0)
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    if world > 1:
        dist.init_process_group("gloo", rank=rank, world_size=world)
    precision = "bf16" if variant.startswith("bf16") else "fp32"
    net = NACNet(dim=dim, num_res_blocks=4 if dim <= 128 else 6, num_nac_blocks=3).set_precision(precision)
    if variant.endswith("+compile"):
        net.set_compile(True)
    model = torch.nn.parallel.DistributedDataParallel(net) if world > 1 else net
    opt = torch.optim.Adam(model.parameters(), 1e-4)
    global_batch, batch = batch, batch // world
    g = torch.Generator().manual_seed(1 + rank)
    x = torch.rand(batch, n, 4, generator=g) - 0.5
    mask = torch.ones(batch, n, dtype=torch.bool)
    mask[1::2, int(0.8 * n) :] = False  # half the pairs padded (20 %)
    labels = torch.rand(batch, n, generator=g) < 0.3
    E = torch.randn(batch, 3, 3, generator=g)
    E = E / E.flatten(1).norm(dim=1)[:, None, None]
    data = {"x": x, "mask": mask, "labels": labels, "E": E, "x_clean": x}
    loss_fn = NACNetLoss(blocks="all")

    def step() -> float:
        out = model(data)
        loss = loss_fn(out, data)["total"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        return float(loss.detach())

    t0 = time.perf_counter()
    step()
    first = time.perf_counter() - t0
    step()
    times = []
    for _ in range(steps):
        t0 = time.perf_counter()
        step()
        times.append(time.perf_counter() - t0)
    s = statistics.median(times)
    rss = torch.tensor([resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0], dtype=torch.float64)
    if world > 1:
        dist.all_reduce(rss)  # the processes' peaks, summed
        dist.destroy_process_group()
    return {
        "dim": dim,
        "matches": n,
        "batch": global_batch,
        "variant": variant,
        "threads": threads,
        "procs": world,
        "s_per_step": s,
        "pairs_per_s": global_batch / s,
        "first_step_s": first,
        "times": times,
        "compiled": net.compiled,
        "peak_rss_mib": float(rss[0]),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--dims", type=int, nargs="+", default=[128, 256, 512])
    p.add_argument("--matches", type=int, nargs="+", default=[512, 1000])
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--variants", nargs="+", default=["fp32", "bf16", "bf16+compile"])
    p.add_argument(
        "--procs",
        type=int,
        nargs="+",
        default=[1],
        choices=[1, 2],
        help="processes per cell: 1, and/or 2 DDP processes on the same global batch",
    )
    p.add_argument("--steps", type=int, default=3)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--json", default=None, help="also write the rows as JSON")
    p.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child:
        d, n, v = args.child.split(",")
        print("RESULT " + json.dumps(child(int(d), int(n), args.batch, v, args.steps, args.threads)), flush=True)
        return 0
    if args.batch % max(args.procs):
        p.error(f"--batch {args.batch} must be divisible by the number of processes {max(args.procs)}")
    load_before = os.getloadavg()
    rows = []
    for d in args.dims:
        for n in args.matches:
            for v in args.variants:
                for procs in args.procs:
                    row = _run_cell(d, n, v, procs, args)
                    if row is None:
                        continue
                    base = next(
                        (
                            x
                            for x in rows
                            if x["dim"] == d and x["matches"] == n and x["variant"] == "fp32" and x["procs"] == 1
                        ),
                        None,
                    )
                    row["ratio_vs_fp32_eager"] = base["s_per_step"] / row["s_per_step"] if base else None
                    rows.append(row)
                    print(
                        f"d={d} N={n} {v} x{procs} proc: {row['s_per_step']:.3f} s/step, {row['pairs_per_s']:.2f} "
                        f"pairs/s, x{row['ratio_vs_fp32_eager'] or 1:.2f} vs fp32 eager 1 proc, first step "
                        f"{row['first_step_s']:.1f} s, peak RSS {row['peak_rss_mib']:.0f} MiB",
                        flush=True,
                    )
    load_after = os.getloadavg()
    print(
        f"\nload average before {load_before}, after {load_after}; threads per process {args.threads}; "
        f"global batch {args.batch}"
    )
    print(
        "| dim | matches | variant | processes | s/step | pairs/s | vs fp32 eager, 1 process | first step (s) "
        "| peak RSS (MiB) |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['dim']} | {r['matches']} | {r['variant']} | {r['procs']} | {r['s_per_step']:.3f} | "
            f"{r['pairs_per_s']:.2f} | {r['ratio_vs_fp32_eager'] or 1:.2f}x | {r['first_step_s']:.1f} | "
            f"{r['peak_rss_mib']:.0f} |"
        )
    if args.json:
        tmp = Path(args.json).with_suffix(".tmp")
        tmp.write_text(json.dumps({"load_before": load_before, "load_after": load_after, "rows": rows}, indent=1))
        os.replace(tmp, args.json)
    return 0


def _run_cell(d: int, n: int, v: str, procs: int, args: argparse.Namespace) -> dict | None:
    """One cell in ``procs`` child processes (a DDP group when 2); rank 0's result, or None."""
    import socket

    cmd = [
        sys.executable,
        __file__,
        "--child",
        f"{d},{n},{v}",
        "--batch",
        str(args.batch),
        "--steps",
        str(args.steps),
        "--threads",
        str(args.threads),
    ]
    with socket.socket() as s:  # a free port for the rendezvous
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    children = []
    for rank in range(procs):
        env = dict(os.environ)
        if procs > 1:
            env.update(
                RANK=str(rank),
                WORLD_SIZE=str(procs),
                LOCAL_RANK=str(rank),
                MASTER_ADDR="127.0.0.1",
                MASTER_PORT=str(port),
            )
        children.append(subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env))
    outs = [c.communicate() for c in children]
    line = [ln for ln in outs[0][0].splitlines() if ln.startswith("RESULT ")]
    if any(c.returncode for c in children) or not line:
        err = next((o[1] for c, o in zip(children, outs) if c.returncode), outs[0][1])
        print(f"d={d} N={n} {v} x{procs} proc: failed: {err.strip().splitlines()[-1:]}", flush=True)
        return None
    return json.loads(line[0][7:])


if __name__ == "__main__":
    sys.exit(main())
