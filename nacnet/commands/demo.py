"""``nacnet demo``: the bundled image pair end to end, nacnet (RANSAC-free and hybrid) next to OpenCV RANSAC.

On ``nacnet/assets/demo`` (Strecha castle-P30 images 0003 / 0006 with their ground-truth pose,
see the README there): SIFT-2000 nearest-neighbour matches (:func:`nacnet.match_images`), then

- nacnet on all (unfiltered) matches, as it was trained: the RANSAC-free pose (the default
  mode, refined unless ``--no-refine``; the paper's linear pose as a row of its own when it
  was refined) and the hybrid mode (``mode="hybrid"``: the network's inlier probabilities
  choose and order the matches for PoseLib's LO-RANSAC, :mod:`nacnet.hybrid`; from the same
  network call);
- OpenCV RANSAC (``cv2.findEssentialMat`` + ``recoverPose``,
  :func:`nacnet.eval.baselines.estimate` with its tuned default threshold, 1000 iterations) on
  the ratio-test filtered matches (ratio < 0.8), the classical methods' usual input;

prints the pose errors of each (RANSAC-free, hybrid, OpenCV RANSAC) against the ground truth (rotation, translation, in degrees; the
lineage's definitions) and writes ``DIR/demo.png`` (nacnet's inliers green, outliers red,
epipolar lines of a few inliers) and ``DIR/demo.json``. Offline, a few seconds on a CPU.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from nacnet.commands.estimate import add_model_arguments, load_model, pose_error_vs_gt, quality_text
from nacnet.io import atomic_write_text, check_output_dir

HELP = "run nacnet (RANSAC-free and hybrid) and OpenCV RANSAC on the bundled pair; print pose errors, write a figure"

DEMO_DIR = Path(__file__).resolve().parent.parent / "assets" / "demo"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--out", metavar="DIR", default="outputs/demo", help="folder for demo.png and demo.json (default: outputs/demo)"
    )
    add_model_arguments(parser)
    parser.add_argument("--no-cache", action="store_true", help="do not read or write the SIFT cache")


def _estimate(args: argparse.Namespace, pair: Any, model: Any) -> dict[str, Any]:
    """SIFT matching, nacnet (RANSAC-free, then the hybrid on the same network output) and OpenCV
    RANSAC on the ratio-test matches; the results, times and the stage record."""
    from nacnet import timing  # lazy (as the next): torch, OpenCV, after the cheap checks
    from nacnet.api import estimate_relative_pose
    from nacnet.data.matching import match_images
    from nacnet.eval.baselines import default_threshold_px, estimate, ratio_filter
    from nacnet.hybrid import HybridOptions, apply_hybrid

    rec = timing.begin() if args.verbose else None
    t0 = time.perf_counter()
    m = timing.stage("SIFT matching")(match_images)(pair.path0, pair.path1, cache=not args.no_cache)
    t_match = time.perf_counter() - t0
    t0 = time.perf_counter()
    res = estimate_relative_pose(
        m["kpts0"],
        m["kpts1"],
        pair.K0,
        pair.K1,
        model=model,
        seed=args.seed,
        ratios=m["ratios"],
        mutual=m["mutual"],  # read by side-information models
        refine=not args.no_refine,
        min_quality=args.min_quality,
    )
    t_nac = time.perf_counter() - t0
    # the hybrid mode on the same network output (what mode="hybrid" runs after the forward pass)
    hyb = apply_hybrid(res, m["kpts0"], m["kpts1"], pair.K0, pair.K1, m["ratios"], HybridOptions(), args.seed)
    if rec is not None:
        timing.end(rec)
    keep = ratio_filter(m["ratios"])
    th = default_threshold_px("opencv-ransac")
    cv = estimate("opencv-ransac", m["kpts0"][keep], m["kpts1"][keep], pair.K0, pair.K1, threshold_px=th)
    lin = {
        "success": res["success"],
        "R": res["R_linear"],
        "t": res["t_linear"],
        "reason": res["reason"],
        "num_inliers": res["num_inliers"],
    }
    return dict(
        m=m, res=res, hyb=hyb, cv=cv, lin=lin, keep=keep, th=th, rec=rec, timing=timing, t_match=t_match, t_nac=t_nac
    )


def _print_table(args: argparse.Namespace, pair: Any, name: str, r: dict[str, Any], err: dict[str, Any]) -> None:
    """The pose errors of every method against the ground truth, one row each."""
    res, hyb, cv, lin, keep = r["res"], r["hyb"], r["cv"], r["lin"], r["keep"]
    R_gt = pair.R
    print(
        f"demo pair: {pair.path0.name} -> {pair.path1.name} (Strecha castle-P30, ground-truth rotation "
        f"{np.degrees(np.arccos(np.clip((np.trace(R_gt) - 1) / 2, -1, 1))):.1f} deg; "
        f"source and licence: {DEMO_DIR / 'README.md'})"
    )
    print(
        f"matches: {len(keep)} SIFT nearest neighbours ({int(keep.sum())} pass the ratio test < 0.8); "
        f"matching {r['t_match']:.2f} s"
    )
    print("pose error vs ground truth (deg)                   rotation  translation  inliers      time")
    rows = [
        (
            f"nacnet ({name}, all matches)" if not res["refined"] else "nacnet refined (default)",
            err["nac"],
            res,
            r["t_nac"],
        ),
    ]
    if res["refined"]:  # the paper's raw output, from the same call
        rows.append(("nacnet linear (paper, --no-refine)", err["lin"], lin, r["t_nac"]))
    rows += [
        (f"nacnet hybrid (its scores -> {hyb['solver']})", err["hyb"], hyb, r["t_hyb"]),
        (f"OpenCV RANSAC ({r['th']:g} px, ratio < 0.8)", err["cv"], cv, cv["time_s"]),
    ]
    for label, (eR, et), row, ts in rows:
        status = "" if row["success"] else f"   failed: {row['reason']}"
        print(f"  {label:<48} {eR:9.3f} {et:12.3f} {row['num_inliers']:8d} {ts * 1e3:7.1f} ms{status}")
    if res["refined"]:
        print(f"  (nacnet: {name}, all matches; both nacnet rows come from one call, its time includes the refinement)")
    print(
        f"  (hybrid: the same network call, then PoseLib on its ranking, {hyb['num_selected']} matches, "
        f"{hyb['ransac_iterations']} iterations; --mode hybrid of nacnet estimate)"
    )
    if res["warning"]:
        print(f"nacnet warning: {res['warning']}")
    if hyb["warning"]:
        print(f"nacnet hybrid warning: {hyb['warning']}")
    print(f"nacnet {quality_text(res)}")
    if r["rec"] is not None:
        print(r["timing"].summary(r["rec"], "nacnet time per stage (ms; --verbose)"))


def _summary(pair: Any, name: str, r: dict[str, Any], err: dict[str, Any]) -> dict[str, Any]:
    """The content of ``demo.json``."""
    res, hyb, cv, keep = r["res"], r["hyb"], r["cv"], r["keep"]
    return {
        "pair": [pair.path0.name, pair.path1.name],
        "num_matches": int(len(keep)),
        "num_ratio_filtered": int(keep.sum()),
        "nacnet": {
            "weights": str(name),
            "success": res["success"],
            "reason": res["reason"],
            "err_R_deg": err["nac"][0],
            "err_t_deg": err["nac"][1],
            "num_inliers": res["num_inliers"],
            "time_s": r["t_nac"],
            "refined": res["refined"],
            "quality": res["quality"],
            "support": res["support"],
            "err_R_linear_deg": err["lin"][0],
            "err_t_linear_deg": err["lin"][1],
        },
        "nacnet_hybrid": {
            "solver": hyb["solver"],
            "success": hyb["success"],
            "reason": hyb["reason"],
            "err_R_deg": err["hyb"][0],
            "err_t_deg": err["hyb"][1],
            "num_inliers": hyb["num_inliers"],
            "num_selected": hyb["num_selected"],
            "ransac_iterations": hyb["ransac_iterations"],
            "time_s": r["t_hyb"],
        },
        "opencv_ransac": {
            "threshold_px": r["th"],
            "success": cv["success"],
            "reason": cv["reason"],
            "err_R_deg": err["cv"][0],
            "err_t_deg": err["cv"][1],
            "num_inliers": cv["num_inliers"],
            "time_s": cv["time_s"],
        },
    }


def run(args: argparse.Namespace) -> int:
    """``nacnet demo``: estimate, print the comparison, write ``demo.png`` and ``demo.json``."""
    from nacnet.data.image_pairs import read_pairs_file  # lazy (as the next): torch, matplotlib
    from nacnet.viz import save_pair_figure

    out_dir = check_output_dir(args.out, "--out")
    pair = read_pairs_file(DEMO_DIR / "pairs.txt")[0]
    model = load_model(args.weights, args.device, args.precision)
    R_gt, t_gt = pair.R, pair.t / np.linalg.norm(pair.t)
    r = _estimate(args, pair, model)
    res = r["res"]
    r["t_hyb"] = r["t_nac"] + r["hyb"]["time_ransac_s"]
    err = {k: pose_error_vs_gt(r[k if k != "nac" else "res"], R_gt, t_gt) for k in ("nac", "lin", "cv", "hyb")}
    name = getattr(model, "meta", {}).get("name") or (args.weights or "shipped weights")
    _print_table(args, pair, name, r, err)

    out_dir.mkdir(parents=True, exist_ok=True)
    png = out_dir / "demo.png"
    title = (
        f"nacnet: {res['num_inliers']} / {res['num_matches']} inliers; error R {err['nac'][0]:.2f} deg, "
        f"t {err['nac'][1]:.2f} deg (hybrid: {err['hyb'][0]:.2f} / {err['hyb'][1]:.2f}; OpenCV RANSAC: "
        f"{err['cv'][0]:.2f} / {err['cv'][1]:.2f})"
    )
    m = r["m"]
    save_pair_figure(
        png,
        pair.path0,
        pair.path1,
        m["kpts0"],
        m["kpts1"],
        res["inliers"],
        E=res["E"],
        K0=pair.K0,
        K1=pair.K1,
        title=title,
    )
    atomic_write_text(out_dir / "demo.json", json.dumps(_summary(pair, name, r, err), indent=1) + "\n")
    print(f"wrote {png} and {out_dir / 'demo.json'}")
    return 0
