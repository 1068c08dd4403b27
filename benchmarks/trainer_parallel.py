#!/usr/bin/env python
"""How to use both CPU cores for training: the real trainer (``nacnet train``) run for a few
steps as one process with one torch thread, one process with two threads, and two DDP processes
(``torchrun --nproc_per_node=2``) with one thread each, with and without
``OMP_WAIT_POLICY=PASSIVE`` (issue 10, item 3).

    python benchmarks/trainer_parallel.py [--config cpu-campaign] [--steps 60] [--skip 20]
        [--setups 1x1 1x2 2x1] [--wait passive default] [--json OUT.json] [-- key=value ...]

Every run trains the same config from the same seed in a fresh temporary folder (validation
off: ``data.val.sources={}``), with the data pipeline included (prepared matches must already
be cached, as in a campaign). Reported per setup: steady-state pairs/s (global batch over the
wall time between the trainer's log lines, after the first ``--skip`` steps), the wall time of
the whole command (start-up, data loading, compile if any), the peak RSS summed over the whole
process tree (launcher and ranks, sampled every 0.2 s), the ratio to ``1x1`` with the same wait
policy. The machine load before and after
is printed: run it on a quiet machine.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _run(setup: str, wait: str, args: argparse.Namespace) -> dict | None:
    procs, threads = (int(v) for v in setup.split("x"))
    out = Path(tempfile.mkdtemp(prefix=f"nacnet-par-{setup}-"))
    overrides = [
        f"train.steps={args.steps}",
        "train.log_every=5",
        "train.val_every=0",
        "train.checkpoint_every=100000",
        f"train.threads={threads}",
        "train.device=cpu",
        "train.tensorboard=false",
        "train.snapshots=false",
        "data.val.sources={}",
        *args.overrides,
    ]
    if procs == 1:
        cmd = [sys.executable, "-m", "nacnet", "train", "--config", args.config, *overrides, "--out", str(out)]
    else:
        cmd = [
            sys.executable,
            "-m",
            "torch.distributed.run",
            "--standalone",
            f"--nproc_per_node={procs}",
            "-m",
            "nacnet",
            "train",
            "--config",
            args.config,
            *overrides,
            "--out",
            str(out),
        ]
    env = dict(os.environ)
    env.pop("OMP_WAIT_POLICY", None)
    if wait == "passive":
        env["OMP_WAIT_POLICY"] = "PASSIVE"
    env["OMP_NUM_THREADS"] = str(threads)
    t0 = time.perf_counter()
    r, peak_tree_mb = _run_sampling_rss(cmd, env)
    wall = time.perf_counter() - t0
    try:
        if r.returncode:
            print(f"{setup} {wait}: failed (rc {r.returncode}): {r.stderr.strip().splitlines()[-3:]}", flush=True)
            return None
        logs = [json.loads(ln) for ln in (out / "metrics.jsonl").read_text().splitlines() if ln.strip()]
        times = [(e["step"], e["pairs_per_s"]) for e in logs if e.get("type") == "train" and e["step"] > args.skip]
        summary = json.loads((out / "summary.json").read_text())
    finally:
        shutil.rmtree(out, ignore_errors=True)
    if not times:
        print(f"{setup} {wait}: no log lines after step {args.skip}; raise --steps", flush=True)
        return None
    # harmonic mean of the per-interval rates = pairs over time, as the intervals have equal steps
    rate = len(times) / sum(1.0 / max(v, 1e-9) for _, v in times)
    # summed RSS of the whole process tree (launcher and every rank), sampled every 0.2 s: a
    # lower bound of the true peak by at most one sampling interval's growth
    rss = peak_tree_mb
    return {
        "setup": setup,
        "processes": procs,
        "threads": threads,
        "wait": wait,
        "pairs_per_s": rate,
        "wall_s": wall,
        "peak_rss_mb_total": rss,
        "steps": args.steps,
        "world_size": summary["world_size"],
        "batch_size": summary["batch_size"],
        "precision": summary["precision"],
        "compiled": summary["compiled"],
    }


def _tree_rss_mb(root: int) -> float:
    """Summed resident memory (MB) of ``root`` and all its descendants, from ``/proc``."""
    children: dict[int, list[int]] = {}
    rss: dict[int, float] = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            fields = (d / "stat").read_text().rsplit(")", 1)[1].split()
            ppid = int(fields[1])
            rss_pages = int(fields[21])
        except (OSError, IndexError, ValueError):
            continue  # the process ended while being read
        children.setdefault(ppid, []).append(int(d.name))
        rss[int(d.name)] = rss_pages * os.sysconf("SC_PAGE_SIZE") / 2**20
    total, todo = 0.0, [root]
    while todo:
        pid = todo.pop()
        total += rss.get(pid, 0.0)
        todo.extend(children.get(pid, []))
    return total


def _run_sampling_rss(cmd: list[str], env: dict[str, str]) -> tuple[subprocess.CompletedProcess, float]:
    """Run ``cmd`` to completion (output captured) while sampling its process tree's summed RSS."""

    with tempfile.TemporaryFile("w+") as fo, tempfile.TemporaryFile("w+") as fe:
        proc = subprocess.Popen(cmd, stdout=fo, stderr=fe, text=True, env=env, cwd=REPO)
        peak = 0.0
        while proc.poll() is None:
            peak = max(peak, _tree_rss_mb(proc.pid))
            time.sleep(0.2)
        fo.seek(0)
        fe.seek(0)
        return subprocess.CompletedProcess(cmd, proc.returncode, fo.read(), fe.read()), peak


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", default="cpu-campaign", help="training config (default cpu-campaign)")
    p.add_argument("--steps", type=int, default=60, help="steps per run (default 60)")
    p.add_argument("--skip", type=int, default=20, help="steps not counted, warm-up (default 20)")
    p.add_argument(
        "--setups", nargs="+", default=["1x1", "1x2", "2x1"], help="PROCESSESxTHREADS per run (default 1x1 1x2 2x1)"
    )
    p.add_argument(
        "--wait",
        nargs="+",
        default=["passive", "default"],
        choices=["passive", "default"],
        help="OMP_WAIT_POLICY=PASSIVE, or unset (OpenMP's default spin-wait)",
    )
    p.add_argument("--json", default=None, help="also write the rows as JSON")
    p.add_argument("overrides", nargs="*", help="config overrides key=value for every run")
    args = p.parse_args(argv)
    for s in args.setups:
        parts = s.split("x")
        if len(parts) != 2 or not all(v.isdigit() and int(v) > 0 for v in parts):
            p.error(f"--setups: {s!r} is not PROCESSESxTHREADS (e.g. 2x1)")
    if args.skip >= args.steps:
        p.error(f"--skip {args.skip} must be below --steps {args.steps}")
    load_before = os.getloadavg()
    rows = []
    for wait in args.wait:
        for setup in args.setups:
            row = _run(setup, wait, args)
            if row is None:
                continue
            base = next((r for r in rows if r["setup"] == "1x1" and r["wait"] == wait), None)
            row["ratio_vs_1x1"] = row["pairs_per_s"] / base["pairs_per_s"] if base else None
            rows.append(row)
            print(
                f"{setup} wait={wait}: {row['pairs_per_s']:.2f} pairs/s, x{row['ratio_vs_1x1'] or 1:.2f} vs 1x1, "
                f"wall {row['wall_s']:.0f} s, peak RSS {row['peak_rss_mb_total']:.0f} MB",
                flush=True,
            )
    load_after = os.getloadavg()
    print(
        f"\nconfig {args.config} {' '.join(args.overrides)}; {args.steps} steps, first {args.skip} not counted; "
        f"load average before {load_before}, after {load_after}"
    )
    print("| processes x threads | OMP_WAIT_POLICY | pairs/s | vs 1x1 | wall (s) | peak RSS, all processes (MB) |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['processes']} x {r['threads']} | {r['wait']} | {r['pairs_per_s']:.2f} | "
            f"{r['ratio_vs_1x1'] or 1:.2f}x | {r['wall_s']:.0f} | {r['peak_rss_mb_total']:.0f} |"
        )
    if args.json:
        tmp = Path(args.json).with_suffix(".tmp")
        tmp.write_text(
            json.dumps(
                {
                    "load_before": load_before,
                    "load_after": load_after,
                    "config": args.config,
                    "overrides": args.overrides,
                    "rows": rows,
                },
                indent=1,
            )
        )
        os.replace(tmp, args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
