"""A training set from a folder of photos: reconstruct with pycolmap, check every pair, write a set.

:func:`build_photo_set` (CLI: ``nacnet prepare --from photos DIR --out SET``) does, on the CPU:

1. **Images**: every image file under ``DIR`` (``DIR/images/`` when that folder exists), names
   relative to it. At least 2 are needed.
2. **Cameras**: ``camera="shared"`` (default) gives one camera per device, i.e. per (EXIF make,
   model, focal length, image size); images without EXIF make/model share one camera per image
   size (one unknown device; use ``"per-image"`` for internet photos from many cameras).
   ``"per-image"``: one camera each. Intrinsics start from EXIF where present (COLMAP's own
   EXIF reader and sensor database), else focal = 1.2 x the long side; model SIMPLE_RADIAL.
3. **SfM** with pycolmap: SIFT extraction (long side at most ``max_side``), exhaustive or
   sequential matching with geometric verification, incremental mapping; the largest model is
   kept. Then undistortion to pinhole cameras (``pycolmap.undistort_images``, long side at most
   ``max_side``, JPEG quality 92): these undistorted images are the set's ``images/``.
4. **Pairs** (:class:`PairSelection`): every two registered images with relative rotation
   <= ``max_rotation_deg``, baseline / scene depth >= ``min_baseline`` and covisibility >=
   ``min_covisibility`` (min over both directions of the share of one view's 3D points that
   project inside the other view), the defaults of ``../shared/data``.
5. **Pseudo-GT check** per pair (:mod:`nacnet.data.pose_check`), on the stored images, independent
   of the reconstruction's matches: kept only when PoseLib's pose from the two images agrees
   (:class:`~nacnet.data.pose_check.CheckRule`). A null test against perturbed poses over the
   kept pairs goes into ``verify.json``.

Output folder ``SET`` (the format of ``../shared/data/<set>/``): ``images/``, ``pairs.txt`` (38
columns, ``T_0to1`` maps camera-0 to camera-1 coordinates, K in OpenCV pixel convention: COLMAP's
principal point - 0.5), ``pairs_meta.jsonl``, ``verify.json``, ``README.md`` (source, settings,
unregistered images and dropped pairs with reasons), and ``colmap/`` (``database.db``,
``sparse/`` the model, ``undistorted/``, ``settings.json``): a second run reuses every finished
stage (features, matches, model, undistortion) and only redoes pair selection and checks, which
are cheap and cached (SIFT cache of :mod:`nacnet.data.matching`).
"""

from __future__ import annotations

import json
import os
import shutil
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from nacnet.data.matching import DEFAULT_MAX_KEYPOINTS
from nacnet.data.photo_pairs import (  # re-exported: public names of this module (pairs, check)
    PairSelection,
    _reason_class,  # noqa: F401 (used by nacnet.data.registry)
    _View,  # noqa: F401 (used by the tests)
    _views,
    check_pairs,
    select_candidates,
)
from nacnet.data.photo_report import (  # re-exported: PhotoSetSummary
    PhotoSetSummary,
    _fmt,  # noqa: F401 (used by nacnet.data.registry)
    _readme,
    set_files,
)
from nacnet.data.photo_sfm import (  # re-exported: public names of this module (images, SfM)
    DEFAULT_MAX_SIDE,
    IMAGE_SUFFIXES,
    JPEG_QUALITY,
    WORK_DIR,
    CameraMode,
    Matcher,
    _largest_model,  # noqa: F401 (used by nacnet.data.registry)
    _pycolmap,
    camera_groups,
    find_images,
    reconstruct,
)
from nacnet.data.pose_check import CheckRule, null_test
from nacnet.data.prepare import prepare_from_pairs
from nacnet.io import atomic_path, atomic_write_bytes, atomic_write_text

SETTINGS_FILE = "settings.json"
_SETTINGS_VERSION = 1

__all__ = [
    "DEFAULT_MAX_SIDE",
    "IMAGE_SUFFIXES",
    "JPEG_QUALITY",
    "SETTINGS_FILE",
    "WORK_DIR",
    "PairSelection",
    "PhotoSetSummary",
    "build_photo_set",
    "camera_groups",
    "check_pairs",
    "clear_exif_orientation",
    "find_images",
    "reconstruct",
    "select_candidates",
    "settings_of",
]


# --------------------------------------------------------------------------------------------
# the set


def clear_exif_orientation(path: str | os.PathLike) -> bool:
    """Set the EXIF ``Orientation`` tag (0x0112) of a JPEG file to 1 (as stored), in place.

    pycolmap reconstructs and undistorts the pixels as stored and copies the source's EXIF into
    the undistorted JPEG, but ``cv2.imread`` (every nacnet reader) and image viewers apply the
    tag: an image tagged 6 or 8 (a phone held upright) would be read rotated by 90 deg against
    its K and pose. Only the two bytes of the tag's value change (the pixels and every other byte
    stay), so a set rebuilt from the registry gets identical files. The write is atomic.

    Returns:
        True when the tag was changed; False when the file is not a JPEG, has no EXIF
        Orientation tag in IFD0, or it is already 1.
    """
    path = Path(path)
    data = bytearray(path.read_bytes())
    if data[:2] != b"\xff\xd8":
        return False
    i = 2
    while i + 4 <= len(data) and data[i] == 0xFF:
        marker = data[i + 1]
        if marker in (0xD9, 0xDA):  # end of image / start of scan: no more metadata segments
            return False
        seg_end = i + 2 + int.from_bytes(data[i + 2 : i + 4], "big")
        if marker == 0xE1 and data[i + 4 : i + 10] == b"Exif\x00\x00":
            t = i + 10  # TIFF header
            order = {b"II": "little", b"MM": "big"}.get(bytes(data[t : t + 2]))
            if order is None:
                return False
            ifd = t + int.from_bytes(data[t + 4 : t + 8], order)
            if ifd + 2 > seg_end:
                return False
            for k in range(int.from_bytes(data[ifd : ifd + 2], order)):
                e = ifd + 2 + 12 * k
                if e + 12 > seg_end:
                    return False
                if int.from_bytes(data[e : e + 2], order) != 0x0112:
                    continue
                if int.from_bytes(data[e + 2 : e + 4], order) != 3 or int.from_bytes(data[e + 8 : e + 10], order) == 1:
                    return False  # not a SHORT (malformed), or already 1
                data[e + 8 : e + 10] = (1).to_bytes(2, order)
                atomic_write_bytes(path, bytes(data))
                return True
            return False
        i = seg_end
    return False


def _check_out(out: Path, folder: Path) -> None:
    if out.exists() and not out.is_dir():
        raise NotADirectoryError(f"--out must be a folder, got a file: {out}")
    if out.resolve() == folder.resolve():
        raise ValueError(f"--out must differ from the photo folder ({folder})")
    if out.is_dir() and any(out.iterdir()) and not (out / WORK_DIR / SETTINGS_FILE).is_file():
        raise ValueError(
            f"output folder {out} exists and is not a set built by nacnet prepare --from photos "
            "(no colmap/settings.json): give a new or empty folder"
        )
    if not out.parent.exists():
        raise FileNotFoundError(f"parent folder of the output does not exist: {out.parent}")


def _check_args(matcher: Any, camera: Any, max_side: Any, max_keypoints: Any) -> None:
    """ValueError on a bad ``matcher``, ``camera``, ``max_side`` or ``max_keypoints`` of :func:`build_photo_set`."""
    if matcher not in ("exhaustive", "sequential"):
        raise ValueError(f"matcher: expected 'exhaustive' or 'sequential', got {matcher!r}")
    if camera not in ("shared", "per-image"):
        raise ValueError(f"camera: expected 'shared' or 'per-image', got {camera!r}")
    if isinstance(max_side, bool) or not isinstance(max_side, (int, np.integer)) or max_side < 64:
        raise ValueError(f"max_side: expected an integer >= 64 (px), got {max_side!r}")
    if isinstance(max_keypoints, bool) or not isinstance(max_keypoints, (int, np.integer)) or max_keypoints < 1:
        raise ValueError(f"max_keypoints: expected a positive integer, got {max_keypoints!r}")


def _settings(
    names: list[str],
    *,
    matcher: Matcher,
    max_side: int,
    camera: CameraMode,
    seed: int,
    mapper_options: dict[str, float] | None,
    sift_max_features: int | None,
) -> dict[str, Any]:
    """The reconstruction settings of a set (``colmap/settings.json``); ValueError on a bad
    ``sift_max_features``."""
    settings = {
        "version": _SETTINGS_VERSION,
        "images": names,
        "matcher": matcher,
        "max_side": int(max_side),
        "camera": camera,
        "seed": int(seed),
    }
    if mapper_options:  # recorded only when given, so sets built before the option still resume
        settings["mapper"] = {str(k): float(v) for k, v in sorted(mapper_options.items())}
    if sift_max_features is not None:
        if isinstance(sift_max_features, bool) or int(sift_max_features) != sift_max_features or sift_max_features < 64:
            raise ValueError(f"sift_max_features: expected an integer >= 64 or None, got {sift_max_features!r}")
        settings["sift_max_features"] = int(sift_max_features)
    return settings


def _write_settings(out: Path, work: Path, settings: dict[str, Any]) -> None:
    """Write ``settings`` to ``work/settings.json`` (atomic); ValueError when a previous run of
    ``out`` recorded other settings."""
    if (work / SETTINGS_FILE).is_file():
        old = json.loads((work / SETTINGS_FILE).read_text())
        diff = sorted(k for k in set(settings) | set(old) if old.get(k) != settings.get(k))
        if diff:
            raise ValueError(
                f"{out} was built with other settings ({', '.join(diff)} differ): give another --out, "
                "or delete the folder to rebuild"
            )
    work.mkdir(parents=True, exist_ok=True)
    atomic_write_text(work / SETTINGS_FILE, json.dumps(settings, indent=1))


def _copy_images(views: dict[int, Any], work: Path, img_out: Path) -> None:
    """The undistorted images of the registered views under ``img_out/<name>`` (copied through a
    temporary file, EXIF orientation cleared; a file of the same size is kept)."""
    for v in views.values():
        src = work / "undistorted" / "images" / v.name
        dst = img_out / v.name
        if not dst.is_file() or dst.stat().st_size != src.stat().st_size:
            with atomic_path(dst) as tmp:
                shutil.copyfile(src, tmp)
                clear_exif_orientation(tmp)  # the pixels as stored, as the model has them


def build_photo_set(
    folder: str | os.PathLike,
    out: str | os.PathLike,
    *,
    matcher: Matcher = "exhaustive",
    max_side: int = DEFAULT_MAX_SIDE,
    camera: CameraMode = "shared",
    selection: PairSelection = PairSelection(),
    rule: CheckRule = CheckRule(),
    seed: int = 0,
    cache_dir: str | os.PathLike | None = None,
    progress: bool = True,
    log: Callable[[str], None] = print,
    hdf5: bool = False,
    max_keypoints: int = DEFAULT_MAX_KEYPOINTS,
    mapper_options: dict[str, float] | None = None,
    sift_max_features: int | None = None,
) -> PhotoSetSummary:
    """Reconstruct a photo folder and write a checked image-pair set (see the module docstring).

    Args:
        folder: the photos (``folder/images/`` if present, else ``folder``; subfolders included).
        out: the set folder to write (created; a previous run's folder is resumed).
        matcher: ``"exhaustive"`` (every pair; unordered photos) or ``"sequential"`` (video
            frames / ordered sequences, by file-name order).
        max_side: long side (px) of the images SIFT sees and of the stored undistorted images.
        camera: ``"shared"`` (one camera per device) or ``"per-image"``.
        selection: candidate-pair criteria; rule: pseudo-GT check thresholds.
        seed: the mapper's random seed.
        cache_dir: SIFT cache of the pair checks (default ``$NACNET_CACHE`` or ``~/.cache/nacnet``).
        hdf5: also write ``out/<name>-sift-<max_keypoints>.hdf5``, the OANet layout of the kept
            pairs (:func:`nacnet.data.prepare.prepare_from_pairs`: SIFT nearest-neighbour matches).
        max_keypoints: SIFT keypoints per image of that file (lineage: 2000).
        mapper_options: overrides of ``pycolmap.IncrementalMapperOptions`` (see
            :func:`reconstruct`); part of the reconstruction settings.
        sift_max_features: SIFT keypoints per image of the reconstruction (None: pycolmap's
            8192); part of the reconstruction settings.
    Returns:
        a :class:`PhotoSetSummary`.
    Raises:
        ValueError: fewer than 2 images, no reconstruction (unrelated pictures), no pair kept,
            bad arguments, an output folder built with other reconstruction settings.
    """
    _check_args(matcher, camera, max_side, max_keypoints)
    folder, out = Path(folder), Path(out)
    root, names = find_images(folder, exclude=out)
    _check_out(out, folder)
    work = out / WORK_DIR
    settings = _settings(
        names,
        matcher=matcher,
        max_side=max_side,
        camera=camera,
        seed=seed,
        mapper_options=mapper_options,
        sift_max_features=sift_max_features,
    )
    _write_settings(out, work, settings)

    summary = PhotoSetSummary(out=out, images=len(names))
    t_start = time.perf_counter()
    und_model = reconstruct(
        root,
        names,
        work,
        matcher=matcher,
        max_side=max_side,
        camera=camera,
        seed=seed,
        progress=progress,
        log=log,
        times=summary.times,
        reused=summary.reused,
        mapper_options=mapper_options,
        sift_max_features=sift_max_features,
    )
    rec = _pycolmap().Reconstruction(str(und_model))
    views = _views(rec)
    summary.registered = len(views)
    registered = {v.name for v in views.values()}
    summary.unregistered = [n for n in names if n not in registered]

    # images: the undistorted ones, under out/images/<name>
    img_out = out / "images"
    _copy_images(views, work, img_out)

    # pairs
    t0 = time.perf_counter()
    cands, sel_log = select_candidates(views, selection)
    summary.candidates = len(cands)
    kept, dropped, checked = check_pairs(
        views, cands, rule, img_out, cache_dir=cache_dir, seed=seed, progress=progress, dropped_counts=summary.dropped
    )
    summary.times["pair check"] = time.perf_counter() - t0
    summary.kept = len(kept)
    if not kept:
        reasons = "; ".join(f"{n} x {r}" for r, n in sorted(summary.dropped.items())) or "no candidate pair"
        raise ValueError(
            f"no pair of {folder} passed the selection and the pseudo-GT check "
            f"({len(views)} images registered, {len(cands)} candidate pairs: {reasons}); selection log "
            f"{sel_log}"
        )
    summary.null_test = null_test(checked, seed=seed)

    # files
    lines, meta, verify = set_files(views, kept, dropped, rule, summary.null_test, len(cands))
    atomic_write_text(out / "pairs.txt", "\n".join(lines) + "\n")
    atomic_write_text(out / "pairs_meta.jsonl", "".join(json.dumps(m) + "\n" for m in meta))
    atomic_write_text(out / "verify.json", json.dumps(verify, indent=1))
    summary.times["total"] = time.perf_counter() - t_start
    atomic_write_text(
        out / "README.md",
        _readme(folder, out, root, names, views, summary, sel_log, selection, rule, verify, dropped, settings, rec),
    )
    if hdf5:
        summary.hdf5 = out / f"{out.name}-sift-{int(max_keypoints)}.hdf5"
        prepare_from_pairs(
            out, summary.hdf5, max_keypoints=max_keypoints, cache_dir=cache_dir, progress=progress, overwrite=True
        )
    return summary


def settings_of(out: str | os.PathLike) -> dict[str, Any]:
    """The reconstruction settings a set folder was built with (``colmap/settings.json``)."""
    return json.loads((Path(out) / WORK_DIR / SETTINGS_FILE).read_text())
