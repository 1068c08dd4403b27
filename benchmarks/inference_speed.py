#!/usr/bin/env python
"""nacnet's time per pair against the CPU's FLOP floor and the classical estimators, on the same
real matches, in one run (issue 25). Imports the installed ``nacnet`` package.

    python benchmarks/inference_speed.py [--sizes 500 1000 2000 4000] [--pairs 4] [--repeats 5]
        [--models shipped paper] [--precisions fp32 bf16] [--softplus fast aten] [--aten-models shipped paper] [--compile] [--threads 1]
        [--data ../shared/data] [--json FILE] [--md FILE]
    python benchmarks/inference_speed.py --check-poses [--data ../shared/data] [--json FILE]
    python benchmarks/inference_speed.py --op-profile [--sizes 2000] [--precisions fp32 bf16]
        [--softplus fast aten] [--repeats 5] [--md FILE]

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
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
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
from torch.nn import functional as F

import nacnet
import nacnet.models.nacnet as nm
from nacnet import NACNet, estimate_relative_pose, load_pretrained
from nacnet.eval.baselines import estimate as classical
from nacnet.eval.baselines import ratio_filter
from nacnet.geometry import weighted_eight_point
from nacnet.io import atomic_write_text
from nacnet.timing import record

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
# data and models


def load_pairs(data: Path, n: int, per_scene: int) -> list[dict[str, Any]]:
    """The first ``per_scene`` pairs of each validation scene, SIFT-``n`` matches, as numpy."""
    from nacnet.data.image_pairs import ImagePairDataset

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
# the timing run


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
    from nacnet.data.image_pairs import ImagePairDataset
    from nacnet.models.nacnet import resolve_precision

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
    from torch.profiler import ProfilerActivity, profile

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


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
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
    import cv2
    import poselib  # noqa: F401

    meta = {
        "date": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        "command": "python benchmarks/inference_speed.py " + " ".join(sys.argv[1:] if argv is None else argv),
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


if __name__ == "__main__":
    sys.exit(main())
