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

import numpy as np

from nacnet.commands.estimate import _check_output_dir, add_model_arguments, load_model, pose_error_vs_gt, quality_text
from nacnet.io import atomic_write_text

HELP = "run nacnet (RANSAC-free and hybrid) and OpenCV RANSAC on the bundled pair; print pose errors, write a figure"

DEMO_DIR = Path(__file__).resolve().parent.parent / "assets" / "demo"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--out", metavar="DIR", default="outputs/demo", help="folder for demo.png and demo.json (default: outputs/demo)"
    )
    add_model_arguments(parser)
    parser.add_argument("--no-cache", action="store_true", help="do not read or write the SIFT cache")


def run(args: argparse.Namespace) -> int:
    from nacnet import timing
    from nacnet.api import estimate_relative_pose
    from nacnet.data.image_pairs import read_pairs_file
    from nacnet.data.matching import match_images
    from nacnet.eval.baselines import default_threshold_px, estimate, ratio_filter
    from nacnet.hybrid import HybridOptions, apply_hybrid
    from nacnet.viz import save_pair_figure

    out_dir = _check_output_dir(args.out, "--out")
    pair = read_pairs_file(DEMO_DIR / "pairs.txt")[0]
    model = load_model(args.weights, args.device, args.precision)
    R_gt, t_gt = pair.R, pair.t / np.linalg.norm(pair.t)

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
    t_hyb = t_nac + hyb["time_ransac_s"]
    if rec is not None:
        timing.end(rec)
    keep = ratio_filter(m["ratios"])
    th = default_threshold_px("opencv-ransac")
    cv = estimate("opencv-ransac", m["kpts0"][keep], m["kpts1"][keep], pair.K0, pair.K1, threshold_px=th)

    err_nac = pose_error_vs_gt(res, R_gt, t_gt)
    lin = {
        "success": res["success"],
        "R": res["R_linear"],
        "t": res["t_linear"],
        "reason": res["reason"],
        "num_inliers": res["num_inliers"],
    }
    err_lin = pose_error_vs_gt(lin, R_gt, t_gt)
    err_cv = pose_error_vs_gt(cv, R_gt, t_gt)
    err_hyb = pose_error_vs_gt(hyb, R_gt, t_gt)
    name = getattr(model, "meta", {}).get("name") or (args.weights or "shipped weights")
    print(
        f"demo pair: {pair.path0.name} -> {pair.path1.name} (Strecha castle-P30, ground-truth rotation "
        f"{np.degrees(np.arccos(np.clip((np.trace(R_gt) - 1) / 2, -1, 1))):.1f} deg; "
        f"source and licence: {DEMO_DIR / 'README.md'})"
    )
    print(
        f"matches: {len(keep)} SIFT nearest neighbours ({int(keep.sum())} pass the ratio test < 0.8); "
        f"matching {t_match:.2f} s"
    )
    print("pose error vs ground truth (deg)                   rotation  translation  inliers      time")
    rows = [
        (f"nacnet ({name}, all matches)" if not res["refined"] else "nacnet refined (default)", err_nac, res, t_nac),
    ]
    if res["refined"]:  # the paper's raw output, from the same call
        rows.append(("nacnet linear (paper, --no-refine)", err_lin, lin, t_nac))
    rows += [
        (f"nacnet hybrid (its scores -> {hyb['solver']})", err_hyb, hyb, t_hyb),
        (f"OpenCV RANSAC ({th:g} px, ratio < 0.8)", err_cv, cv, cv["time_s"]),
    ]
    for label, (eR, et), r, ts in rows:
        status = "" if r["success"] else f"   failed: {r['reason']}"
        print(f"  {label:<48} {eR:9.3f} {et:12.3f} {r['num_inliers']:8d} {ts * 1e3:7.1f} ms{status}")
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
    if rec is not None:
        print(timing.summary(rec, "nacnet time per stage (ms; --verbose)"))

    out_dir.mkdir(parents=True, exist_ok=True)
    png = out_dir / "demo.png"
    title = (
        f"nacnet: {res['num_inliers']} / {res['num_matches']} inliers; error R {err_nac[0]:.2f} deg, "
        f"t {err_nac[1]:.2f} deg (hybrid: {err_hyb[0]:.2f} / {err_hyb[1]:.2f}; OpenCV RANSAC: "
        f"{err_cv[0]:.2f} / {err_cv[1]:.2f})"
    )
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
    summary = {
        "pair": [pair.path0.name, pair.path1.name],
        "num_matches": int(len(keep)),
        "num_ratio_filtered": int(keep.sum()),
        "nacnet": {
            "weights": str(name),
            "success": res["success"],
            "reason": res["reason"],
            "err_R_deg": err_nac[0],
            "err_t_deg": err_nac[1],
            "num_inliers": res["num_inliers"],
            "time_s": t_nac,
            "refined": res["refined"],
            "quality": res["quality"],
            "support": res["support"],
            "err_R_linear_deg": err_lin[0],
            "err_t_linear_deg": err_lin[1],
        },
        "nacnet_hybrid": {
            "solver": hyb["solver"],
            "success": hyb["success"],
            "reason": hyb["reason"],
            "err_R_deg": err_hyb[0],
            "err_t_deg": err_hyb[1],
            "num_inliers": hyb["num_inliers"],
            "num_selected": hyb["num_selected"],
            "ransac_iterations": hyb["ransac_iterations"],
            "time_s": t_hyb,
        },
        "opencv_ransac": {
            "threshold_px": th,
            "success": cv["success"],
            "reason": cv["reason"],
            "err_R_deg": err_cv[0],
            "err_t_deg": err_cv[1],
            "num_inliers": cv["num_inliers"],
            "time_s": cv["time_s"],
        },
    }
    atomic_write_text(out_dir / "demo.json", json.dumps(summary, indent=1) + "\n")
    print(f"wrote {png} and {out_dir / 'demo.json'}")
    return 0
