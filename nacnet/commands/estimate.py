"""``nacnet estimate IMG0 IMG1``: relative pose of two calibrated images with NACNet.

SIFT nearest-neighbour matches (:func:`nacnet.match_images`, unfiltered, as the network was
trained) -> :func:`nacnet.estimate_relative_pose` -> E, R, t and the inlier count on stdout;
optional JSON (``--json``) and a side-by-side figure (``--viz``: inliers green, outliers red,
epipolar lines of a few inliers).

``--mode hybrid`` (beyond the paper; the default stays ``nacnet``, the RANSAC-free pose): the
network's inlier probabilities choose and order the matches for PoseLib's five-point LO-RANSAC
(:mod:`nacnet.hybrid`); the solver, the number of selected matches and PoseLib's iterations are
printed (and written to ``--json``). More accurate today, at the cost of PoseLib after the
network (``--help`` and ``benchmarks/RESULTS.md``, "Issue 24", give the numbers).

Intrinsics, in this order of precedence:

1. ``--K0`` / ``--K1``: ``"fx fy cx cy"``, 9 numbers (3x3 row-major), or a text file holding
   either; ``--K1`` defaults to ``--K0`` (same camera);
2. ``--pairs FILE``: the line of a SuperGlue-format pairs file that names the two images (also
   gives the ground truth, and then the pose error is printed);
3. EXIF: 35 mm-equivalent focal length ``f35`` -> ``f_px = f35 / 36 * max(w, h)`` (the
   approximation that the long image side spans the 36 mm side of a 35 mm frame; exact only for
   a 3:2 sensor), principal point at the image centre ``((w - 1) / 2, (h - 1) / 2)``;
4. nothing: ``f_px = 1.2 * max(w, h)`` (a typical ~53 deg horizontal field of view), centred.

The source of the intrinsics is printed, and it is stated when they are approximate.

Exit status: 0 when a pose was found; 1 when the estimation ran but gave no pose
(``success=False``; the reason is printed, on stderr too); 2 on a user error (missing or
unreadable image, malformed intrinsics, ...): one line on stderr.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from nacnet.io import atomic_write_text, check_output_path

HELP = "estimate the relative pose (E, R, t) of two images with NACNet"

EXIF_FALLBACK_FACTOR = 1.2  # f_px = 1.2 * max(w, h) when nothing else is known
_EXIF_IFD = 0x8769
_TAG_FOCAL_35MM = 0xA405


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("img0", help="first image (view 0)")
    parser.add_argument("img1", help="second image (view 1)")
    add_model_arguments(parser)
    parser.add_argument(
        "--K0",
        metavar="K",
        help='intrinsics of image 0: "fx fy cx cy", 9 numbers (3x3 row-major) or a text file with either',
    )
    parser.add_argument("--K1", metavar="K", help="intrinsics of image 1 (default: --K0)")
    parser.add_argument(
        "--pairs",
        metavar="FILE",
        help="SuperGlue-format pairs file listing IMG0 IMG1: its K0/K1 "
        "(unless --K0 is given) and its ground-truth pose, to report the pose error",
    )
    parser.add_argument("--max-keypoints", type=int, default=2000, help="SIFT keypoints per image (default 2000)")
    parser.add_argument(
        "--max-size",
        type=int,
        default=None,
        metavar="PX",
        help="images with a longer side are downscaled for SIFT (default 4096); keypoints stay in original pixels",
    )
    parser.add_argument("--json", metavar="FILE", help="write the result (pose, matches, inliers, scores) as JSON")
    parser.add_argument(
        "--viz",
        metavar="FILE.png",
        help="write the pair side by side: inliers green, outliers red, epipolar lines of a few inliers",
    )
    parser.add_argument("--no-cache", action="store_true", help="do not read or write the SIFT cache")
    add_mode_argument(parser)


MODE_HELP = (
    "nacnet (default: the network's RANSAC-free pose, refined unless --no-refine) or hybrid (beyond the paper: "
    "PoseLib's 5-point LO-RANSAC on the matches the network predicts as inliers, p > 0.5; falls back to the "
    "RANSAC-free pose with a warning where PoseLib finds no model). Today hybrid is the more accurate: on 127 "
    "validation pairs mAP@5 92.9 %% against 62.2 %% (nacnet, refined) and 39.4 %% (--no-refine), about "
    "PoseLib alone on ratio-test matches (92.1 %%); it costs the network plus PoseLib, 373 + 78 ms per pair "
    "against 373 + 14 ms for nacnet on a loaded 2-core CPU (benchmarks/RESULTS.md, Issue 24)"
)


def add_mode_argument(parser: argparse.ArgumentParser) -> None:
    """``--mode nacnet|hybrid`` (:func:`nacnet.estimate_relative_pose`'s ``mode``)."""
    from nacnet.hybrid import MODES

    parser.add_argument("--mode", choices=MODES, default="nacnet", help=MODE_HELP)


def add_model_arguments(parser: argparse.ArgumentParser) -> None:
    """``--weights`` / ``--device`` / ``--seed`` / ``--precision`` (shared with ``nacnet demo``)."""
    parser.add_argument(
        "--weights",
        metavar="NAME_OR_PATH",
        default=None,
        help="shipped weights name, a weights file or an official NACNet .ckpt (default: the shipped model)",
    )
    parser.add_argument("--device", default=None, help="cpu, cuda, cuda:1, ... (default: CUDA if available)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the subsampling of very large match sets")
    parser.add_argument(
        "--precision",
        choices=("auto", "fp32", "bf16"),
        default="auto",
        help="network precision (default auto: bf16 where the CPU / GPU has bf16 matrix "
        "instructions, else fp32; the pose is computed in float64 either way)",
    )
    parser.add_argument(
        "--no-refine",
        action="store_true",
        help="the paper's raw output: the weighted eight-point's pose, without the default "
        "RANSAC-free refinement on the trusted matches (nacnet.refine, beyond the paper)",
    )
    parser.add_argument(
        "--min-quality",
        type=float,
        default=None,
        metavar="Q",
        help="poses with a quality score below Q (0..1) are reported as not trusted, no pose "
        "(default: nacnet.quality.QUALITY_MIN; 0 returns every pose that passes the checks)",
    )
    parser.add_argument(
        "--verbose",
        action="store_true",
        help="print the time of each stage (matching, input "
        "checks, network, eight-point, pose, checks, result); see nacnet.timing",
    )


def quality_text(res: dict[str, Any]) -> str:
    """One line on the pose's quality score (nacnet.quality) and whether to trust it."""
    from nacnet.quality import QUALITY_MIN

    q = res.get("quality", 0.0)
    head = f"quality: {q:.2f} (0..1; support {res.get('support', 0)} matches within 1 px of E)"
    if res["success"] and q >= QUALITY_MIN:
        return f"{head}: trusted (>= {QUALITY_MIN:g})"
    if res["success"]:
        return f"{head}: below {QUALITY_MIN:g} - DO NOT TRUST this pose (returned because of --min-quality)"
    return f"{head}: no trustworthy pose for this pair"


# ----------------------------------------------------------------------------------------------
# intrinsics


def parse_intrinsics(spec: str, name: str) -> np.ndarray:
    """``"fx fy cx cy"``, 9 numbers (3x3 row-major) or a text file with either -> ``(3, 3)``."""
    text = spec
    path = Path(spec).expanduser()
    looks_numeric = all(_is_number(tok) for tok in spec.replace(",", " ").replace("[", " ").replace("]", " ").split())
    if not looks_numeric:
        if not path.is_file():
            raise FileNotFoundError(f"{name}: not 4 or 9 numbers and no such file: {spec}")
        try:
            text = path.read_text(encoding="utf-8")
        except UnicodeDecodeError:
            raise ValueError(f"{name}: {path} is not a text file") from None
    toks = [t for t in text.replace(",", " ").replace("[", " ").replace("]", " ").split() if t]
    try:
        vals = [float(t) for t in toks]
    except ValueError:
        bad = next(t for t in toks if not _is_number(t))
        raise ValueError(f"{name}: expected 4 numbers (fx fy cx cy) or 9 (3x3 row-major), found {bad!r}") from None
    if len(vals) == 4:
        fx, fy, cx, cy = vals
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    elif len(vals) == 9:
        K = np.array(vals, dtype=np.float64).reshape(3, 3)
    else:
        raise ValueError(f"{name}: expected 4 numbers (fx fy cx cy) or 9 (3x3 row-major), got {len(vals)}")
    from nacnet.inference import check_intrinsics  # lazy: torch, after the cheap checks

    return check_intrinsics(K, name).numpy()


def _is_number(tok: str) -> bool:
    try:
        float(tok)
        return True
    except ValueError:
        return False


def exif_focal_35mm(path: str | os.PathLike) -> float | None:
    """The EXIF ``FocalLengthIn35mmFilm`` of an image file (mm), or None."""
    try:
        from PIL import Image

        with Image.open(path) as im:
            exif = im.getexif()
            value = exif.get_ifd(_EXIF_IFD).get(_TAG_FOCAL_35MM) or exif.get(_TAG_FOCAL_35MM)
    except Exception:  # not readable by PIL, no EXIF: no focal
        return None
    try:
        f = float(value)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) and f > 0 else None


def approximate_intrinsics(path: str | os.PathLike, size: tuple[int, int]) -> tuple[np.ndarray, str]:
    """``(K, note)`` from EXIF (35 mm-equivalent focal) or the ``1.2 * max(w, h)`` fallback."""
    w, h = int(size[0]), int(size[1])
    f35 = exif_focal_35mm(path)
    if f35 is not None:
        f = f35 / 36.0 * max(w, h)
        note = (
            f"from EXIF: 35 mm-equivalent focal {f35:g} mm -> f = {f:.1f} px (approximation "
            "f_px = f35 / 36 * max(w, h)), principal point at the image centre"
        )
    else:
        f = EXIF_FALLBACK_FACTOR * max(w, h)
        note = (
            f"no EXIF focal length: assumed f = {EXIF_FALLBACK_FACTOR} * max(w, h) = {f:.1f} px, principal "
            "point at the image centre (approximate; pass --K0/--K1 for an accurate pose)"
        )
    K = np.array([[f, 0.0, (w - 1) / 2.0], [0.0, f, (h - 1) / 2.0], [0.0, 0.0, 1.0]])
    return K, note


def find_pair(pairs_file: str | os.PathLike, img0: str, img1: str) -> tuple[Any, bool]:
    """The :class:`~nacnet.data.image_pairs.PairInfo` of ``pairs_file`` naming the two images, and
    whether it lists them swapped (then K0/K1 and T_0to1 must be swapped / inverted)."""
    from nacnet.data.image_pairs import read_pairs_file

    a, b = Path(img0).resolve(), Path(img1).resolve()
    for p in read_pairs_file(pairs_file):
        p0, p1 = Path(p.path0).resolve(), Path(p.path1).resolve()
        if (p0, p1) == (a, b):
            return p, False
        if (p0, p1) == (b, a):
            return p, True
    raise ValueError(f"{pairs_file}: no line lists {img0} and {img1}")


# ----------------------------------------------------------------------------------------------
# output


def _fmt_matrix(M: np.ndarray, indent: str = "  ") -> str:
    return "\n".join(indent + " ".join(f"{v: .6f}" for v in row) for row in np.atleast_2d(M))


def _jsonable(v: Any) -> Any:
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, (np.floating, np.integer, np.bool_)):
        return v.item()
    return v


def load_model(weights: str | None, device: str | None, precision: str | None = None):
    """The model of ``--weights`` (default: the shipped one) on ``--device`` in ``--precision``
    (:func:`nacnet.inference.load_model`: None / "auto" resolved by
    :func:`nacnet.models.nacnet.resolve_precision`), with the command line's errors for a bad or
    unavailable device."""
    import torch  # lazy (as the next): torch after the cheap checks

    from nacnet.inference import load_model as _load

    if device is not None:
        try:
            dev = torch.device(device)
        except (RuntimeError, TypeError) as exc:
            raise ValueError(f"--device: {exc}") from None
        if dev.type == "cuda" and not torch.cuda.is_available():
            raise ValueError(f"--device {device}: CUDA is not available on this machine")
    return _load(weights, device, precision)


def pose_error_vs_gt(result: dict[str, Any], R_gt: np.ndarray, t_gt: np.ndarray) -> tuple[float, float]:
    """(err_R, err_t) in degrees (lineage definitions; 180 / 90 on failure)."""
    import torch

    from nacnet.geometry import pose_errors

    if not result["success"]:
        return 180.0, 90.0
    eR, et = pose_errors(
        torch.as_tensor(result["R"]),
        torch.as_tensor(result["t"]),
        torch.as_tensor(R_gt, dtype=torch.float64),
        torch.as_tensor(t_gt, dtype=torch.float64),
    )
    return float(eR), float(et)


# ----------------------------------------------------------------------------------------------
# the command, step by step

_JSON_KEYS = (
    "success",
    "reason",
    "warning",
    "num_matches",
    "num_inliers",
    "num_cheirality",
    "E",
    "R",
    "t",
    "E_raw",
    "E_linear",
    "R_linear",
    "t_linear",
    "refined",
    "support",
    "quality",
)


def _check_arguments(args: argparse.Namespace) -> tuple[Path | None, Path | None]:
    """The cheap checks, before torch is imported: the output files (``--json``, ``--viz``), the
    images, ``--K1`` without ``--K0``."""
    json_path = check_output_path(args.json, "--json")
    viz_path = check_output_path(args.viz, "--viz")
    for p in (args.img0, args.img1):
        if not Path(p).exists():
            raise FileNotFoundError(f"image not found: {p}")
    if args.K1 is not None and args.K0 is None:
        raise ValueError("--K1 given without --K0")
    return json_path, viz_path


def _intrinsics_and_gt(args: argparse.Namespace) -> tuple[Any, Any, str, dict[str, Any] | None]:
    """``(K0, K1, note, gt)`` from ``--K0`` / ``--K1`` and ``--pairs`` (K None: not given; gt: the
    ground-truth ``R``, unit ``t`` and its source, or None)."""
    K0 = parse_intrinsics(args.K0, "--K0") if args.K0 is not None else None
    K1 = parse_intrinsics(args.K1, "--K1") if args.K1 is not None else K0
    gt = None
    k_note = "from --K0/--K1" + (" (--K1 = --K0)" if args.K0 is not None and args.K1 is None else "")
    if args.pairs is not None:
        pair, swapped = find_pair(args.pairs, args.img0, args.img1)
        T = pair.T_0to1 if not swapped else np.linalg.inv(pair.T_0to1)
        pK0, pK1 = (pair.K0, pair.K1) if not swapped else (pair.K1, pair.K0)
        gt = {
            "R": T[:3, :3],
            "t": T[:3, 3] / np.linalg.norm(T[:3, 3]),
            "source": f"{pair.source}, line {pair.line}" + (" (listed swapped; pose inverted)" if swapped else ""),
        }
        if K0 is None:
            K0, K1 = pK0, pK1
            k_note = f"from {pair.source}, line {pair.line}"
    return K0, K1, k_note, gt


def _match(args: argparse.Namespace, timing: Any) -> tuple[dict[str, Any], list[tuple[int, int]], list[str], float]:
    """SIFT matches of the two images: ``(m, sizes, notes, seconds)``."""
    from nacnet.data import matching  # lazy: OpenCV and torch, after the cheap checks

    t0 = time.perf_counter()
    max_size = matching.MAX_IMAGE_SIZE if args.max_size is None else args.max_size
    m = timing.stage("SIFT matching")(matching.match_images)(
        args.img0, args.img1, max_keypoints=args.max_keypoints, max_size=max_size, cache=not args.no_cache
    )
    t_match = time.perf_counter() - t0
    sizes = [tuple(int(v) for v in m["image_size0"]), tuple(int(v) for v in m["image_size1"])]
    notes = []
    for i, (w, h) in enumerate(sizes):
        if max(w, h) > max_size:
            notes.append(
                f"image{i} is {w}x{h} px: SIFT ran on a copy resized to {max_size} px long side "
                "(keypoints are reported in original pixels)"
            )
    return m, sizes, notes, t_match


def _print_pose(args: argparse.Namespace, res: dict[str, Any]) -> None:
    """The mode, inliers, pose (or why none), quality and warning lines."""
    if args.mode == "hybrid":
        print(
            f"mode: hybrid, solver {res['solver']} ({res['num_selected']} matches selected by the network's "
            f"scores" + (f", {res['ransac_iterations']} RANSAC iterations" if res["ransac_iterations"] else "") + ")"
        )
    print(f"inliers: {res['num_inliers']} / {res['num_matches']} (in front of both cameras: {res['num_cheirality']})")
    solver_pose = args.mode == "hybrid" and res["solver"] in ("poselib", "opencv")
    if res["success"]:
        print("E =\n" + _fmt_matrix(res["E"]))
        print("R =\n" + _fmt_matrix(res["R"]))
        print("t = " + " ".join(f"{v: .6f}" for v in res["t"]) + "   (X1 = R X0 + t, |t| = 1)")
        if solver_pose:
            print(f"pose: {res['solver']} LO-RANSAC on the matches the network ranks highest (--mode hybrid)")
        else:
            print(
                "pose: "
                + (
                    "refined on the trusted matches (nacnet.refine; --no-refine for the paper's linear pose)"
                    if res["refined"]
                    else "the weighted eight-point's (linear, the paper's)"
                )
            )
    else:
        print(f"no pose: {res['reason']}")
    if solver_pose:
        print(
            f"network quality score of its RANSAC-free pose: {res['quality']:.2f} (nacnet.quality; the hybrid's "
            f"pose is {res['solver']}'s, not scored)"
        )
    else:
        print(quality_text(res))
    if res["warning"]:
        print(f"warning: {res['warning']}")


def _print_gt_error(res: dict[str, Any], gt: dict[str, Any] | None) -> tuple[float, float] | None:
    """The pose error against ``--pairs``' ground truth (and the linear pose's), or None."""
    if gt is None:
        return None
    err = pose_error_vs_gt(res, gt["R"], gt["t"])
    tail = "" if res["success"] else " (failure: counted as 180 / 90 deg)"
    print(f"pose error vs ground truth ({gt['source']}): rotation {err[0]:.3f} deg, translation {err[1]:.3f} deg{tail}")
    if res["success"] and res["refined"]:
        el = pose_error_vs_gt({"success": True, "R": res["R_linear"], "t": res["t_linear"]}, gt["R"], gt["t"])
        print(f"  linear pose before refinement: rotation {el[0]:.3f} deg, translation {el[1]:.3f} deg")
    return err


def _write_viz(args: argparse.Namespace, viz_path: Path, m: dict[str, Any], res: dict[str, Any], K0, K1, err) -> None:
    from nacnet.viz import save_pair_figure  # lazy: matplotlib

    title = (
        f"nacnet{' hybrid' if args.mode == 'hybrid' else ''}: {res['num_inliers']} / {res['num_matches']} inliers"
        + (f", error R {err[0]:.2f} deg, t {err[1]:.2f} deg" if err is not None and res["success"] else "")
        + ("" if res["success"] else f" - no pose: {res['reason']}")
    )
    save_pair_figure(
        viz_path, args.img0, args.img1, m["kpts0"], m["kpts1"], res["inliers"], E=res["E"], K0=K0, K1=K1, title=title
    )
    print(f"wrote {viz_path}")


def _write_json(json_path: Path, args: argparse.Namespace, state: dict[str, Any]) -> None:
    """``--json``: the images, intrinsics, notes, the result (keys ``_JSON_KEYS``, and the hybrid
    keys with ``--mode hybrid``), the matches, the times and the ground truth."""
    from nacnet.hybrid import HYBRID_KEYS  # lazy (as nacnet.hybrid's own imports)

    res, m, sizes, gt, err = state["res"], state["m"], state["sizes"], state["gt"], state["err"]
    out = {
        "image0": str(args.img0),
        "image1": str(args.img1),
        "image_size0": list(sizes[0]),
        "image_size1": list(sizes[1]),
        "K0": np.asarray(state["K0"]).tolist(),
        "K1": np.asarray(state["K1"]).tolist(),
        "intrinsics": state["k_notes"],
        "notes": state["notes"],
        **{k: _jsonable(res[k]) for k in _JSON_KEYS},
        "mode": args.mode,
        **({k: _jsonable(res[k]) for k in HYBRID_KEYS if k != "mode"} if args.mode == "hybrid" else {}),
        "matches": {
            "kpts0": m["kpts0"].tolist(),
            "kpts1": m["kpts1"].tolist(),
            "inliers": res["inliers"].tolist(),
            "scores": res["scores"].round(6).tolist(),
        },
        "time_s": {"matching": state["t_match"], "pose": state["t_pose"]},
    }
    if gt is not None:
        out["ground_truth"] = {
            "source": gt["source"],
            "R": gt["R"].tolist(),
            "t": gt["t"].tolist(),
            "err_R_deg": err[0],
            "err_t_deg": err[1],
        }
    atomic_write_text(json_path, json.dumps(out, indent=1) + "\n")
    print(f"wrote {json_path}")


def _report(args: argparse.Namespace, state: dict[str, Any], rec: Any, timing: Any) -> tuple[float, float] | None:
    """Everything printed on stdout after the estimation; returns the ground-truth error."""
    res, sizes = state["res"], state["sizes"]
    print(f"images: {args.img0} ({sizes[0][0]}x{sizes[0][1]}) -> {args.img1} ({sizes[1][0]}x{sizes[1][1]})")
    for note in state["notes"]:
        print(f"note: {note}")
    k_notes = state["k_notes"]
    if k_notes[0] == k_notes[1]:
        print(f"intrinsics: {k_notes[0]}")
    else:
        print(f"intrinsics image0: {k_notes[0]}\nintrinsics image1: {k_notes[1]}")
    print(
        f"matches: {res['num_matches']} SIFT nearest-neighbour matches (unfiltered, max {args.max_keypoints} "
        "keypoints per image)"
    )
    _print_pose(args, res)
    err = _print_gt_error(res, state["gt"])
    print(
        f"time: matching {state['t_match']:.2f} s, network + pose {state['t_pose']:.3f} s"
        + (f" (of which PoseLib {res['time_ransac_s']:.3f} s)" if args.mode == "hybrid" else "")
    )
    if rec is not None:
        print(timing.summary(rec, "time per stage (ms; --verbose)"))
    return err


def run(args: argparse.Namespace) -> int:
    """``nacnet estimate``: checks, intrinsics, model, matching, estimation, report, files."""
    # cheap checks first: a missing image or a bad flag is reported before torch is imported
    json_path, viz_path = _check_arguments(args)

    from nacnet import timing  # lazy (as the next): torch, after the cheap checks
    from nacnet.api import estimate_relative_pose

    K0, K1, k_note, gt = _intrinsics_and_gt(args)
    model = load_model(args.weights, args.device, args.precision)
    rec = timing.begin() if args.verbose else None
    m, sizes, notes, t_match = _match(args, timing)
    k_notes = [k_note] * 2
    if K0 is None:
        K0, n0 = approximate_intrinsics(args.img0, sizes[0])
        K1, n1 = approximate_intrinsics(args.img1, sizes[1])
        k_notes = [n0, n1]
    t0 = time.perf_counter()
    # the matcher's Lowe ratios and mutual-NN flags: read by a side-information model, ignored otherwise
    res = estimate_relative_pose(
        m["kpts0"],
        m["kpts1"],
        K0,
        K1,
        model=model,
        seed=args.seed,
        ratios=m["ratios"],
        mutual=m["mutual"],
        refine=not args.no_refine,
        min_quality=args.min_quality,
        mode=args.mode,
    )
    t_pose = time.perf_counter() - t0
    if rec is not None:
        timing.end(rec)
    state = dict(res=res, m=m, sizes=sizes, notes=notes, k_notes=k_notes, gt=gt, K0=K0, K1=K1)
    state.update(t_match=t_match, t_pose=t_pose)
    state["err"] = err = _report(args, state, rec, timing)
    if viz_path is not None:
        _write_viz(args, viz_path, m, res, K0, K1, err)
    if json_path is not None:
        _write_json(json_path, args, state)
    if not res["success"]:
        print(f"nacnet estimate: no pose: {res['reason']}", file=sys.stderr)
        return 1
    return 0
