"""Photo sets, steps 1-3 (:mod:`nacnet.data.photos`): the images of a photo folder, their camera
groups and the pycolmap reconstruction (SIFT, matching, incremental mapping, undistortion).

:func:`find_images` lists a folder's images; :func:`camera_groups` groups them by device (EXIF
make, model, focal length and image size) or one camera each; :func:`reconstruct` runs or
resumes the SfM in a work folder, each stage written through a ``.partial`` folder and reused
by a second run. The undistorted model (pinhole cameras, long side at most ``max_side``) is the
set's geometry. pycolmap is optional (``nacnet[colmap]``): it is imported on first use
(:func:`nacnet.data.colmap.import_pycolmap`). All names are re-exported by :mod:`nacnet.data.photos`.
"""

from __future__ import annotations

import os
import shutil
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal

from PIL import Image
from tqdm import tqdm

from nacnet.data.colmap import import_pycolmap

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp", ".webp", ".ppm", ".pgm")
DEFAULT_MAX_SIDE = 1024
JPEG_QUALITY = 92
WORK_DIR = "colmap"
Matcher = Literal["exhaustive", "sequential"]
CameraMode = Literal["shared", "per-image"]


# --------------------------------------------------------------------------------------------
# inputs


def find_images(folder: str | os.PathLike, exclude: str | os.PathLike | None = None) -> tuple[Path, list[str]]:
    """``(image_root, names)``: the image files of a photo folder, names relative to the root,
    sorted. The root is ``folder/images`` when that folder exists, else ``folder``; hidden
    files and folders, ``colmap`` work folders and anything under ``exclude`` (the output set,
    when it lies inside the photo folder) are skipped.

    Raises:
        FileNotFoundError / NotADirectoryError: ``folder`` missing or a file.
        ValueError: fewer than 2 images.
    """
    folder = Path(folder)
    if not folder.exists():
        raise FileNotFoundError(f"photo folder not found: {folder}")
    if not folder.is_dir():
        raise NotADirectoryError(f"photo folder expected, got a file: {folder}")
    root = folder / "images" if (folder / "images").is_dir() else folder
    skip = Path(exclude).resolve() if exclude is not None else None
    names = sorted(
        p.relative_to(root).as_posix()
        for p in root.rglob("*")
        if p.is_file()
        and p.suffix.lower() in IMAGE_SUFFIXES
        and not any(part.startswith(".") for part in p.relative_to(root).parts)
        and WORK_DIR not in p.relative_to(root).parts[:-1]
        and (skip is None or not p.resolve().is_relative_to(skip))
    )
    if not names:
        raise ValueError(f"no images found in {root} (expected files ending in {', '.join(IMAGE_SUFFIXES)})")
    if len(names) < 2:
        raise ValueError(
            f"only one image in {root} ({names[0]}): a reconstruction needs at least 2 overlapping "
            "photos of the scene (better 5 or more)"
        )
    return root, names


def _exif_device(path: Path) -> tuple[str, str, str] | None:
    """(make, model, focal length) from EXIF, or None when make and model are absent."""
    try:
        with Image.open(path) as im:
            exif = im.getexif()
            make, model = str(exif.get(271) or "").strip(), str(exif.get(272) or "").strip()
            focal = exif.get_ifd(0x8769).get(37386)
    except (OSError, SyntaxError, ValueError):
        return None
    if not make and not model and focal is None:
        return None
    return make, model, f"{float(focal):.3f}" if focal is not None else ""


def _image_size(path: Path) -> tuple[int, int]:
    try:
        with Image.open(path) as im:
            return im.size
    except (OSError, SyntaxError, ValueError) as exc:
        raise ValueError(f"cannot read image {path}: {exc}") from None


def camera_groups(root: Path, names: list[str], camera: CameraMode) -> list[list[str]]:
    """Images that share one camera: per device (``"shared"``) or one each (``"per-image"``);
    see the module docstring. Groups in order of their first image."""
    if camera not in ("shared", "per-image"):
        raise ValueError(f"camera: expected 'shared' or 'per-image', got {camera!r}")
    if camera == "per-image":
        return [[n] for n in names]
    groups: dict[tuple, list[str]] = {}
    for n in names:
        dev = _exif_device(root / n)
        key = (dev or ("", "", "no-exif"), _image_size(root / n))
        groups.setdefault(key, []).append(n)
    return list(groups.values())


# --------------------------------------------------------------------------------------------
# reconstruction


def _pycolmap() -> Any:
    return import_pycolmap()


def _db_cameras(db_path: Path) -> dict[str, int]:
    """Camera id of every image of the database that has keypoints, by name."""
    pycolmap = _pycolmap()
    if not db_path.is_file():
        return {}
    with pycolmap.Database.open(str(db_path)) as db:
        return {im.name: int(im.camera_id) for im in db.read_all_images() if db.exists_keypoints(im.image_id)}


def _largest_model(sparse: Path) -> Path | None:
    pycolmap = _pycolmap()
    best, best_n = None, 0
    if not sparse.is_dir():
        return None
    for d in sorted(p for p in sparse.iterdir() if p.is_dir()):
        if not ((d / "images.bin").is_file() or (d / "images.txt").is_file()):
            continue
        n = pycolmap.Reconstruction(str(d)).num_reg_images()
        if n > best_n:
            best, best_n = d, n
    return best


def _extract_features(
    pycolmap: Any,
    root: Path,
    names: list[str],
    db_path: Path,
    *,
    camera: CameraMode,
    max_side: int,
    sift_max_features: int | None,
    progress: bool,
    reused: list[str],
) -> None:
    """Step 1: SIFT features of every image not yet in the database, one extraction call per
    camera group (``CameraMode.SINGLE``: one camera each); ValueError if no image can be read."""
    done = _db_cameras(db_path)
    groups = camera_groups(root, names, camera)
    todo = [([n for n in g if n not in done], next((done[n] for n in g if n in done), None)) for g in groups]
    todo = [(g, cam) for g, cam in todo if g]
    if not todo:
        reused.append("features")
    ext = pycolmap.FeatureExtractionOptions()
    ext.max_image_size = int(max_side)
    if sift_max_features is not None:
        ext.sift.max_num_features = int(sift_max_features)
    with tqdm(
        total=len(names),
        initial=len(names) - sum(len(g) for g, _ in todo),
        desc="SIFT features",
        unit="img",
        disable=not progress,
    ) as bar:
        for g, cam in todo:
            reader = pycolmap.ImageReaderOptions()
            reader.camera_model = "SIMPLE_RADIAL"
            if cam is not None:  # an interrupted extraction: the rest of the group joins its camera
                reader.existing_camera_id = cam
            pycolmap.extract_features(
                str(db_path),
                str(root),
                image_names=g,
                camera_mode=pycolmap.CameraMode.SINGLE,
                reader_options=reader,
                extraction_options=ext,
                device=pycolmap.Device.cpu,
            )
            bar.update(len(g))
    missing = sorted(set(names) - set(_db_cameras(db_path)))
    if len(missing) == len(names):
        raise ValueError(f"pycolmap could not read any image of {root}")


def _map(
    pycolmap: Any,
    root: Path,
    names: list[str],
    work: Path,
    db_path: Path,
    *,
    seed: int,
    mapper_options: dict[str, float] | None,
    progress: bool,
) -> Path:
    """Step 3: incremental mapping into ``work/sparse.partial``, then renamed to ``work/sparse``
    (so an interrupted run never leaves a half model); returns the largest model's folder.
    ValueError: no verified pair, a bad mapper option, or no model of 2 or more images."""
    sparse = work / "sparse"
    with pycolmap.Database.open(str(db_path)) as db:
        verified = db.num_verified_image_pairs()
    if verified == 0:
        raise ValueError(
            f"no two images of {root} share enough geometrically verified SIFT matches to start a "
            "reconstruction: are they photos of one scene, with overlap?"
        )
    opts = pycolmap.IncrementalPipelineOptions()
    opts.random_seed = int(seed)
    for key, value in (mapper_options or {}).items():
        if not hasattr(opts.mapper, key) or key.startswith("_"):
            raise ValueError(f"mapper option {key!r}: not a field of pycolmap.IncrementalMapperOptions")
        setattr(opts.mapper, key, type(getattr(opts.mapper, key))(value))
    tmp = work / "sparse.partial"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    with tqdm(total=len(names), desc="registering", unit="img", disable=not progress) as bar:
        recs = pycolmap.incremental_mapping(
            str(db_path),
            str(root),
            str(tmp),
            opts,
            initial_image_pair_callback=lambda: bar.update(2),
            next_image_callback=lambda: bar.update(1),
        )
    if not recs or max(r.num_reg_images() for r in recs.values()) < 2:
        shutil.rmtree(tmp, ignore_errors=True)
        raise ValueError(
            f"the mapper could not reconstruct {root} ({verified} verified image pair(s), no "
            "model with 2 or more images): are they photos of one scene, with overlap?"
        )
    if sparse.exists():
        shutil.rmtree(sparse)
    os.replace(tmp, sparse)
    return _largest_model(sparse)


def _undistort(
    pycolmap: Any, root: Path, work: Path, model: Path, *, max_side: int, progress: bool, log: Callable[[str], None]
) -> bool:
    """Step 4: undistortion of ``model`` to pinhole cameras into ``work/undistorted`` (through a
    ``.partial`` folder); False when a previous run already did it."""
    und = work / "undistorted"
    if (und / "sparse" / "images.bin").is_file():
        return False
    tmp = work / "undistorted.partial"
    if tmp.exists():
        shutil.rmtree(tmp)
    opts = pycolmap.UndistortCameraOptions()
    opts.max_image_size = int(max_side)
    if progress:
        log("undistorting ...")
    pycolmap.undistort_images(str(tmp), str(model), str(root), undistort_options=opts, jpeg_quality=JPEG_QUALITY)
    if und.exists():
        shutil.rmtree(und)
    os.replace(tmp, und)
    return True


def reconstruct(
    root: Path,
    names: list[str],
    work: Path,
    *,
    matcher: Matcher = "exhaustive",
    max_side: int = DEFAULT_MAX_SIDE,
    camera: CameraMode = "shared",
    seed: int = 0,
    progress: bool = True,
    log: Callable[[str], None] = print,
    times: dict[str, float] | None = None,
    reused: list[str] | None = None,
    mapper_options: dict[str, float] | None = None,
    sift_max_features: int | None = None,
) -> Path:
    """Run (or resume) pycolmap SfM of ``names`` under ``root`` in ``work`` and undistort;
    returns the undistorted model folder (``work/undistorted/sparse``). ``mapper_options``:
    fields of ``pycolmap.IncrementalMapperOptions`` to override (e.g. driving sequences:
    ``{"init_min_tri_angle": 4, "init_max_forward_motion": 1.0}``). ``sift_max_features``: SIFT
    keypoints per image of the reconstruction (``SiftExtractionOptions.max_num_features``;
    None: pycolmap's 8192). Exhaustive matching costs about the square of it per pair.
    ``times`` receives the seconds per stage, ``reused`` the stages a previous run had done.

    Raises:
        ValueError: no model could be built (unrelated pictures, too little overlap or texture).
    """
    pycolmap = _pycolmap()
    times = {} if times is None else times
    reused = [] if reused is None else reused
    work.mkdir(parents=True, exist_ok=True)
    db_path = work / "database.db"
    if not progress:
        pycolmap.logging.minloglevel = 2  # errors only
    else:
        pycolmap.logging.minloglevel = 1  # warnings and errors; the stages get tqdm bars

    # 1. features
    t0 = time.perf_counter()
    _extract_features(
        pycolmap,
        root,
        names,
        db_path,
        camera=camera,
        max_side=max_side,
        sift_max_features=sift_max_features,
        progress=progress,
        reused=reused,
    )
    times["features"] = time.perf_counter() - t0

    # 2. matching (COLMAP skips the pairs already in the database), 3. mapping
    t0 = time.perf_counter()
    model = _largest_model(work / "sparse")
    if model is None:
        if progress:
            log(f"matching ({matcher}) ...")
        if matcher == "exhaustive":
            pycolmap.match_exhaustive(str(db_path), device=pycolmap.Device.cpu)
        elif matcher == "sequential":
            pycolmap.match_sequential(str(db_path), device=pycolmap.Device.cpu)
        else:
            raise ValueError(f"matcher: expected 'exhaustive' or 'sequential', got {matcher!r}")
        times["matching"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        model = _map(pycolmap, root, names, work, db_path, seed=seed, mapper_options=mapper_options, progress=progress)
        times["mapping"] = time.perf_counter() - t0
    else:
        reused.append("matches and model")

    # 4. undistortion
    t0 = time.perf_counter()
    if _undistort(pycolmap, root, work, model, max_side=max_side, progress=progress, log=log):
        times["undistortion"] = time.perf_counter() - t0
    else:
        reused.append("undistortion")
    return work / "undistorted" / "sparse"
