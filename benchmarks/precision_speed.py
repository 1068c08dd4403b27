#!/usr/bin/env python
"""nacnet end-to-end ms per pair by precision and compilation, beside OpenCV MAGSAC++ and
PoseLib on the same matches, in one run (issue 10's inference table).

    python benchmarks/precision_speed.py [--sizes 500 1000 2000 4000] [--models shipped paper]
        [--variants fp32 bf16 bf16+compile] [--repeats 5] [--busy] [--threads-compare]

Per model (the shipped weights; the paper size, dim 512 / 6 res / 3 NAC, random init) and N:
the median of ``--repeats`` calls of :func:`nacnet.estimate_relative_pose` (pixels in, result
out) after two warm-up calls (the compile happens there, and its time is printed), for each
variant; the ratio is to fp32 eager of the same model and N in the same run. OpenCV MAGSAC++
(1000 iterations, 1 thread) and PoseLib (its defaults) run on the same pixel matches. Matches:
``benchmarks/speed.py``'s synthetic pairs (70 % outliers, 0.5 px noise), with its seeded side
information (Lowe ratios, mutual flags) for a model that reads them (the shipped one). nacnet's
threads: its default policy (:func:`nacnet.api.inference_threads`).

``--busy`` starts a child process that keeps one core busy (a Python spin loop) for the whole
run; ``--threads-compare`` adds rows with torch's default threads (``NACNET_THREADS=0``) and
with ``OMP_WAIT_POLICY=PASSIVE`` (child processes: the policy must be set before OpenMP starts).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))


def _spin() -> None:  # pragma: no cover - a busy-loop child
    while True:
        pass


def _time(fn, repeats: int) -> tuple[float, float]:
    t0 = time.perf_counter()
    fn()
    first = time.perf_counter() - t0
    fn()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts) * 1e3, first


def run_nacnet(model_name: str, variants: list[str], sizes: list[int], repeats: int) -> dict:
    """All ``variants`` of one model in this process, their calls interleaved (so a change of
    the machine's load hits every variant alike); per variant and N: median ms, first call s."""
    import torch
    from speed import K, make_pairs, side_inputs, side_np

    from nacnet import NACNet, estimate_relative_pose, load_pretrained
    from nacnet.api import inference_threads

    models = {}
    for v in variants:
        precision = "bf16" if v.startswith("bf16") else "fp32"
        if model_name == "shipped":
            models[v] = load_pretrained(device="cpu", precision=precision, compile=v.endswith("+compile"))
        else:
            torch.manual_seed(0)
            models[v] = NACNet().eval().set_precision(precision).set_compile(v.endswith("+compile"))
    out: dict = {v: {} for v in variants}
    for n in sizes:
        k0, k1 = make_pairs(n, 1, seed=n)[0]
        # side information (ratios, mutual flags) for a model that reads it, as speed.py
        side = side_np(side_inputs(next(iter(models.values())), 1, n, torch.device("cpu")), 0)
        times: dict = {v: [] for v in variants}
        for v, m in models.items():  # warm-up (the compile, at the first N)
            t0 = time.perf_counter()
            estimate_relative_pose(k0, k1, K, K, model=m, **side)
            out[v][n] = {"first_s": time.perf_counter() - t0, "threads": inference_threads()}
            estimate_relative_pose(k0, k1, K, K, model=m, **side)
        for _ in range(repeats):
            for v, m in models.items():
                t0 = time.perf_counter()
                estimate_relative_pose(k0, k1, K, K, model=m, **side)
                times[v].append(time.perf_counter() - t0)
        for v in variants:
            out[v][n]["ms"] = statistics.median(times[v]) * 1e3
    return out


def run_classical(sizes: list[int], repeats: int) -> dict:
    from speed import K, make_pairs

    from nacnet.eval.baselines import estimate

    out = {}
    for n in sizes:
        k0, k1 = make_pairs(n, 1, seed=n)[0]
        out[n] = {m: _time(lambda: estimate(m, k0, k1, K, K), repeats)[0] for m in ("opencv-magsac", "poselib")}
    return out


def child_main(spec: str, sizes: list[int], repeats: int) -> None:
    kind, *rest = spec.split(":")
    res = (
        run_classical(sizes, repeats)
        if kind == "classical"
        else run_nacnet(rest[0], rest[1].split(","), sizes, repeats)
    )
    print("RESULT " + json.dumps(res), flush=True)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sizes", type=int, nargs="+", default=[500, 1000, 2000, 4000])
    p.add_argument("--models", nargs="+", default=["shipped", "paper"], choices=["shipped", "paper"])
    p.add_argument("--variants", nargs="+", default=["fp32", "bf16", "bf16+compile"])
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--busy", action="store_true", help="keep one core busy with a spinning child process")
    p.add_argument(
        "--threads-compare",
        action="store_true",
        help="also fp32 / bf16 eager with torch's default threads, and with OMP_WAIT_POLICY=PASSIVE",
    )
    p.add_argument("--json", default=None)
    p.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child:
        child_main(args.child, args.sizes, args.repeats)
        return 0
    spinner = None
    if args.busy:
        spinner = mp.get_context("spawn").Process(target=_spin, daemon=True)
        spinner.start()
    load0 = os.getloadavg()
    jobs = [("classical", "classical", {})]
    for m in args.models:
        jobs.append((f"nacnet:{m}:{','.join(args.variants)}", m, {}))
        if args.threads_compare:
            jobs.append((f"nacnet:{m}:fp32,bf16", f"{m}, torch default threads", {"NACNET_THREADS": "0"}))
            jobs.append(
                (
                    f"nacnet:{m}:fp32,bf16",
                    f"{m}, torch default threads, OMP_WAIT_POLICY=PASSIVE",
                    {"NACNET_THREADS": "0", "OMP_WAIT_POLICY": "PASSIVE"},
                )
            )
    results = {}
    try:
        for spec, label, env in jobs:
            e = {k: v for k, v in os.environ.items() if k not in ("OMP_WAIT_POLICY", "NACNET_THREADS")}
            e.update(env)
            cmd = [
                sys.executable,
                __file__,
                "--child",
                spec,
                "--repeats",
                str(args.repeats),
                "--sizes",
                *map(str, args.sizes),
            ]
            r = subprocess.run(cmd, capture_output=True, text=True, env=e)
            line = [ln for ln in r.stdout.splitlines() if ln.startswith("RESULT ")]
            if r.returncode or not line:
                print(f"{label}: failed: {r.stderr.strip().splitlines()[-3:]}", flush=True)
                continue
            res = json.loads(line[0][7:])
            if label == "classical":
                results[label] = {int(k): v for k, v in res.items()}
            else:
                for v, per_n in res.items():
                    results[f"{label}: {v}"] = {int(k): x for k, x in per_n.items()}
            print(label, json.dumps(res), flush=True)
    finally:
        if spinner is not None:
            spinner.terminate()
    load1 = os.getloadavg()
    print(
        f"\nload average before {tuple(round(v, 2) for v in load0)}, after {tuple(round(v, 2) for v in load1)}"
        f"{'; one core kept busy by a spinning child process' if args.busy else ''}"
    )
    head = "| model, variant | " + " | ".join(f"N={n}: ms (vs fp32 eager)" for n in args.sizes) + " | first call (s) |"
    print(head + "\n|" + "---|" * (len(args.sizes) + 2))
    for label, res in results.items():
        if label == "classical":
            for m in ("opencv-magsac", "poselib"):
                print(f"| {m} | " + " | ".join(f"{res[n][m]:.1f}" for n in args.sizes) + " | - |")
            continue
        base = results.get(label.rsplit(": ", 1)[0].split(",")[0] + ": fp32")
        cells = []
        for n in args.sizes:
            ratio = f" ({base[n]['ms'] / res[n]['ms']:.2f}x)" if base else ""
            cells.append(f"{res[n]['ms']:.1f}{ratio}")
        print(f"| {label} | " + " | ".join(cells) + f" | {res[args.sizes[0]]['first_s']:.1f} |")
    if args.json:
        Path(args.json).write_text(
            json.dumps({"load_before": load0, "load_after": load1, "busy": args.busy, "results": results}, indent=1)
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
