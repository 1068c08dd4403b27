#!/usr/bin/env python
"""Speed of nacnet vs OpenCV RANSAC / MAGSAC++ on the same matches, in one run.

    python benchmarks/speed.py [--device cpu|cuda] [--out benchmarks/RESULTS.md]

The report replaces the ``## Speed`` section of ``--out`` (between the markers
``<!-- speed:begin -->`` and ``<!-- speed:end -->``; hand-written notes after the end marker
are kept) or, for a file without that section, is inserted before ``## History`` / appended.

Measures milliseconds per pair for N = 500, 1000, 2000, 4000 matches:

- two model sizes: the shipped model (the shipped weights, ``nacnet.load_pretrained()``; if
  none are shipped, its config from ``nacnet/configs/cpu-stage1.yaml`` with random init) and the
  paper size (``NACNet()``: dim 512, 6 residual blocks, 3 NAC blocks; random init: the network's
  time does not depend on the weights, but the end-to-end time does, through the number of
  matches the model passes to the cheirality check);
- per model: network only (the NAC blocks, no solver), network + weighted eight-point (the
  model's forward, one 9x9 eigen-solve per block), and end to end (pixels in, result dicts out:
  validation, normalization, network, DLT, inliers, cheirality pose, degeneracy checks:
  :func:`nacnet.estimate_relative_pose` / ``_batch``), for a single pair and for a batch of
  ``--batch`` pairs (per-pair time = batch time / B);
- OpenCV RANSAC and MAGSAC++ (:func:`nacnet.eval.baselines.estimate`, 1 OpenCV thread, prob
  0.999) on the same pixel matches, at 1000 iterations (the baselines' default) and 100,000
  (the paper's setting for its CPU baselines), without ratio filtering (nacnet's input);
- FLOPs per pair, counted analytically (matmuls: 2 * in * out per match per linear, plus the
  per-pair linears on the set means, plus the 9x9 moment matrices of the DLT) and cross-checked
  with ``torch.utils.flop_counter.FlopCounterMode``; this machine's measured float32 matmul
  throughput (torch, same threads, same run) and the fraction of it the network achieves.

Timing: ``time.perf_counter`` around each call (CUDA synchronized), one untimed warm-up call,
then the median of up to ``--repeats`` calls (fewer for slow cells: about ``--cell-budget``
seconds each, at least 2). Threads: torch's default (``torch.get_num_threads()``). Inputs:
synthetic pixel matches (a random scene seen by two 1024 x 768 cameras, 70 % uniform outliers,
0.5 px noise), seeded. The machine is shared: the load average (``uptime``) before and after the
run is written into the report.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import math
import os
import platform
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

import nacnet.api as api  # noqa: E402
from nacnet.api import estimate_relative_pose, estimate_relative_pose_batch  # noqa: E402
from nacnet.export import NACNetExport  # noqa: E402
from nacnet.models.nacnet import NACNet, default_conf, resolve_precision  # noqa: E402

SIZES = (500, 1000, 2000, 4000)
SHIPPED_FALLBACK = {"dim": 128, "num_res_blocks": 4, "num_nac_blocks": 3}
K = np.array([[900.0, 0.0, 511.5], [0.0, 900.0, 383.5], [0.0, 0.0, 1.0]])


# ----------------------------------------------------------------------------------------------
# setup


def shipped_model(device: torch.device, precision: str = "auto", compile: bool = False) -> tuple[NACNet, str]:
    """The shipped model (trained weights if shipped, else its config at random init) and its source."""
    from nacnet.pretrained import DEFAULT_WEIGHTS, WEIGHTS_DIR, load_pretrained

    if (WEIGHTS_DIR / f"{DEFAULT_WEIGHTS}.pt").exists():
        return (
            load_pretrained(device=device, precision=precision, compile=compile).eval(),
            f"shipped weights {DEFAULT_WEIGHTS} (trained)",
        )
    conf, src = shipped_config()
    m = NACNet(**conf).eval().to(device).set_compile(compile)
    return m.set_precision(resolve_precision(precision, device, m.conf["dim"], m.compiled)), src + ", random init"


def shipped_config() -> tuple[dict[str, int], str]:
    """(dim, num_res_blocks, num_nac_blocks) of the shipped model and where they came from."""
    keys = ("dim", "num_res_blocks", "num_nac_blocks")
    from nacnet.pretrained import DEFAULT_WEIGHTS, WEIGHTS_DIR, read_weights

    w = WEIGHTS_DIR / f"{DEFAULT_WEIGHTS}.pt"
    if w.exists():
        conf = read_weights(w)["model_conf"]
        return {k: int(conf.get(k, default_conf[k])) for k in keys}, f"shipped weights {w.name}"
    cfg = REPO / "nacnet" / "configs" / "cpu-stage1.yaml"
    if cfg.exists():
        import yaml

        model = (yaml.safe_load(cfg.read_text()) or {}).get("model", {})
        if all(k in model for k in keys):
            return {k: int(model[k]) for k in keys}, f"nacnet/configs/{cfg.name} (no shipped weights yet)"
    return dict(SHIPPED_FALLBACK), "built-in fallback (no shipped weights, no config)"


def make_pairs(n: int, count: int, seed: int, outlier_ratio: float = 0.7) -> list[tuple[np.ndarray, np.ndarray]]:
    """``count`` synthetic pairs of ``n`` pixel matches (numpy float32), seeded."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(count):
        ang = np.deg2rad(rng.uniform(5, 20))
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        Kx = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
        R = np.eye(3) + np.sin(ang) * Kx + (1 - np.cos(ang)) * Kx @ Kx
        t = rng.normal(size=3)
        t /= np.linalg.norm(t)
        X = np.column_stack([rng.uniform(-3, 3, n), rng.uniform(-2, 2, n), rng.uniform(5, 12, n)])
        X1 = X @ R.T + t
        k0 = X[:, :2] / X[:, 2:] * 900 + [511.5, 383.5] + 0.5 * rng.normal(size=(n, 2))
        k1 = X1[:, :2] / X1[:, 2:] * 900 + [511.5, 383.5] + 0.5 * rng.normal(size=(n, 2))
        m = rng.random(n) < outlier_ratio
        k1[m] = rng.uniform([0, 0], [1024, 768], (int(m.sum()), 2))
        out.append((k0.astype(np.float32), k1.astype(np.float32)))
    return out


def normalized(pairs: list[tuple[np.ndarray, np.ndarray]], device: torch.device) -> torch.Tensor:
    x = []
    for k0, k1 in pairs:
        x.append(np.concatenate([(k0 - K[:2, 2]) / K[0, 0], (k1 - K[:2, 2]) / K[0, 0]], 1))
    return torch.tensor(np.stack(x), dtype=torch.float32, device=device)


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def timeit(fn: Callable[[], Any], device: torch.device, repeats: int, budget_s: float) -> tuple[float, int]:
    """Median seconds of ``fn`` after one warm-up call; repeats limited to ~``budget_s`` (at least
    one timed call after the warm-up)."""
    sync(device)
    t0 = time.perf_counter()
    fn()
    sync(device)
    first = time.perf_counter() - t0
    n = int(max(1, min(repeats, budget_s / max(first, 1e-6))))
    times = []
    for _ in range(n):
        sync(device)
        t0 = time.perf_counter()
        fn()
        sync(device)
        times.append(time.perf_counter() - t0)
    return statistics.median(times), n


# ----------------------------------------------------------------------------------------------
# FLOPs and matmul throughput


def analytic_flops(conf: dict[str, int], n: int) -> dict[str, float]:
    """Matmul FLOPs of one pair of ``n`` matches (multiply-add = 2 FLOPs)."""
    d, r, b, i = conf["dim"], conf["num_res_blocks"], conf["num_nac_blocks"], 4
    s = i + len(conf.get("side_info", []))  # input set layer width: coordinates + side information
    per_match = 2 * s * d + r * 2 * (2 * d * d) + (2 * d * d + 2 * d * 2) + (2 * d * d + 2 * d * i)
    per_pair = 2 * s * d + r * 2 * (2 * d * d)  # the B linears on the per-pair means
    net = b * (n * per_match + per_pair)
    dlt = b * (2 * 81 * n)  # moment matrix rows^T @ rows per block
    return {"network": float(net), "dlt": float(dlt)}


def side_inputs(model: NACNet, b: int, n: int, device: torch.device) -> dict[str, torch.Tensor]:
    """Side-information tensors ``(b, n)`` for a model that reads them (ratios uniform in
    [0.5, 1], a third mutual; seeded), else {}: their values do not change the timing."""
    names = model.conf.get("side_info", [])
    if not names:
        return {}
    g = torch.Generator().manual_seed(11)
    side = {
        "ratios": (0.5 + 0.5 * torch.rand(b, n, generator=g)).to(device),
        "mutual": (torch.rand(b, n, generator=g) < 0.33).to(device),
    }
    from nacnet.models.nacnet import SIDE_INFO_KEYS

    return {SIDE_INFO_KEYS[k]: side[SIDE_INFO_KEYS[k]] for k in names}


def side_np(side: dict[str, torch.Tensor], i: int | None = None) -> dict[str, Any]:
    """The API's keyword arguments (numpy) of :func:`side_inputs`: pair ``i``, or lists of all."""
    if i is not None:
        return {k: v[i].cpu().numpy() for k, v in side.items()}
    return {k: [r.cpu().numpy() for r in v] for k, v in side.items()}


def counted_flops(model: NACNet, n: int) -> dict[str, float]:
    from torch.utils.flop_counter import FlopCounterMode

    x = normalized(make_pairs(n, 1, seed=5), torch.device("cpu"))
    cpu = model.cpu()
    side = side_inputs(cpu, x.shape[0], x.shape[1], torch.device("cpu"))
    with torch.inference_mode():
        fc = FlopCounterMode(display=False)
        with fc:
            NACNetExport(cpu)(x, *side.values())
        net = fc.get_total_flops()
        fc2 = FlopCounterMode(display=False)
        with fc2:
            cpu({"x": x, **side})
        full = fc2.get_total_flops()
    return {"network": float(net), "forward": float(full)}


def matmul_gflops(device: torch.device, budget_s: float) -> dict[str, float]:
    """float32 torch.mm throughput: a large square product and the network's shape."""
    out = {}
    for name, (m, k, n) in {
        "square 2048": (2048, 2048, 2048),
        "N x d @ d x d (4000 x 128 x 128)": (4000, 128, 128),
        "N x d @ d x d (4000 x 512 x 512)": (4000, 512, 512),
    }.items():
        a = torch.randn(m, k, device=device)
        b = torch.randn(k, n, device=device)
        t, _ = timeit(lambda: torch.mm(a, b), device, 20, budget_s)
        out[name] = 2.0 * m * k * n / t / 1e9
    return out


# ----------------------------------------------------------------------------------------------
# the run


def machine_info(device: torch.device) -> dict[str, str]:
    import cv2

    cpu = platform.processor() or "unknown"
    try:
        lscpu = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=10).stdout
        for line in lscpu.splitlines():
            if line.startswith("Model name:"):
                cpu = line.split(":", 1)[1].strip()
    except (OSError, subprocess.SubprocessError):
        pass
    info = {
        "cpu": f"{cpu}, {os.cpu_count()} logical cores",
        "threads": f"torch {torch.get_num_threads()} (default), OpenCV 1 (baselines protocol)",
        "versions": f"Python {platform.python_version()}, torch {torch.__version__}, OpenCV {cv2.__version__}, "
        f"numpy {np.__version__}",
        "env": ", ".join(
            f"{k}={os.environ[k]}"
            for k in ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
            if k in os.environ
        )
        or "none set",
    }
    if device.type == "cuda":
        info["gpu"] = torch.cuda.get_device_name(device)
    return info


def load_avg() -> str:
    try:
        return " / ".join(f"{v:.2f}" for v in os.getloadavg()) + " (1 / 5 / 15 min)"
    except OSError:
        return "unknown"


def run(args: argparse.Namespace) -> str:
    device = torch.device(args.device)
    from nacnet.eval.baselines import estimate

    started = _dt.datetime.now().strftime("%Y-%m-%d %H:%M:%S")
    load_before = load_avg()
    default_threads = torch.get_num_threads()
    torch.manual_seed(0)
    smodel, ssrc = shipped_model(device, args.precision, args.compile)
    sconf = smodel.conf
    models = {
        f"shipped model (dim {sconf['dim']}, {sconf['num_res_blocks']} res, {sconf['num_nac_blocks']} NAC)": smodel,
        "paper size (dim 512, 6 res, 3 NAC)": NACNet()
        .eval()
        .to(device)
        .set_compile(args.compile)
        .set_precision(resolve_precision(args.precision, device, 512, args.compile)),
    }
    confs = {
        name: {k: m.conf[k] for k in ("dim", "num_res_blocks", "num_nac_blocks", "side_info")}
        for name, m in models.items()
    }
    data = {n: make_pairs(n, args.batch, seed=n) for n in args.sizes}

    tables = []
    for threads in args.threads or [default_threads]:
        torch.set_num_threads(threads)
        gf = matmul_gflops(device, args.cell_budget)
        print(f"[{threads} thread(s)] matmul GFLOP/s: {gf}", flush=True)
        rows: list[dict[str, Any]] = []
        last_single: dict[str, tuple[int, float]] = {}
        for n in args.sizes:
            pairs = data[n]
            k0b = [p[0] for p in pairs]
            k1b = [p[1] for p in pairs]
            x1 = normalized(pairs[:1], device)
            xb = normalized(pairs, device)
            for name, model in models.items():
                wrap = NACNetExport(model)
                s1 = side_inputs(model, 1, n, device)
                sB = side_inputs(model, xb.shape[0], n, device)
                fl = analytic_flops(confs[name], n)
                row: dict[str, Any] = {
                    "model": name,
                    "N": n,
                    "flops": fl["network"] + fl["dlt"],
                    "net_flops": fl["network"],
                    "skipped": [],
                }
                # predicted single-pair seconds from the previous N (linear in N): skip cells that
                # would exceed --max-call (the shared machine can be very slow)
                prev = last_single.get(name)
                pred1 = prev[1] * n / prev[0] if prev else 0.0

                def net(x, side):
                    # as the API's batched path: on the CPU, chunks of pairs of about
                    # nacnet.api.CPU_CHUNK_MATCHES matches (cache-sized), one call elsewhere
                    step = x.shape[0] if device.type != "cpu" else max(1, api.CPU_CHUNK_MATCHES // x.shape[1])
                    with torch.inference_mode():
                        return [
                            wrap(x[i : i + step], *[v[i : i + step] for v in side.values()])
                            for i in range(0, x.shape[0], step)
                        ]

                def fwd(x, side):
                    with torch.inference_mode():
                        return model({"x": x, **side})

                cells = {
                    "net1": (lambda: net(x1, s1), pred1),
                    "fwd1": (lambda: fwd(x1, s1), pred1),
                    "e2e1": (
                        lambda: estimate_relative_pose(pairs[0][0], pairs[0][1], K, K, model=model, **side_np(s1, 0)),
                        pred1,
                    ),
                    "netB": (lambda: net(xb, sB), None),
                    "e2eB": (lambda: estimate_relative_pose_batch(k0b, k1b, K, K, model=model, **side_np(sB)), None),
                }
                reps = []
                for key, (fn, pred) in cells.items():
                    if pred is None:  # batched: B times the measured single pair
                        pred = row.get("e2e1", math.inf) / 1e3 * args.batch
                    if pred > args.max_call:
                        row[key] = math.nan
                        row["skipped"].append(key)
                        continue
                    t, r = timeit(fn, device, args.repeats, args.cell_budget)
                    row[key] = t * 1e3
                    reps.append(r)
                if not math.isnan(row["e2e1"]):
                    last_single[name] = (n, row["e2e1"] / 1e3)
                row["per_pair_netB"] = row["netB"] / args.batch
                row["per_pair_e2eB"] = row["e2eB"] / args.batch
                row["repeats"] = min(reps) if reps else 0
                rows.append(row)
                print(
                    f"[{threads}] N={n} {name}: "
                    + ", ".join(f"{k} {v:.1f}" for k, v in row.items() if isinstance(v, float) and "flops" not in k),
                    flush=True,
                )
            if threads == (args.threads or [default_threads])[0]:
                for method in ("opencv-ransac", "opencv-magsac"):
                    for iters in args.cv_iters:

                        def cv():
                            return estimate(method, pairs[0][0], pairs[0][1], K, K, max_iters=iters)

                        t, reps_cv = timeit(cv, torch.device("cpu"), args.repeats, args.cell_budget)
                        rows.append({"model": f"{method} ({iters} iters)", "N": n, "cv": t * 1e3, "repeats": reps_cv})
                        print(f"N={n} {method} {iters}: {t * 1e3:.1f} ms", flush=True)
        tables.append((threads, gf, rows))
    torch.set_num_threads(default_threads)

    flop_check = {}
    for name, model in models.items():
        counted = counted_flops(model, args.flop_n)
        fl = analytic_flops(confs[name], args.flop_n)
        flop_check[name] = (fl, counted)
        model.to(device)
    load_after = load_avg()
    return report(args, device, started, load_before, load_after, ssrc, confs, tables, flop_check, default_threads)


def confs_dim(confs: dict) -> int:
    """The shipped model's width (the first model of ``confs``)."""
    return int(next(iter(confs.values()))["dim"])


def _ms(v: float) -> str:
    return "skipped" if math.isnan(v) else f"{v:.1f}"


def report(args, device, started, load_before, load_after, ssrc, confs, tables, flop_check, default_threads) -> str:
    info = machine_info(device)
    lines = [
        "Speed of nacnet vs OpenCV RANSAC / MAGSAC++ (same matches, same run), written by `benchmarks/speed.py`.",
        "",
        f"Date: {started}. Command: `python benchmarks/speed.py {' '.join(sys.argv[1:])}`".rstrip() + ".",
        f"Machine: {info['cpu']}; device {device}" + (f" ({info['gpu']})" if "gpu" in info else "") + ".",
        f"Threads: torch default {default_threads}; tables below per torch thread count; OpenCV 1 thread "
        f"(baselines protocol). OpenMP environment: {info['env']}. {info['versions']}.",
        f"Load average (shared machine): before {load_before}, after {load_after}.",
        f"Network precision ({args.precision}): shipped {resolve_precision(args.precision, device, confs_dim(confs), args.compile)}, "
        f"paper size {resolve_precision(args.precision, device, 512, args.compile)}"
        f"{', NAC blocks compiled (torch.compile)' if args.compile else ''} (the `net` columns: "
        "`NACNetExport`, the ONNX graph, always float32 eager). "
        f"Shipped model: {ssrc}. Paper size: random init (no paper-size weights are shipped): the "
        "network's time does not depend on the weights, but a random model marks (nearly) every match an "
        "inlier, so its pose step (cheirality: 4 candidates x a 4x4 eigen-solve per inlier) runs on all N "
        "matches, the worst case; a trained model passes only the matches it predicts inliers.",
        f"Inputs: synthetic pixel matches, 70 % outliers, 0.5 px noise; batch = {args.batch} pairs of equal N. "
        "Times: median of the repeats after one warm-up call (timed repeats in the last column; "
        f"cells predicted to take over {args.max_call:g} s per call are skipped).",
        "",
        "Columns (ms): `net` = the NAC blocks only (no solver); `net+DLT` = the model's forward "
        "(weighted eight-point in every block); `end to end` = `estimate_relative_pose` (pixels in, "
        "result dict out: validation, normalization, network, DLT, inliers, cheirality pose, "
        f"degeneracy checks); `batched` = per pair, batch of {args.batch} (`NACNetExport` / "
        "`estimate_relative_pose_batch`; on the CPU both run the network in chunks of pairs of about "
        f"{api.CPU_CHUNK_MATCHES} matches, as the API does). GFLOP = analytic FLOPs per pair (network "
        "matmuls + DLT moment matrices); `% of matmul` = the network's achieved GFLOP/s (analytic "
        "network FLOPs / time), single pair and batched, over the measured N x d @ d x d matmul "
        "throughput of the same d (same thread count). OpenCV rows: the whole "
        "`nacnet.eval.baselines.estimate` call (findEssentialMat + recoverPose) in the end-to-end column.",
    ]
    mm_key = {128: "N x d @ d x d (4000 x 128 x 128)", 512: "N x d @ d x d (4000 x 512 x 512)"}
    for threads, gf, rows in tables:
        lines += [
            "",
            f"### torch threads: {threads}",
            "",
            "| method | N | GFLOP/pair | net, 1 pair | net+DLT, 1 pair | end to end, 1 pair | net, batched | "
            "end to end, batched | % of matmul, GFLOP/s (net 1 pair / batched) | repeats |",
            "|---|---|---|---|---|---|---|---|---|---|",
        ]
        for r in rows:
            if "cv" in r:
                lines.append(f"| {r['model']} | {r['N']} | - | - | - | {r['cv']:.1f} | - | - | - | {r['repeats']} |")
                continue
            d = confs[r["model"]]["dim"]
            ref = gf.get(mm_key.get(d, ""), gf["square 2048"])
            fracs = []
            for key in ("net1", "per_pair_netB"):
                if math.isnan(r[key]):
                    fracs.append("-")
                else:
                    achieved = r["net_flops"] / (r[key] / 1e3) / 1e9
                    fracs.append(f"{100 * achieved / ref:.0f} % ({achieved:.0f})")
            frac = " / ".join(fracs)
            lines.append(
                f"| nacnet, {r['model']} | {r['N']} | {r['flops'] / 1e9:.2f} | {_ms(r['net1'])} | {_ms(r['fwd1'])} | "
                f"{_ms(r['e2e1'])} | {_ms(r['per_pair_netB'])} | {_ms(r['per_pair_e2eB'])} | {frac} | {r['repeats']} |"
            )
        lines += [
            "",
            f"Measured float32 matmul throughput ({threads} thread(s), torch.mm): "
            + "; ".join(f"{k}: {v:.1f} GFLOP/s" for k, v in gf.items())
            + ".",
        ]
    lines += ["", f"FLOP check at N = {args.flop_n} (analytic vs `torch.utils.flop_counter.FlopCounterMode`):", ""]
    for name, (fl, counted) in flop_check.items():
        lines.append(
            f"- {name}: network {fl['network'] / 1e9:.4f} GFLOP analytic vs {counted['network'] / 1e9:.4f} "
            f"counted; forward with DLT {(fl['network'] + fl['dlt']) / 1e9:.4f} vs "
            f"{counted['forward'] / 1e9:.4f} counted."
        )
    lines += [
        "",
        "Paper (RTX 2080 Ti, YFCC SIFT, N <= 2000, dim 512): 11.12 ms per pair; CPU baselines at 100K "
        "iterations: GC-RANSAC 217 ms, MAGSAC++ 295 ms.",
        "",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--device", default="cpu", help="cpu or cuda (default cpu)")
    p.add_argument(
        "--out",
        default=str(REPO / "benchmarks" / "RESULTS.md"),
        help="Markdown record whose '## Speed' section is (re)written (default benchmarks/RESULTS.md)",
    )
    p.add_argument("--sizes", type=int, nargs="+", default=list(SIZES), help="numbers of matches N")
    p.add_argument("--batch", type=int, default=16, help="pairs per batch (default 16)")
    p.add_argument("--repeats", type=int, default=5, help="timed calls per cell at most (default 5)")
    p.add_argument("--cell-budget", type=float, default=8.0, help="seconds per cell, roughly (default 8)")
    p.add_argument(
        "--max-call",
        type=float,
        default=120.0,
        help="skip cells predicted to take longer than this per call, in s (default 120)",
    )
    p.add_argument("--flop-n", type=int, default=1000, help="N of the FlopCounterMode cross-check (default 1000)")
    p.add_argument(
        "--cv-iters",
        type=int,
        nargs="+",
        default=[1000, 100_000],
        help="OpenCV max iterations to time (default 1000 100000)",
    )
    p.add_argument(
        "--precision",
        choices=("auto", "fp32", "bf16"),
        default="auto",
        help="network precision of both models (default auto: bf16 where supported)",
    )
    p.add_argument("--compile", action="store_true", help="torch.compile the NAC blocks (compile in the warm-up)")
    p.add_argument(
        "--threads",
        type=int,
        nargs="+",
        default=None,
        help="torch thread counts to run, one table each (default: torch's default)",
    )
    args = p.parse_args(argv)
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        print("speed.py: error: --device cuda but CUDA is not available", file=sys.stderr)
        return 2
    text = run(args)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    old = out.read_text() if out.exists() else ""
    new = merge_section(old, text)
    tmp = out.with_name(f".{out.name}.tmp")
    tmp.write_text(new)
    os.replace(tmp, out)
    print(text)
    return 0


BEGIN, END = "<!-- speed:begin -->", "<!-- speed:end -->"


def merge_section(old: str, report_text: str) -> str:
    """``old`` with its ``## Speed`` generated block replaced by ``report_text``.

    The block between :data:`BEGIN` and :data:`END` is replaced; anything after :data:`END`
    (hand-written notes) is kept. Without markers a new ``## Speed`` section is inserted before
    ``## History`` (or appended).
    """
    block = f"{BEGIN}\n{report_text.strip()}\n{END}"
    if BEGIN in old and END in old and old.index(BEGIN) < old.index(END):
        i, j = old.index(BEGIN), old.index(END) + len(END)
        return old[:i] + block + old[j:]
    section = f"## Speed\n\n{block}\n\n"
    k = old.find("\n## History")
    if k >= 0:
        return old[: k + 1] + section + old[k + 1 :]
    return (old.rstrip() + "\n\n" if old.strip() else "") + section


if __name__ == "__main__":
    sys.exit(main())
