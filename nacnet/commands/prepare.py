"""``nacnet prepare``: write an OANet-layout HDF5 file from your own photos.

Examples::

    nacnet prepare --from pairs /data/my_set --out my_set-sift-2000.hdf5
    nacnet prepare --from colmap /data/scene/sparse/0 --images /data/scene/images \\
        --out scene-sift-2000.hdf5 --min-covisibility 100 --max-pairs-per-image 10

The output is read by :class:`nacnet.data.oanet_hdf5.OANetHDF5Dataset` (and by OANet-style
code); see ``docs/data.md``.
"""

from __future__ import annotations

import argparse

HELP = "write an OANet-layout HDF5 training/test file from an image-pair folder or a COLMAP reconstruction"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from nacnet.data.matching import DEFAULT_MAX_KEYPOINTS, MAX_IMAGE_SIZE

    parser.add_argument("--from", dest="source", choices=("pairs", "colmap"), required=True,
                        help="'pairs': a folder with pairs.txt (SuperGlue format: path0 path1 rot0 rot1 K0 K1 "
                             "T_0to1) and the images; 'colmap': a COLMAP model folder (cameras, images, points3D)")
    parser.add_argument("input", metavar="PATH", help="the image-pair folder, or the COLMAP model folder")
    parser.add_argument("--out", required=True, metavar="FILE.hdf5", help="output file")
    parser.add_argument("--images", metavar="DIR", help="--from colmap: folder the model's image names are relative to")
    parser.add_argument("--pairs-file", metavar="FILE",
                        help="--from pairs: a pairs file other than PATH/pairs.txt (image paths relative to PATH)")
    parser.add_argument("--max-keypoints", type=int, default=DEFAULT_MAX_KEYPOINTS,
                        help="SIFT keypoints per image (default: %(default)s, the lineage's SIFT-2000)")
    parser.add_argument("--min-covisibility", type=int, default=50,
                        help="--from colmap: minimum number of 3D points seen by both images (default: %(default)s)")
    parser.add_argument("--max-pairs-per-image", type=int, default=20,
                        help="--from colmap: at most this many pairs per image, most co-visible first; "
                             "0 = no limit (default: %(default)s)")
    parser.add_argument("--max-size", type=int, default=MAX_IMAGE_SIZE,
                        help="downscale images whose long side exceeds this for SIFT (default: %(default)s px)")
    parser.add_argument("--cache-dir", metavar="DIR", help="feature/match cache (default: $NACNET_CACHE or ~/.cache/nacnet)")
    parser.add_argument("--overwrite", action="store_true", help="replace FILE.hdf5 if it exists")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def run(args: argparse.Namespace) -> int:
    from nacnet.data.prepare import prepare_from_colmap, prepare_from_pairs

    if args.max_keypoints < 1:
        raise ValueError(f"--max-keypoints must be positive, got {args.max_keypoints}")
    if args.max_size < 1:
        raise ValueError(f"--max-size must be positive, got {args.max_size}")
    common = dict(max_keypoints=args.max_keypoints, max_size=args.max_size, cache_dir=args.cache_dir,
                  progress=not args.no_progress, overwrite=args.overwrite)
    if args.source == "pairs":
        if args.images is not None:
            raise ValueError("--images is for --from colmap; image paths of --from pairs come from the pairs file")
        summary = prepare_from_pairs(args.input, args.out, pairs_file=args.pairs_file, **common)
    else:
        if args.images is None:
            raise ValueError("--from colmap needs --images DIR (the folder the model's image names are relative to)")
        if args.pairs_file is not None:
            raise ValueError("--pairs-file is for --from pairs; --from colmap chooses pairs by co-visibility")
        if args.min_covisibility < 1:
            raise ValueError(f"--min-covisibility must be positive, got {args.min_covisibility}")
        if args.max_pairs_per_image < 0:
            raise ValueError(f"--max-pairs-per-image must be >= 0 (0 = no limit), got {args.max_pairs_per_image}")
        summary = prepare_from_colmap(args.input, args.images, args.out, min_covisibility=args.min_covisibility,
                                      max_pairs_per_image=args.max_pairs_per_image or None, **common)
    for line in summary.lines():
        print(line)
    return 0
