#!/usr/bin/env python
"""nacnet's inference speed, beside the classical estimators on the same matches: one script, four
subcommands. Imports the installed ``nacnet`` package.

    python benchmarks/inference_speed.py [real] [--sizes 500 1000 2000 4000] [--pairs 4] [--repeats 5]
        [--models shipped paper] [--precisions fp32 bf16] [--softplus fast aten] [--aten-models shipped paper] [--compile] [--threads 1]
        [--data ../shared/data] [--json FILE] [--md FILE]
    python benchmarks/inference_speed.py [real] --check-poses [--data ../shared/data] [--json FILE]
    python benchmarks/inference_speed.py [real] --op-profile [--sizes 2000] [--precisions fp32 bf16]
        [--softplus fast aten] [--repeats 5] [--md FILE]
    python benchmarks/inference_speed.py synthetic [--device cpu|cuda] [--out benchmarks/RESULTS.md]
        [--sizes 500 1000 2000 4000] [--batch 16] [--threads 2 1] [--precision auto] [--compile] ...
    python benchmarks/inference_speed.py precision [--sizes 500 1000 2000 4000] [--models shipped paper]
        [--variants fp32 bf16 bf16+compile] [--repeats 5] [--busy] [--threads-compare] [--json FILE]
    python benchmarks/inference_speed.py record OUT_DIR

``real`` (the default when no subcommand is given; issue 25): ms per pair and pairs/s on real
validation matches against the CPU's FLOP floor, the eight-point floor and the classical
estimators, with the per-stage profile; ``--op-profile`` and ``--check-poses`` (below).
``synthetic`` (issue 10; formerly ``benchmarks/speed.py``): ms per pair on synthetic matches, by
model size, network only / with the eight-point / end to end, single pair and batched, with FLOPs
and the matmul throughput; (re)writes the ``## Speed`` section of ``--out``. ``precision``
(issue 10; formerly ``benchmarks/precision_speed.py``): end to end by precision and compilation,
each model in its own child process, optionally with one core kept busy or by thread policy.
``record`` (issue 10; formerly ``benchmarks/speed_record.sh``): the speed record in one go, the
inference runs of ``precision`` and the training-speed scripts, into ``OUT_DIR``.

real
----

Matches: SIFT-N nearest neighbours, unfiltered (``nacnet.data.image_pairs.ImagePairDataset`` with
``max_keypoints=N``, cached on disk), of the first ``--pairs`` pairs of each validation scene
(strecha_castlep30, middlebury_dino, sceaux_castle, bundler_kermit), so N is the keypoint budget
(a pair has at most N matches; the tables give the mean).

Methods, each called on every pair in every repeat, interleaved (a change of the shared machine's
load hits all alike):

- nacnet end to end (:func:`nacnet.estimate_relative_pose`: pixels in, result dict out) for each
  model (``shipped``: the shipped weights; ``paper``: ``NACNet()``, dim 512 / 6 residual blocks /
  3 NAC blocks, the paper's Sec. 4.6 "Architecture details", random init, seeded: its network time does not depend on the
  weights) x precision x eager / ``torch.compile`` (``--compile``; the compile happens in the
  warm-up call, its time is reported); ``--softplus aten`` adds each model with
  ``torch.nn.functional.softplus`` patched in for :func:`nacnet.models.nacnet.softplus` (ATen's
  CPU kernel: the code before issue 25, label suffix ``[F.softplus]``) beside the fast one; per
  call the stages of :mod:`nacnet.timing` are recorded;
- OpenCV MAGSAC++ on all matches and on the ratio-test matches (< 0.8), OpenCV LO-RANSAC
  (USAC_DEFAULT) and PoseLib on the ratio-test matches (:func:`nacnet.eval.baselines.estimate`,
  default thresholds, 1000 iterations for OpenCV, 1 OpenCV thread; the ratio filter is inside the
  timed call);
- the eight-point floor: one :func:`nacnet.geometry.weighted_eight_point` (float64 9 x 9
  ``eigh``) on the pair's normalized matches with unit weights, the least any eight-point-based
  method (nacnet included, which runs it once per NAC block) spends per pair;
- the FLOP floor: one ``(N, d) @ (d, d)`` product at each precision (float32 ``torch.mm``; bf16
  ``F.linear`` on bf16 tensors), timed in the same loop (the best of 3 back-to-back calls, then
  the median over the loop); floor = the model's analytic network FLOPs
  / that product's FLOP rate. Ratios: network time (stage ``network``, exclusive of the
  eight-point) and end-to-end time over the floor of the same precision, and over the best
  precision's floor.

``--op-profile``: ``torch.profiler``'s self CPU time per operator of the shipped model's forward
(on the first validation pair), fast softplus and / or ``F.softplus``, per precision.

``--check-poses``: every validation pair (SIFT-2000): E, R, t, inliers and success of the
shipped model (fp32, the "auto" precision and bf16) with :func:`nacnet.models.nacnet.softplus`
against the same model with ``torch.nn.functional.softplus`` patched in, in one process; beside
it the same comparison for a correctly rounded softplus (float64, rounded once), which shows how
far a one-rounding change of the activation alone moves the float32 network's poses.

Timing: ``time.perf_counter`` per call, median over pairs x repeats, after one warm-up call per
method and N. Threads: ``--threads`` for torch (``torch.set_num_threads`` and
``NACNET_THREADS``) and 1 for OpenCV. The load average is printed before and after.

synthetic
---------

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

precision
---------

Per model (the shipped weights; the paper size, dim 512 / 6 res / 3 NAC, random init) and N:
the median of ``--repeats`` calls of :func:`nacnet.estimate_relative_pose` (pixels in, result
out) after two warm-up calls (the compile happens there, and its time is printed), for each
variant; the ratio is to fp32 eager of the same model and N in the same run. OpenCV MAGSAC++
(1000 iterations, 1 thread) and PoseLib (its defaults) run on the same pixel matches. Matches:
``synthetic``'s pairs (70 % outliers, 0.5 px noise), with its seeded side information (Lowe
ratios, mutual flags) for a model that reads them (the shipped one). nacnet's threads: its
default policy (:func:`nacnet.api.inference_threads`).

``--busy`` starts a child process that keeps one core busy (a Python spin loop) for the whole
run; ``--threads-compare`` adds rows with torch's default threads (``NACNET_THREADS=0``) and
with ``OMP_WAIT_POLICY=PASSIVE`` (child processes: the policy must be set before OpenMP starts).

record
------

On a quiet machine (nothing else running), writes ``OUT_DIR/*.json`` and ``OUT_DIR/*.log`` (the
tables are printed at the end of each log):

- ``inference.json``: end-to-end ms per pair, shipped + paper-size model, N 500-4000,
  fp32 / bf16 / bf16+compile, beside OpenCV MAGSAC++ and PoseLib (``precision``);
- ``threads_idle.json``: shipped model, N 2000: nacnet's 1-thread default vs torch's default
  threads (with and without ``OMP_WAIT_POLICY=PASSIVE``), idle machine;
- ``threads_busy.json``: the same with one core kept busy by a spinning process;
- ``train.json``: training pairs/s and peak memory, d 128 / 256 / 512 x 512 / 1000 matches,
  fp32 / bf16 / bf16+compile, 1 process and 2 DDP processes (``benchmarks/train_speed.py``);
- ``trainer.json``: the real trainer (cpu-campaign config, side info, bf16) as 1x1, 1x2 threads
  and 2x1 DDP processes, with and without ``OMP_WAIT_POLICY=PASSIVE``
  (``benchmarks/trainer_parallel.py``);
- ``loader.log``: the training data stream's pairs/s (``benchmarks/loader_speed.py``).

torch.compile's caches (``/tmp/torchinductor_$USER``) make a second run's compile much shorter:
the "first call / first step" columns of a run with warm caches state that, not a cold compile.
The steps run with ``$PYTHON`` (default: this interpreter), from the repository root.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import math
import multiprocessing as mp
import os
import platform
import shlex
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
import yaml
from torch.nn import functional as F
from torch.profiler import ProfilerActivity, profile
from torch.utils.flop_counter import FlopCounterMode

import nacnet
import nacnet.api as api
import nacnet.models.nacnet as nm
from nacnet import NACNet, estimate_relative_pose, estimate_relative_pose_batch, load_pretrained
from nacnet.api import inference_threads
from nacnet.data.image_pairs import ImagePairDataset
from nacnet.eval.baselines import estimate as classical
from nacnet.eval.baselines import ratio_filter
from nacnet.export import NACNetExport
from nacnet.geometry import weighted_eight_point
from nacnet.io import atomic_write_text
from nacnet.models.nacnet import SIDE_INFO_KEYS, default_conf, resolve_precision
from nacnet.pretrained import DEFAULT_WEIGHTS, WEIGHTS_DIR, read_weights
from nacnet.timing import record

REPO = Path(__file__).resolve().parents[1]


VAL_SCENES = ("strecha_castlep30", "middlebury_dino", "sceaux_castle", "bundler_kermit")
CPU_FLAGS = ("avx2", "avx512f", "avx512_bf16", "avx512_vnni", "amx_tile", "amx_bf16", "amx_int8")
CLASSICAL = {  # label -> (method, ratio-filtered input)
    "OpenCV MAGSAC++, all matches": ("opencv-magsac", False),
    "OpenCV MAGSAC++, ratio < 0.8": ("opencv-magsac", True),
    "OpenCV LO-RANSAC, ratio < 0.8": ("opencv-lo-ransac", True),
    "PoseLib, ratio < 0.8": ("poselib", True),
}
ATEN_SUFFIX = "[F.softplus]"
EIGHT_POINT = "floor: one weighted eight-point (float64), all matches"


# ----------------------------------------------------------------------------------------------
# machine


def cpu_info() -> dict[str, Any]:
    """CPU model name and the SIMD / matrix flags that matter here (``/proc/cpuinfo``)."""
    name, flags = platform.processor() or "unknown", set()
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
            for line in f:
                if line.startswith("model name") and name in ("unknown", "x86_64", ""):
                    name = line.split(":", 1)[1].strip()
                elif line.startswith("flags"):
                    flags = set(line.split(":", 1)[1].split())
                    break
    except OSError:
        pass
    return {
        "model": name,
        "logical_cores": os.cpu_count(),
        "flags": [f for f in CPU_FLAGS if f in flags],
        "torch_cpu_capability": torch.backends.cpu.get_cpu_capability(),
    }


def uptime() -> str:
    try:
        return subprocess.run(["uptime"], check=False, capture_output=True, text=True, timeout=5).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "load average: " + ", ".join(f"{v:.2f}" for v in os.getloadavg())


# ----------------------------------------------------------------------------------------------
# real: data and models


def load_pairs(data: Path, n: int, per_scene: int) -> list[dict[str, Any]]:
    """The first ``per_scene`` pairs of each validation scene, SIFT-``n`` matches, as numpy."""
    out = []
    for scene in VAL_SCENES:
        ds = ImagePairDataset(data / scene, max_keypoints=n)
        for i in range(min(per_scene, len(ds))):
            s = ds[i]
            out.append(
                {
                    k: (s[k].numpy() if torch.is_tensor(s[k]) else s[k])
                    for k in ("name", "kpts0", "kpts1", "K0", "K1", "ratios", "mutual")
                }
            )
    return out


def normalized(p: dict[str, Any]) -> torch.Tensor:
    """``(N, 4)`` float32 normalized matches ``(p, q, p~, q~)`` of a pair (``K^-1`` applied)."""
    cols = []
    for k, K in (("kpts0", "K0"), ("kpts1", "K1")):
        h = np.concatenate([p[k], np.ones((len(p[k]), 1))], 1) @ np.linalg.inv(p[K]).T
        cols.append(h[:, :2] / h[:, 2:])
    return torch.from_numpy(np.concatenate(cols, 1)).float()


def make_model(name: str, precision: str, compiled: bool) -> NACNet:
    if name == "shipped":
        return load_pretrained(device="cpu", precision=precision, compile=compiled)
    torch.manual_seed(0)
    return NACNet().eval().set_precision(precision).set_compile(compiled)


def network_flops(conf: dict[str, Any], n: int) -> float:
    """Matmul FLOPs of the NAC blocks on one pair of ``n`` matches (multiply-add = 2 FLOPs):
    per block the input set layer, the residual set layers, the two heads, and the per-pair
    linears on the set means."""
    d, r, b = int(conf["dim"]), int(conf["num_res_blocks"]), int(conf["num_nac_blocks"])
    i, s = int(conf["input_dim"]), int(conf["input_dim"]) + len(conf.get("side_info", []))
    per_match = 2 * s * d + r * 2 * (2 * d * d) + (2 * d * d + 2 * d * 2) + (2 * d * d + 2 * d * i)
    per_pair = 2 * s * d + r * 2 * (2 * d * d)
    return float(b * (n * per_match + per_pair))


def _median(v: list[float]) -> float:
    return statistics.median(v) if v else float("nan")


# ----------------------------------------------------------------------------------------------
# real: the timing run


def run_speed(args: argparse.Namespace) -> dict[str, Any]:
    variants = [
        (m, p, c) for m in args.models for p in args.precisions for c in ([False, True] if args.compile else [False])
    ]
    models = {f"{m} {p}{' compiled' if c else ''}": make_model(m, p, c) for m, p, c in variants}
    if "aten" in args.softplus:  # the same model objects, F.softplus patched in per call
        models.update(
            {
                f"{k} {ATEN_SUFFIX}": v
                for k, v in list(models.items())
                if "compiled" not in k and k.split()[0] in args.aten_models
            }
        )
        if "fast" not in args.softplus:
            models = {k: v for k, v in models.items() if k.endswith("[F.softplus]")}
    confs = {k: v.conf for k, v in models.items()}
    result: dict[str, Any] = {"sizes": {}, "compile_s": {}}
    for n in args.sizes:
        pairs = load_pairs(Path(args.data), n, args.pairs)
        n_mean = float(np.mean([len(p["kpts0"]) for p in pairs]))
        calls: dict[str, Callable[[dict[str, Any]], Any]] = {}
        for label, model in models.items():

            def nac(p, model=model, aten=label.endswith(ATEN_SUFFIX)):  # noqa: B008 (bound per label)
                fast = nm.softplus
                if aten:
                    nm.softplus = F.softplus
                try:
                    return estimate_relative_pose(
                        p["kpts0"], p["kpts1"], p["K0"], p["K1"], model=model, ratios=p["ratios"], mutual=p["mutual"]
                    )
                finally:
                    nm.softplus = fast

            calls[label] = nac
        for label, (method, filt) in CLASSICAL.items():

            def cv(p, method=method, filt=filt):
                keep = ratio_filter(p["ratios"]) if filt else slice(None)
                return classical(method, p["kpts0"][keep], p["kpts1"][keep], p["K0"], p["K1"])

            calls[label] = cv
        xn = {id(p): normalized(p) for p in pairs}
        calls[EIGHT_POINT] = lambda p, xn=xn: weighted_eight_point(xn[id(p)], torch.ones(len(xn[id(p)])))
        mm: dict[str, Callable[[], Any]] = {}
        for d in sorted({int(c["dim"]) for c in confs.values()}):
            a, w = torch.randn(int(n_mean), d), torch.randn(d, d)
            ab, wb = a.bfloat16(), w.bfloat16()
            mm[f"fp32 {d}"] = lambda a=a, w=w: torch.mm(a, w)
            mm[f"bf16 {d}"] = lambda ab=ab, wb=wb: F.linear(ab, wb)
        times: dict[str, list[float]] = {k: [] for k in [*calls, *mm]}
        stages: dict[str, dict[str, list[float]]] = {k: {} for k in models}
        with torch.inference_mode():
            for label, fn in calls.items():  # warm-up (and the compile, at the first N)
                t0 = time.perf_counter()
                fn(pairs[0])
                if label in models and label not in result["compile_s"] and "compiled" in label:
                    result["compile_s"][label] = time.perf_counter() - t0
            for f in mm.values():
                f()
            for rep in range(args.repeats):
                for p in pairs:
                    for label, fn in calls.items():
                        if label in models:
                            with record() as rec:
                                fn(p)
                            times[label].append(rec.total_ms)
                            for k, v in rec.items():
                                stages[label].setdefault(k, []).append(v)
                            stages[label].setdefault("other", []).append(rec.total_ms - sum(rec.values()))
                        else:
                            t0 = time.perf_counter()
                            fn(p)
                            times[label].append((time.perf_counter() - t0) * 1e3)
                    for k, f in mm.items():  # the floor: best of a few back-to-back products
                        best = float("inf")
                        for _ in range(3):
                            t0 = time.perf_counter()
                            f()
                            best = min(best, time.perf_counter() - t0)
                        times[k].append(best * 1e3)
                print(
                    f"N={n} repeat {rep + 1}/{args.repeats}: "
                    + ", ".join(f"{k} {_median(v):.1f}" for k, v in times.items() if k in calls),
                    flush=True,
                )
        row: dict[str, Any] = {
            "n_mean": n_mean,
            "pairs": len(pairs),
            "ms": {k: _median(v) for k, v in times.items()},
            "calls": len(times[next(iter(calls))]),
            "stages": {},
            "floor_ms": {},
        }
        for label, model in models.items():
            row["stages"][label] = {k: _median(v) for k, v in stages[label].items()}
            d = int(model.conf["dim"])
            fl = network_flops(model.conf, int(n_mean))
            for prec in ("fp32", "bf16"):
                mm_ms = row["ms"][f"{prec} {d}"]
                row["floor_ms"].setdefault(label, {})[prec] = fl / (2.0 * n_mean * d * d / mm_ms)
            row.setdefault("gflop", {})[label] = fl / 1e9
        result["sizes"][n] = row
    result["confs"] = {
        k: {kk: c[kk] for kk in ("dim", "num_res_blocks", "num_nac_blocks", "side_info")} for k, c in confs.items()
    }
    return result


def render(res: dict[str, Any], meta: dict[str, Any]) -> str:
    sizes = list(res["sizes"])
    lines = [
        f"- Date: {meta['date']}; command: `{meta['command']}`",
        (
            f"- Machine: {meta['cpu']['model']}, {meta['cpu']['logical_cores']} logical cores; flags: "
            f"{', '.join(meta['cpu']['flags']) or 'none of ' + ', '.join(CPU_FLAGS)}; torch CPU capability "
            f"{meta['cpu']['torch_cpu_capability']}; torch threads {meta['threads']}, OpenCV 1"
        ),
        f"- Versions: {meta['versions']}",
        f"- Load: before `{meta['load_before']}`; after `{meta['load_after']}`",
        f"- Matches: SIFT-N nearest neighbours of {res['sizes'][sizes[0]]['pairs']} validation pairs per N "
        f"({meta['pairs']} per scene of {', '.join(VAL_SCENES)}); mean matches per pair: "
        + ", ".join(f"N={n}: {res['sizes'][n]['n_mean']:.0f}" for n in sizes)
        + f"; {res['sizes'][sizes[0]]['calls']} timed calls per cell (pairs x repeats), median.",
        "",
    ]
    if res["compile_s"]:
        lines += [
            "- torch.compile: first call (compile) "
            + ", ".join(f"{k}: {v:.0f} s" for k, v in res["compile_s"].items()),
            "",
        ]
    lines += [
        "ms per pair, end to end (pixels in, result out), median; in brackets pairs per second (1000 / ms):",
        "",
        "| method | " + " | ".join(f"N={n}" for n in sizes) + " |",
        "|---|" + "---|" * len(sizes),
    ]
    labels = [k for k in res["sizes"][sizes[0]]["ms"] if not k.startswith(("fp32 ", "bf16 "))]
    for k in labels:
        lines.append(
            f"| {k} | "
            + " | ".join(f"{res['sizes'][n]['ms'][k]:.1f} ({1e3 / res['sizes'][n]['ms'][k]:.0f})" for n in sizes)
            + " |"
        )
    lines += [
        "",
        (
            "Network (stage `network`: the NAC blocks, without the eight-point) against the FLOP floor "
            "(analytic network GFLOP / the rate of one `(N, d) @ (d, d)` product at that precision, measured in the "
            "same loop): ms network / ms floor of its precision = ratio; last column: end to end over the best "
            "precision's floor:"
        ),
        "",
        (
            "| model | N | GFLOP | network ms | floor fp32 ms | floor bf16 ms | network / own floor | "
            "end to end / best floor |"
        ),
        "|---|---|---|---|---|---|---|---|",
    ]
    for n in sizes:
        r = res["sizes"][n]
        for k in r["stages"]:
            prec = "bf16" if " bf16" in k else "fp32"
            net = r["stages"][k].get("network", float("nan"))
            fl = r["floor_ms"][k]
            best = min(fl.values())
            lines.append(
                f"| {k} | {n} | {r['gflop'][k]:.2f} | {net:.1f} | {fl['fp32']:.1f} | {fl['bf16']:.1f} | "
                f"{net / fl[prec]:.1f}x | {r['ms'][k] / best:.1f}x |"
            )
    for n in sizes:
        r = res["sizes"][n]
        lines += [
            "",
            f"Matmul rate at N={n}: "
            + ", ".join(
                f"{k}: {2 * r['n_mean'] * int(k.split()[1]) ** 2 / v / 1e6:.0f} GFLOP/s ({v:.3f} ms)"
                for k, v in r["ms"].items()
                if k.startswith(("fp32 ", "bf16 "))
            ),
        ]
    n0 = 2000 if 2000 in res["sizes"] else sizes[-1]
    r = res["sizes"][n0]
    keys = list(r["stages"])
    names: list[str] = []
    for k in keys:
        names += [s for s in r["stages"][k] if s not in names]
    names = [s for s in names if s != "other"] + ["other"]
    lines += [
        "",
        f"Per stage at N={n0}, ms (median over calls; `nacnet.timing`, exclusive times):",
        "",
        "| stage | " + " | ".join(keys) + " |",
        "|---|" + "---|" * len(keys),
    ]
    for s in names:
        lines.append(f"| {s} | " + " | ".join(f"{r['stages'][k].get(s, 0.0):.2f}" for k in keys) + " |")
    lines.append("| **end to end** | " + " | ".join(f"**{r['ms'][k]:.1f}**" for k in keys) + " |")
    return "\n".join(lines)


# ----------------------------------------------------------------------------------------------
# poses: fast softplus vs F.softplus


def _softplus_rounded(x: torch.Tensor) -> torch.Tensor:
    """softplus computed in float64 and rounded once to ``x``'s dtype (the correctly rounded
    value, up to float64's own error): the reference for float32 rounding noise."""
    return F.softplus(x.double()).to(x.dtype)


def _pose_diff(a: dict[str, Any], b: dict[str, Any]) -> dict[str, float] | None:
    """max |E_a - E_b| (E up to sign), rotation and translation angle between the two poses (deg)."""
    if a["E"] is None or b["E"] is None:
        return None
    de = min(np.abs(a["E"] - b["E"]).max(), np.abs(a["E"] + b["E"]).max())
    c = np.clip((np.trace(a["R"].T @ b["R"]) - 1) / 2, -1.0, 1.0)
    ta, tb = np.ravel(a["t"]), np.ravel(b["t"])
    ct = np.clip(abs(ta @ tb) / max(np.linalg.norm(ta) * np.linalg.norm(tb), 1e-300), -1.0, 1.0)
    return {"dE": float(de), "dR_deg": float(np.degrees(np.arccos(c))), "dt_deg": float(np.degrees(np.arccos(ct)))}


def check_poses(args: argparse.Namespace) -> dict[str, Any]:
    """Every pair of the validation scenes (SIFT-2000), shipped model, per precision: the result
    with the fast softplus and with the correctly rounded one (float64, rounded), each against
    the result with ``F.softplus``; the second comparison is how far float32 rounding alone
    (a softplus that differs from ATen's by at most one rounding) moves the poses."""
    out: dict[str, Any] = {}
    samples = []
    for scene in VAL_SCENES:
        ds = ImagePairDataset(Path(args.data) / scene, max_keypoints=2000)
        samples += [ds[i] for i in range(len(ds))]
    arms = {"fast": nm.softplus, "rounded": _softplus_rounded, "aten": F.softplus}
    for prec in dict.fromkeys(["fp32", resolve_precision("auto", "cpu", 128), "bf16"]):
        model = load_pretrained(device="cpu", precision=prec)
        diffs: dict[str, list[dict[str, float]]] = {"fast": [], "rounded": []}
        flips = {"fast": [0, 0], "rounded": [0, 0]}  # success differs, inlier flags differ
        for s in samples:
            res = {}
            fast = nm.softplus
            for arm, fn in arms.items():
                nm.softplus = fn
                try:
                    res[arm] = estimate_relative_pose(
                        s["kpts0"].numpy(),
                        s["kpts1"].numpy(),
                        s["K0"].numpy(),
                        s["K1"].numpy(),
                        model=model,
                        ratios=s["ratios"].numpy(),
                        mutual=s["mutual"].numpy(),
                    )
                finally:
                    nm.softplus = fast
            for arm, found in diffs.items():
                a, b = res[arm], res["aten"]
                flips[arm][0] += a["success"] != b["success"]
                flips[arm][1] += int((a["inliers"] != b["inliers"]).sum())
                d = _pose_diff(a, b)
                if d is not None:
                    found.append({**d, "pair": s["name"]})
        out[prec] = {}
        for arm, ds_ in diffs.items():
            de = np.array([d["dE"] for d in ds_])
            dr = np.array([d["dR_deg"] for d in ds_])
            worst = max(ds_, key=lambda d: d["dE"]) if ds_ else {}
            out[prec][f"{arm} vs F.softplus"] = {
                "pairs": len(samples),
                "both_with_pose": len(ds_),
                "success_differs": flips[arm][0],
                "inlier_flags_differ": flips[arm][1],
                "max_dE": float(de.max()) if len(de) else None,
                "median_dE": float(np.median(de)) if len(de) else None,
                "pairs_dE_over_1e-6": int((de > 1e-6).sum()),
                "max_dR_deg": float(dr.max()) if len(dr) else None,
                "max_dt_deg": float(max(d["dt_deg"] for d in ds_)) if ds_ else None,
                "worst_pair": worst.get("pair"),
            }
            print(prec, arm, json.dumps(out[prec][f"{arm} vs F.softplus"]), flush=True)
    return out


# ----------------------------------------------------------------------------------------------
# operator profile of the network: where one forward goes


def op_profile(args: argparse.Namespace) -> dict[str, Any]:
    """``torch.profiler`` self CPU time per ATen operator of the shipped model's forward on the
    first validation pair (SIFT-``max(--sizes)``), with the fast softplus and with
    ``F.softplus`` patched in, at each ``--precisions``: ms per forward (mean over
    ``--repeats`` forwards after two warm-up ones) and the share of the profiled total."""
    n = max(args.sizes)
    p = load_pairs(Path(args.data), n, 1)[0]
    x = normalized(p)[None]
    data = {
        "x": x,
        "ratios": torch.as_tensor(p["ratios"])[None].float(),
        "mutual": torch.as_tensor(p["mutual"])[None].bool(),
    }
    out: dict[str, Any] = {"n": len(x[0]), "pair": p["name"], "variants": {}}
    for prec in args.precisions:
        model = make_model("shipped", prec, False)
        for sp in args.softplus:
            fast = nm.softplus
            if sp == "aten":
                nm.softplus = F.softplus
            try:
                with torch.inference_mode():
                    for _ in range(2):
                        model(data)
                    with profile(activities=[ProfilerActivity.CPU]) as prof:
                        for _ in range(args.repeats):
                            model(data)
            finally:
                nm.softplus = fast
            rows = sorted(
                (
                    (e.key, e.self_cpu_time_total / 1e3 / args.repeats, e.count // args.repeats)
                    for e in prof.key_averages()
                ),
                key=lambda r: -r[1],
            )
            total = sum(r[1] for r in rows)
            label = f"shipped {prec}" + ("" if sp == "fast" else f" {ATEN_SUFFIX}")
            out["variants"][label] = {
                "total_ms": total,
                "ops": [{"op": k, "ms": v, "share": v / total, "calls": c} for k, v, c in rows if v / total >= 0.005],
            }
            print(label, f"{total:.1f} ms", ", ".join(f"{k} {v:.1f}" for k, v, _ in rows[:6]), flush=True)
    return out


def render_ops(res: dict[str, Any], meta: dict[str, Any]) -> str:
    lines = [
        f"- Date: {meta['date']}; command: `{meta['command']}`",
        (
            f"- Machine: {meta['cpu']['model']}; flags: {', '.join(meta['cpu']['flags'])}; torch threads "
            f"{meta['threads']}; load: before `{meta['load_before']}`; after `{meta['load_after']}`"
        ),
        (
            f"- One forward of the shipped model on {res['pair']} ({res['n']} matches), torch.profiler self CPU "
            "time per operator, ms per forward (share of the profiled total; operators under 0.5 % left out):"
        ),
        "",
    ]
    labels = list(res["variants"])
    ops: list[str] = []
    for k in labels:
        ops += [o["op"] for o in res["variants"][k]["ops"] if o["op"] not in ops]
    lines += ["| operator | " + " | ".join(labels) + " |", "|---|" + "---|" * len(labels)]
    for op in ops:
        cells = []
        for k in labels:
            o = next((o for o in res["variants"][k]["ops"] if o["op"] == op), None)
            cells.append(f"{o['ms']:.1f} ({100 * o['share']:.0f} %)" if o else "-")
        lines.append(f"| `{op}` | " + " | ".join(cells) + " |")
    lines.append("| **total** | " + " | ".join(f"**{res['variants'][k]['total_ms']:.1f}**" for k in labels) + " |")
    return "\n".join(lines)


SIZES = (500, 1000, 2000, 4000)
SHIPPED_FALLBACK = {"dim": 128, "num_res_blocks": 4, "num_nac_blocks": 3}
K = np.array([[900.0, 0.0, 511.5], [0.0, 900.0, 383.5], [0.0, 0.0, 1.0]])


# ----------------------------------------------------------------------------------------------
# synthetic: setup


def shipped_model(device: torch.device, precision: str = "auto", compile: bool = False) -> tuple[NACNet, str]:
    """The shipped model (trained weights if shipped, else its config at random init) and its source."""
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
    w = WEIGHTS_DIR / f"{DEFAULT_WEIGHTS}.pt"
    if w.exists():
        conf = read_weights(w)["model_conf"]
        return {k: int(conf.get(k, default_conf[k])) for k in keys}, f"shipped weights {w.name}"
    cfg = Path(nacnet.__file__).parent / "configs" / "cpu-stage1.yaml"
    if cfg.exists():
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


def normalized_batch(pairs: list[tuple[np.ndarray, np.ndarray]], device: torch.device) -> torch.Tensor:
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
# synthetic: FLOPs and matmul throughput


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
    return {SIDE_INFO_KEYS[k]: side[SIDE_INFO_KEYS[k]] for k in names}


def side_np(side: dict[str, torch.Tensor], i: int | None = None) -> dict[str, Any]:
    """The API's keyword arguments (numpy) of :func:`side_inputs`: pair ``i``, or lists of all."""
    if i is not None:
        return {k: v[i].cpu().numpy() for k, v in side.items()}
    return {k: [r.cpu().numpy() for r in v] for k, v in side.items()}


def counted_flops(model: NACNet, n: int) -> dict[str, float]:
    x = normalized_batch(make_pairs(n, 1, seed=5), torch.device("cpu"))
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
# synthetic: the run


def machine_info(device: torch.device) -> dict[str, str]:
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


def run_synthetic(args: argparse.Namespace) -> str:
    device = torch.device(args.device)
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
            for name, model in models.items():
                rows.append(_synthetic_row(args, device, name, model, confs[name], n, pairs, last_single, threads))
            if threads == (args.threads or [default_threads])[0]:
                rows += _synthetic_cv_rows(args, n, pairs)
        tables.append((threads, gf, rows))
    torch.set_num_threads(default_threads)

    flop_check = {}
    for name, model in models.items():
        counted = counted_flops(model, args.flop_n)
        fl = analytic_flops(confs[name], args.flop_n)
        flop_check[name] = (fl, counted)
        model.to(device)
    load_after = load_avg()
    return render_synthetic(
        args, device, started, load_before, load_after, ssrc, confs, tables, flop_check, default_threads
    )


def _synthetic_row(
    args: argparse.Namespace,
    device: torch.device,
    name: str,
    model: NACNet,
    conf: dict[str, Any],
    n: int,
    pairs: list[tuple[np.ndarray, np.ndarray]],
    last_single: dict[str, tuple[int, float]],
    threads: int,
) -> dict[str, Any]:
    """One model's cells at ``n`` matches (ms: ``net1``, ``fwd1``, ``e2e1``, ``netB``, ``e2eB``; NaN
    where skipped), with its FLOPs; ``last_single`` carries the single-pair time to the next N."""
    k0b = [p[0] for p in pairs]
    k1b = [p[1] for p in pairs]
    x1 = normalized_batch(pairs[:1], device)
    xb = normalized_batch(pairs, device)
    wrap = NACNetExport(model)
    s1 = side_inputs(model, 1, n, device)
    sB = side_inputs(model, xb.shape[0], n, device)
    fl = analytic_flops(conf, n)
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
                wrap(x[i : i + step], *[v[i : i + step] for v in side.values()]) for i in range(0, x.shape[0], step)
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
    print(
        f"[{threads}] N={n} {name}: "
        + ", ".join(f"{k} {v:.1f}" for k, v in row.items() if isinstance(v, float) and "flops" not in k),
        flush=True,
    )
    return row


def _synthetic_cv_rows(args: argparse.Namespace, n: int, pairs: list[tuple[np.ndarray, np.ndarray]]) -> list[dict]:
    """OpenCV RANSAC and MAGSAC++ on the first pair at each ``--cv-iters``."""
    rows = []
    for method in ("opencv-ransac", "opencv-magsac"):
        for iters in args.cv_iters:

            def cv():
                return classical(method, pairs[0][0], pairs[0][1], K, K, max_iters=iters)

            t, reps_cv = timeit(cv, torch.device("cpu"), args.repeats, args.cell_budget)
            rows.append({"model": f"{method} ({iters} iters)", "N": n, "cv": t * 1e3, "repeats": reps_cv})
            print(f"N={n} {method} {iters}: {t * 1e3:.1f} ms", flush=True)
    return rows


def confs_dim(confs: dict) -> int:
    """The shipped model's width (the first model of ``confs``)."""
    return int(next(iter(confs.values()))["dim"])


def _ms(v: float) -> str:
    return "skipped" if math.isnan(v) else f"{v:.1f}"


def render_synthetic(
    args, device, started, load_before, load_after, ssrc, confs, tables, flop_check, default_threads
) -> str:
    info = machine_info(device)
    lines = [
        "Speed of nacnet vs OpenCV RANSAC / MAGSAC++ (same matches, same run), written by "
        "`benchmarks/inference_speed.py synthetic`.",
        "",
        f"Date: {started}. Command: `python benchmarks/inference_speed.py {args.command_args}`".rstrip() + ".",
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


# ----------------------------------------------------------------------------------------------
# precision: one child process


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
        # side information (ratios, mutual flags) for a model that reads it, as `synthetic`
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
    out = {}
    for n in sizes:
        k0, k1 = make_pairs(n, 1, seed=n)[0]
        out[n] = {m: _time(lambda: classical(m, k0, k1, K, K), repeats)[0] for m in ("opencv-magsac", "poselib")}
    return out


def child_main(spec: str, sizes: list[int], repeats: int) -> None:
    kind, *rest = spec.split(":")
    res = (
        run_classical(sizes, repeats)
        if kind == "classical"
        else run_nacnet(rest[0], rest[1].split(","), sizes, repeats)
    )
    print("RESULT " + json.dumps(res), flush=True)


# ----------------------------------------------------------------------------------------------
# precision: the runs, each in its own child process


def _precision_jobs(args: argparse.Namespace) -> list[tuple[str, str, dict[str, str]]]:
    """(child spec, row label, environment) of every child process of a ``precision`` run."""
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
    return jobs


def _run_precision_jobs(jobs: list[tuple[str, str, dict[str, str]]], args: argparse.Namespace) -> dict[str, Any]:
    """Each job in a fresh child process (``precision --child SPEC``); their results by row label."""
    results: dict[str, Any] = {}
    for spec, label, env in jobs:
        e = {k: v for k, v in os.environ.items() if k not in ("OMP_WAIT_POLICY", "NACNET_THREADS")}
        e.update(env)
        cmd = [
            sys.executable,
            __file__,
            "precision",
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
    return results


def _print_precision_table(args: argparse.Namespace, results: dict[str, Any], load0: tuple, load1: tuple) -> None:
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


# ----------------------------------------------------------------------------------------------
# record: the speed record of issue 10 in one go


RECORD_STEPS: tuple[tuple[str, str, bool], ...] = (  # (script and arguments, log file, must succeed)
    (
        "benchmarks/inference_speed.py precision --models shipped paper --sizes 500 1000 2000 4000 "
        "--variants fp32 bf16 bf16+compile --repeats 5 --json {out}/inference.json",
        "inference.log",
        True,
    ),
    (
        "benchmarks/inference_speed.py precision --models shipped --sizes 2000 --variants fp32 --repeats 7 "
        "--threads-compare --json {out}/threads_idle.json",
        "threads_idle.log",
        True,
    ),
    (
        "benchmarks/inference_speed.py precision --models shipped --sizes 2000 --variants fp32 --repeats 7 "
        "--threads-compare --busy --json {out}/threads_busy.json",
        "threads_busy.log",
        True,
    ),
    (
        "benchmarks/train_speed.py --dims 128 256 512 --matches 512 1000 --variants fp32 bf16 bf16+compile "
        "--procs 1 2 --batch 8 --steps 3 --json {out}/train.json",
        "train.log",
        True,
    ),
    (
        "benchmarks/trainer_parallel.py --steps 60 --skip 20 --setups 1x1 1x2 2x1 --wait passive default "
        "--json {out}/trainer.json -- train.precision=bf16 'model.side_info=[ratio, mutual]' "
        "train.init_from=nacnet/weights/nacnet-cpu-v3.pt",
        "trainer.log",
        True,
    ),
    ("benchmarks/loader_speed.py --config cpu-campaign --batches 10 --batch 16", "loader.log", False),
)
RECORD_DONE = {  # progress line after a step's log
    "inference.log": "inference done",
    "threads_busy.log": "threads done",
    "train.log": "train_speed done",
    "trainer.log": "trainer_parallel done",
}


def _log(msg: str) -> None:
    print(f"[{_dt.datetime.now(_dt.timezone.utc).strftime('%H:%M:%S')}] {msg}", flush=True)


def _loadavg() -> str:
    with open("/proc/loadavg", encoding="ascii") as f:
        return " ".join(f.read().split()[:3])


def main_record(argv: list[str]) -> int:
    p = argparse.ArgumentParser(
        prog="inference_speed.py record",
        description="The speed record of issue 10 in one go, on a quiet machine (formerly benchmarks/speed_record.sh).",
    )
    p.add_argument("out", help="folder for the *.json and *.log files")
    args = p.parse_args(argv)
    out = Path(args.out).expanduser().resolve()
    out.mkdir(parents=True, exist_ok=True)
    py = os.environ.get("PYTHON", sys.executable)
    _log(f"start; load {_loadavg()}")
    for line, log, must in RECORD_STEPS:
        cmd = [a.replace("{out}", str(out)) for a in shlex.split(line)]
        with open(out / log, "w", encoding="utf-8") as f:  # a live log of the step (not atomic by design)
            rc = subprocess.run([py, *cmd], cwd=REPO, stdout=f, stderr=subprocess.STDOUT).returncode
        if rc and must:
            _log(f"{' '.join(cmd[:2])} failed (exit {rc}); see {out / log}")
            return rc
        if log in RECORD_DONE:
            _log(RECORD_DONE[log])
    _log(f"end; load {_loadavg()}")
    return 0


# ----------------------------------------------------------------------------------------------
# command line


def main_real(argv: list[str], command_args: list[str]) -> int:
    p = argparse.ArgumentParser(
        prog="inference_speed.py [real]",
        description="nacnet's time per pair against the CPU's FLOP floor and the classical estimators, on the same "
        "real matches, in one run (issue 25).",
    )
    p.add_argument(
        "--data", default="../shared/data", help="folder with the validation scenes (default ../shared/data)"
    )
    p.add_argument("--sizes", type=int, nargs="+", default=[500, 1000, 2000, 4000], help="SIFT keypoint budgets N")
    p.add_argument("--pairs", type=int, default=4, help="pairs per validation scene (default 4)")
    p.add_argument("--repeats", type=int, default=5, help="timed passes over the pairs (default 5)")
    p.add_argument("--models", nargs="+", default=["shipped", "paper"], choices=["shipped", "paper"])
    p.add_argument("--precisions", nargs="+", default=["fp32", "bf16"], choices=["fp32", "bf16"])
    p.add_argument(
        "--softplus",
        nargs="+",
        default=["fast"],
        choices=["fast", "aten"],
        help="softplus of the nacnet rows: fast (nacnet.models.nacnet.softplus) and / or aten "
        "(F.softplus patched in: the code before issue 25)",
    )
    p.add_argument(
        "--aten-models",
        nargs="+",
        default=["shipped", "paper"],
        choices=["shipped", "paper"],
        help="with --softplus aten: the models that get the F.softplus rows (default both)",
    )
    p.add_argument("--compile", action="store_true", help="also each model and precision under torch.compile")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    p.add_argument("--check-poses", action="store_true", help="fast softplus vs F.softplus on every validation pair")
    p.add_argument(
        "--op-profile",
        action="store_true",
        help="torch.profiler table of the shipped model's "
        "forward per operator (--precisions, --softplus, at max(--sizes), --repeats forwards)",
    )
    p.add_argument("--json", default=None, help="write the raw numbers here")
    p.add_argument("--md", default=None, help="write the Markdown tables here")
    args = p.parse_args(argv)
    os.environ["NACNET_THREADS"] = str(args.threads)
    torch.set_num_threads(args.threads)
    import poselib  # noqa: F401  (lazy: poselib is optional for the package; this run needs it)

    meta = {
        "date": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        "command": "python benchmarks/inference_speed.py " + " ".join(command_args),
        "cpu": cpu_info(),
        "threads": args.threads,
        "pairs": args.pairs,
        "load_before": uptime(),
        "versions": f"nacnet {nacnet.__version__}, torch {torch.__version__}, OpenCV {cv2.__version__}, "
        f"numpy {np.__version__}, Python {platform.python_version()}",
    }
    if args.check_poses:
        res = check_poses(args)
    else:
        res = op_profile(args) if args.op_profile else run_speed(args)
    meta["load_after"] = uptime()
    if args.check_poses:
        text = json.dumps({"meta": meta, "result": res}, indent=1)
    else:
        text = render_ops(res, meta) if args.op_profile else render(res, meta)
    print(text)
    for path, body in ((args.json, json.dumps({"meta": meta, "result": res}, indent=1, default=str)), (args.md, text)):
        if path:
            atomic_write_text(path, body + "\n")
    return 0


def main_synthetic(argv: list[str], command_args: list[str]) -> int:
    p = argparse.ArgumentParser(
        prog="inference_speed.py synthetic",
        description="Speed of nacnet vs OpenCV RANSAC / MAGSAC++ on the same synthetic matches, in one run "
        "(formerly benchmarks/speed.py).",
    )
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
    args.command_args = " ".join(command_args)
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        print("inference_speed.py synthetic: error: --device cuda but CUDA is not available", file=sys.stderr)
        return 2
    text = run_synthetic(args)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    old = out.read_text() if out.exists() else ""
    atomic_write_text(out, merge_section(old, text))
    print(text)
    return 0


def main_precision(argv: list[str], command_args: list[str]) -> int:
    p = argparse.ArgumentParser(
        prog="inference_speed.py precision",
        description="nacnet end-to-end ms per pair by precision and compilation, beside OpenCV MAGSAC++ and "
        "PoseLib on the same matches, in one run (issue 10; formerly benchmarks/precision_speed.py).",
    )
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
    try:
        results = _run_precision_jobs(_precision_jobs(args), args)
    finally:
        if spinner is not None:
            spinner.terminate()
    load1 = os.getloadavg()
    _print_precision_table(args, results, load0, load1)
    if args.json:
        atomic_write_text(
            args.json,
            json.dumps({"load_before": load0, "load_after": load1, "busy": args.busy, "results": results}, indent=1),
        )
    return 0


SUBCOMMANDS: dict[str, Callable[..., int]] = {
    "real": main_real,
    "synthetic": main_synthetic,
    "precision": main_precision,
}


def main(argv: list[str] | None = None) -> int:
    """``[real | synthetic | precision | record] ARGS``; without a subcommand, ``real``."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "record":
        return main_record(argv[1:])
    if argv and argv[0] in SUBCOMMANDS:
        return SUBCOMMANDS[argv[0]](argv[1:], argv)
    if argv and argv[0] in ("-h", "--help"):
        print(__doc__.split("real\n----")[0].rstrip())
        return 0
    return main_real(argv, argv)


if __name__ == "__main__":
    sys.exit(main())
