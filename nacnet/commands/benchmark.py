"""``nacnet benchmark``: pose accuracy, time and memory of nacnet and the classical baselines.

Example::

    nacnet benchmark --data ../shared/data/lund_door \\
        --methods opencv-ransac,opencv-magsac,poselib,nacnet --out results/lund_door

writes ``results.md`` (the table, also printed), ``results.json`` (summaries and per-pair
errors) and ``curves.png`` (cumulative pose-error curves) into ``--out``. See
:mod:`nacnet.eval.benchmark` and ``docs/benchmark.md``.
"""

from __future__ import annotations

import argparse
import shlex
import sys

from nacnet.io import check_output_dir

HELP = "benchmark nacnet and classical estimators (OpenCV RANSAC/USAC/MAGSAC++, PoseLib) on image pairs"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from nacnet.eval import baselines
    from nacnet.eval.benchmark import METHODS

    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = (
        "methods: " + ", ".join(METHODS) + " ('classical' or 'all' expand)\n"
        "default thresholds (px, ratio-filtered input): "
        + ", ".join(f"{m} {v:g}" for m, v in baselines.DEFAULT_THRESHOLDS_PX.items())
        + "\n  (unfiltered input: "
        + ", ".join(f"{m} {v:g}" for m, v in baselines.DEFAULT_THRESHOLDS_PX_UNFILTERED.items())
        + "); opencv-magsac's is MAGSAC++'s maximum noise scale."
    )
    parser.add_argument(
        "--data",
        action="append",
        required=True,
        metavar="PATH",
        help="image-pair folder (pairs.txt + images; a folder of such folders means all of "
        "them) or OANet-layout HDF5 test file; repeatable",
    )
    parser.add_argument(
        "--methods",
        default="classical",
        metavar="LIST",
        help="comma-separated methods (default: classical = every OpenCV method and poselib)",
    )
    parser.add_argument(
        "--out",
        required=True,
        metavar="DIR",
        help="output folder: results.md, results.json, curves.png, pairs/ (resume store)",
    )
    parser.add_argument(
        "--weights",
        default=None,
        metavar="NAME_OR_PATH",
        help="nacnet weights: a shipped name, a .pt path or an official NACNet .ckpt (default: the shipped default)",
    )
    parser.add_argument("--device", default="cpu", help="torch device of the network (default cpu)")
    parser.add_argument(
        "--precision",
        choices=("auto", "fp32", "bf16"),
        default="auto",
        help="network precision (default auto: bf16 where the device has bf16 matrix instructions, else fp32)",
    )
    parser.add_argument(
        "--compile", action="store_true", help="torch.compile the network (one-time compile, then faster per pair)"
    )
    parser.add_argument(
        "--threshold",
        default=None,
        metavar="PX|METHOD=PX,...",
        help="pixel threshold override: one number for every thresholded method, or "
        "method=px pairs (e.g. opencv-magsac=1,poselib=0.5)",
    )
    parser.add_argument(
        "--sweep",
        action="store_true",
        help="also run each classical method at every sweep threshold and report the best per set",
    )
    parser.add_argument(
        "--sweep-thresholds",
        default=",".join(f"{v:g}" for v in baselines.SWEEP_THRESHOLDS_PX),
        metavar="PX,...",
        help="thresholds of --sweep (default %(default)s px)",
    )
    parser.add_argument(
        "--ratio",
        type=float,
        default=baselines.RATIO_THRESHOLD,
        help="Lowe ratio of the ratio-test filter (default %(default)s)",
    )
    parser.add_argument(
        "--classical-input",
        choices=("ratio", "all"),
        default="ratio",
        help="matches given to the classical methods: ratio-test filtered (default) or all",
    )
    parser.add_argument(
        "--nacnet-input",
        choices=("ratio", "all"),
        default="all",
        help="matches given to nacnet: all (default, the lineage's protocol) or ratio-filtered",
    )
    parser.add_argument("--max-pairs", type=int, default=None, metavar="N", help="only the first N pairs of each set")
    parser.add_argument("--seed", type=int, default=0, help="random seed (PoseLib's RANSAC; default 0)")
    parser.add_argument("--opencv-max-iters", type=int, default=1000, help="OpenCV RANSAC maxIters (default 1000)")
    parser.add_argument("--opencv-prob", type=float, default=0.999, help="OpenCV RANSAC confidence (default 0.999)")
    parser.add_argument(
        "--poselib-max-iters", type=int, default=None, help="PoseLib max_iterations (default: PoseLib's, 100000)"
    )
    parser.add_argument(
        "--torch-threads",
        type=int,
        default=1,
        help="torch.set_num_threads for the network (default 1, single-threaded as the classical "
        "methods; 0 leaves torch's default)",
    )
    parser.add_argument(
        "--assume-focal",
        type=float,
        default=None,
        metavar="PX",
        help="focal length (px) for inputs without intrinsics (HDF5 files lacking f1s/f2s), "
        "to convert the classical methods' pixel thresholds",
    )
    parser.add_argument(
        "--cache-dir", default=None, help="SIFT feature/match cache root (default $NACNET_CACHE or ~/.cache/nacnet)"
    )
    parser.add_argument(
        "--no-resume", action="store_true", help="recompute every pair instead of reusing the per-pair records in --out"
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.add_argument("--quiet", action="store_true", help="do not print the table")


def run(args: argparse.Namespace) -> int:
    from nacnet.eval.benchmark import BenchmarkConfig, run_benchmark

    sweep_ths = tuple(v for v in str(args.sweep_thresholds).split(",") if v.strip())
    config = BenchmarkConfig(
        methods=args.methods,
        thresholds_px=args.threshold,
        sweep=bool(args.sweep),
        sweep_thresholds_px=sweep_ths,
        ratio=args.ratio,
        classical_input=args.classical_input,
        nacnet_input=args.nacnet_input,
        weights=args.weights,
        device=args.device,
        precision=args.precision,
        compile=bool(args.compile),
        torch_threads=args.torch_threads or None,
        seed=args.seed,
        max_pairs=args.max_pairs,
        opencv_max_iters=args.opencv_max_iters,
        opencv_prob=args.opencv_prob,
        poselib_max_iters=args.poselib_max_iters,
        cache_dir=args.cache_dir,
        assume_focal_px=args.assume_focal,
        resume=not args.no_resume,
        progress=not args.no_progress,
    )
    check_output_dir(args.out, "--out")
    argv = sys.argv[1:]
    if "benchmark" in argv:  # the real command line
        command = "nacnet " + " ".join(shlex.quote(a) for a in argv[argv.index("benchmark") :])
    else:  # called as nacnet.cli.main(argv): rebuild it from the parsed arguments
        command = "nacnet benchmark " + " ".join(
            f"--{k.replace('_', '-')} {shlex.quote(str(v))}" if not isinstance(v, bool) else f"--{k.replace('_', '-')}"
            for k, v in sorted(vars(args).items())
            if k not in ("command", "debug") and v not in (None, False)
        )
    result = run_benchmark(args.data, config, out_dir=args.out, command=command)
    if not args.quiet:
        print(result["markdown"])
    print(f"wrote {args.out}/results.md, results.json, curves.png", file=sys.stderr)
    return 0
