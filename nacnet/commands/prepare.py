"""``nacnet prepare``: write an OANet-layout HDF5 file from your own photos.

Examples::

    nacnet prepare --from pairs /data/my_set --out my_set-sift-2000.hdf5
    nacnet prepare --from colmap /data/scene/sparse/0 --images /data/scene/images \\
        --out scene-sift-2000.hdf5 --min-covisibility 100 --max-pairs-per-image 10
    nacnet prepare --from photos /data/my_photos --out ~/sets/my_scene [--format hdf5]
    nacnet prepare --from photos ../shared/data/photos/bundler_et --out ~/sets/bundler_et \
        --model datasets/scenes/bundler_et          # reuse a committed model: no SfM
    nacnet prepare --from registry datasets --out ~/.cache/nacnet/registry_sets   # every set

``--from pairs/colmap`` write an OANet-layout HDF5 file, read by
:class:`nacnet.data.oanet_hdf5.OANetHDF5Dataset` (and by OANet-style code). ``--from photos``
reconstructs a photo folder with pycolmap (:mod:`nacnet.data.photos`) and writes an image-pair
set folder (the format of ``../shared/data``), plus with ``--format hdf5`` the OANet-layout file
of its pairs (``SET/<name>-sift-<k>.hdf5``); ``--model datasets/scenes/<name>`` reuses a
committed registry entry instead of running SfM, ``--export-entry NAME`` writes one after an SfM
build. ``--from registry`` builds every scene of the scene registry (:mod:`nacnet.data.registry`)
without SfM. See ``docs/data.md``.
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

# The nacnet.data imports of this module are inside the functions on purpose: ``nacnet --help``
# imports every command module (nacnet.cli), and nacnet.data pulls in torch and OpenCV
# (tests/test_cli_estimate.py checks that the CLI starts without torch).

HELP = (
    "write an OANet-layout HDF5 training/test file from an image-pair folder or a COLMAP reconstruction, "
    "or an image-pair set (pseudo-GT, checked) from a folder of photos"
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The flags of ``nacnet prepare``: the source and output, the matching options, and the
    ``--from photos`` and ``--from registry`` groups."""
    _add_source_arguments(parser)
    _add_photos_arguments(parser.add_argument_group("--from photos"))
    _add_registry_arguments(parser.add_argument_group("--from registry"))


def _add_source_arguments(parser: argparse.ArgumentParser) -> None:
    """``--from``, the input, ``--out`` and the options of ``--from pairs / colmap`` (SIFT, cache)."""
    from nacnet.data.matching import DEFAULT_MAX_KEYPOINTS, MAX_IMAGE_SIZE  # lazy: see the note at the top

    parser.add_argument(
        "--from",
        dest="source",
        choices=("pairs", "colmap", "photos", "registry"),
        required=True,
        help="'pairs': a folder with pairs.txt (SuperGlue format: path0 path1 rot0 rot1 K0 K1 "
        "T_0to1) and the images; 'colmap': a COLMAP model folder (cameras, images, points3D); "
        "'photos': a folder of photos (DIR/images/ if present), reconstructed with pycolmap; "
        "'registry': the scene registry folder (datasets/): builds every set, no SfM",
    )
    parser.add_argument(
        "input",
        metavar="PATH",
        help="the image-pair folder, the COLMAP model folder, the photo folder or the registry folder",
    )
    parser.add_argument(
        "--out",
        required=True,
        metavar="FILE.hdf5|SET",
        help="output file; --from photos: the set folder (a second run resumes it); --from registry: "
        "the folder that receives one set folder per scene",
    )
    parser.add_argument("--images", metavar="DIR", help="--from colmap: folder the model's image names are relative to")
    parser.add_argument(
        "--pairs-file",
        metavar="FILE",
        help="--from pairs: a pairs file other than PATH/pairs.txt (image paths relative to PATH)",
    )
    parser.add_argument(
        "--max-keypoints",
        type=int,
        default=DEFAULT_MAX_KEYPOINTS,
        help="SIFT keypoints per image (default: %(default)s, the lineage's SIFT-2000)",
    )
    parser.add_argument(
        "--min-covisibility",
        type=int,
        default=50,
        help="--from colmap: minimum number of 3D points seen by both images (default: %(default)s)",
    )
    parser.add_argument(
        "--max-pairs-per-image",
        type=int,
        default=None,
        help="--from colmap / photos: at most this many pairs per image, most co-visible first; "
        "0 = no limit (default: 20 for --from colmap, no limit for --from photos)",
    )
    parser.add_argument(
        "--max-size",
        type=int,
        default=MAX_IMAGE_SIZE,
        help="downscale images whose long side exceeds this for SIFT (default: %(default)s px)",
    )
    parser.add_argument(
        "--cache-dir", metavar="DIR", help="feature/match cache (default: $NACNET_CACHE or ~/.cache/nacnet)"
    )
    parser.add_argument("--overwrite", action="store_true", help="replace FILE.hdf5 if it exists")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def _add_photos_arguments(g: argparse._ArgumentGroup) -> None:
    """``--from photos``: reconstruction, pair selection, pseudo-GT check, registry entry."""
    g.add_argument(
        "--format",
        choices=("pairs", "hdf5"),
        default="pairs",
        help="'pairs': the set folder only (default); 'hdf5': also SET/<name>-sift-<k>.hdf5 (OANet layout)",
    )
    g.add_argument(
        "--matcher",
        choices=("exhaustive", "sequential"),
        default="exhaustive",
        help="exhaustive (unordered photos, default) or sequential (video frames, by name order)",
    )
    g.add_argument(
        "--max-side",
        type=int,
        default=1024,
        help="long side (px) for SIFT and of the stored undistorted images (default: %(default)s)",
    )
    g.add_argument(
        "--camera",
        choices=("shared", "per-image"),
        default="shared",
        help="shared: one camera per device (EXIF make/model/focal, else image size; default); "
        "per-image: one each (internet photos)",
    )
    g.add_argument(
        "--max-rotation",
        type=float,
        default=30.0,
        metavar="DEG",
        help="largest relative rotation of a pair (default: %(default)s)",
    )
    g.add_argument(
        "--min-baseline",
        type=float,
        default=0.01,
        help="smallest baseline / scene depth of a pair (default: %(default)s)",
    )
    g.add_argument(
        "--min-covis",
        type=float,
        default=0.3,
        help="smallest covisibility (share of one view's 3D points inside the other, min over both; "
        "default: %(default)s)",
    )
    g.add_argument(
        "--check-min-support",
        type=float,
        default=None,
        metavar="RATIO",
        help="pseudo-GT check: smallest support ratio (default: the measured rule, see docs/data.md)",
    )
    g.add_argument(
        "--check-max-rot-err",
        type=float,
        default=None,
        metavar="DEG",
        help="pseudo-GT check: also require the rotation to agree with PoseLib's within DEG "
        "(default: not checked; the measured rule uses the support ratio alone)",
    )
    g.add_argument("--seed", type=int, default=0, help="random seed of the mapper and the check (default 0)")
    g.add_argument(
        "--mapper-option",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a pycolmap IncrementalMapperOptions field (repeatable), e.g. for driving "
        "sequences init_min_tri_angle=4 init_max_forward_motion=1",
    )
    g.add_argument(
        "--sfm-max-features",
        type=int,
        default=None,
        metavar="N",
        help="SIFT keypoints per image of the reconstruction (default: pycolmap's 8192); exhaustive "
        "matching costs about N^2 per pair",
    )
    g.add_argument(
        "--model",
        metavar="ENTRY",
        help="reuse a committed registry entry (datasets/scenes/<name>): no SfM, the entry's poses and "
        "pairs exactly (the selection and check options are then not used)",
    )
    g.add_argument(
        "--export-entry",
        metavar="NAME",
        help="after the SfM build, write the registry entry datasets/scenes/NAME (see --registry)",
    )
    g.add_argument(
        "--registry", metavar="DIR", help="registry folder for --export-entry (default: the repository's datasets/)"
    )


def _add_registry_arguments(r: argparse._ArgumentGroup) -> None:
    """``--from registry``: which scenes, and the shared data root."""
    r.add_argument(
        "--scenes", metavar="NAMES", help="comma-separated scene names (default: every scene and the wide-baseline set)"
    )
    r.add_argument(
        "--shared-data",
        metavar="DIR",
        help="the shared data root (default: $NACNET_SHARED_DATA or ../shared/data beside the repository)",
    )


def _run_photos(args: argparse.Namespace) -> int:
    from nacnet.data.photos import PairSelection, build_photo_set  # lazy: see the note at the top
    from nacnet.data.pose_check import CheckRule

    for flag, given in (("--images", args.images is not None), ("--pairs-file", args.pairs_file is not None)):
        if given:
            raise ValueError(f"{flag} is not used by --from photos")
    if args.max_side < 64:
        raise ValueError(f"--max-side must be at least 64 px, got {args.max_side}")
    if args.model is not None:
        from nacnet.data.registry import build_scene  # lazy: see the note at the top

        entry = Path(args.model)
        if not (entry / "entry.json").is_file():
            raise FileNotFoundError(
                f"--model: no registry entry at {entry} (expected datasets/scenes/<name> with entry.json)"
            )
        if args.export_entry is not None:
            raise ValueError("--export-entry writes an entry from an SfM build; with --model nothing is rebuilt")
        out = build_scene(entry.name, args.out, registry=entry.parent.parent, photo_folder=args.input)
        print(f"wrote {out} from the registry entry {entry} (no SfM)")
        return 0
    if args.max_pairs_per_image is not None and args.max_pairs_per_image < 0:
        raise ValueError(f"--max-pairs-per-image must be >= 0 (0 = no limit), got {args.max_pairs_per_image}")
    selection = PairSelection(
        max_rotation_deg=args.max_rotation,
        min_baseline=args.min_baseline,
        min_covisibility=args.min_covis,
        max_pairs_per_image=args.max_pairs_per_image or None,
    )
    rule = CheckRule()
    if args.check_min_support is not None:
        rule = replace(rule, min_support_ratio=args.check_min_support)
    if args.check_max_rot_err is not None:
        rule = replace(rule, max_err_R=args.check_max_rot_err)
    mapper = {}
    for item in args.mapper_option:
        key, sep, value = item.partition("=")
        try:
            mapper[key.strip()] = float(value)
        except ValueError:
            sep = ""
        if not sep or not key.strip():
            raise ValueError(f"--mapper-option: expected KEY=NUMBER, got {item!r}")
    summary = build_photo_set(
        args.input,
        args.out,
        matcher=args.matcher,
        max_side=args.max_side,
        camera=args.camera,
        selection=selection,
        rule=rule,
        seed=args.seed,
        cache_dir=args.cache_dir,
        progress=not args.no_progress,
        hdf5=args.format == "hdf5",
        max_keypoints=args.max_keypoints,
        mapper_options=mapper or None,
        sift_max_features=args.sfm_max_features,
    )
    for line in summary.lines():
        print(line)
    if args.export_entry is not None:
        from nacnet.data.registry import default_registry, export_entry  # lazy: see the note at the top

        d = export_entry(args.out, args.registry or default_registry(), args.export_entry, args.input)
        print(f"wrote the registry entry {d} (add its record to registry.json: kind, role, source, licence)")
    return 0


def _run_registry(args: argparse.Namespace) -> int:
    from nacnet.data.registry import build_registry  # lazy: see the note at the top

    scenes = [s.strip() for s in args.scenes.split(",") if s.strip()] if args.scenes else None
    done = build_registry(
        args.out, registry=args.input, shared_data=args.shared_data, scenes=scenes, progress=not args.no_progress
    )
    for name, path in done.items():
        print(f"{name}: {path}")
    return 0


def run(args: argparse.Namespace) -> int:
    from nacnet.data.prepare import prepare_from_colmap, prepare_from_pairs  # lazy: see the note at the top

    if args.max_keypoints < 1:
        raise ValueError(f"--max-keypoints must be positive, got {args.max_keypoints}")
    if args.max_size < 1:
        raise ValueError(f"--max-size must be positive, got {args.max_size}")
    if args.source == "photos":
        return _run_photos(args)
    if args.source == "registry":
        return _run_registry(args)
    common = dict(
        max_keypoints=args.max_keypoints,
        max_size=args.max_size,
        cache_dir=args.cache_dir,
        progress=not args.no_progress,
        overwrite=args.overwrite,
    )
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
        per_image = 20 if args.max_pairs_per_image is None else args.max_pairs_per_image
        if per_image < 0:
            raise ValueError(f"--max-pairs-per-image must be >= 0 (0 = no limit), got {per_image}")
        summary = prepare_from_colmap(
            args.input,
            args.images,
            args.out,
            min_covisibility=args.min_covisibility,
            max_pairs_per_image=per_image or None,
            **common,
        )
    for line in summary.lines():
        print(line)
    return 0
