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

import datetime
import json
import os
import shutil
import time
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from nacnet.data.matching import DEFAULT_MAX_KEYPOINTS
from nacnet.data.pose_check import CheckRule
from nacnet.io import atomic_write_text

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp", ".webp", ".ppm", ".pgm")
DEFAULT_MAX_SIDE = 1024
JPEG_QUALITY = 92
WORK_DIR = "colmap"
SETTINGS_FILE = "settings.json"
_SETTINGS_VERSION = 1
Matcher = Literal["exhaustive", "sequential"]
CameraMode = Literal["shared", "per-image"]


@dataclass(frozen=True)
class PairSelection:
    """Which registered image pairs become candidates (defaults of ``../shared/data``).

    ``max_rotation_deg``: largest relative rotation; ``min_baseline``: smallest distance between
    the camera centres over the scene depth (mean of the two views' median point depths);
    ``min_covisibility``: smallest share, min over both directions, of one view's 3D points that
    project inside the other image (in front of it); ``max_pairs_per_image``: at most this many
    pairs per image, most co-visible first (None: no limit).
    """

    max_rotation_deg: float = 30.0
    min_baseline: float = 0.01
    min_covisibility: float = 0.3
    max_pairs_per_image: int | None = None

    def __post_init__(self) -> None:
        if not 0 < self.max_rotation_deg <= 180:
            raise ValueError(f"max_rotation_deg: expected an angle in (0, 180], got {self.max_rotation_deg!r}")
        if not self.min_baseline >= 0:
            raise ValueError(f"min_baseline: expected a non-negative ratio, got {self.min_baseline!r}")
        if not 0 <= self.min_covisibility <= 1:
            raise ValueError(f"min_covisibility: expected a share in [0, 1], got {self.min_covisibility!r}")
        if self.max_pairs_per_image is not None and (
            isinstance(self.max_pairs_per_image, bool)
            or int(self.max_pairs_per_image) != self.max_pairs_per_image
            or self.max_pairs_per_image < 1
        ):
            raise ValueError(
                f"max_pairs_per_image: expected a positive integer or None, got {self.max_pairs_per_image!r}"
            )


@dataclass
class PhotoSetSummary:
    """What :func:`build_photo_set` did. ``times`` in seconds per stage."""

    out: Path
    images: int = 0
    registered: int = 0
    unregistered: list[str] = field(default_factory=list)
    candidates: int = 0
    kept: int = 0
    dropped: dict[str, int] = field(default_factory=dict)
    null_test: dict[str, Any] = field(default_factory=dict)
    times: dict[str, float] = field(default_factory=dict)
    reused: list[str] = field(default_factory=list)
    hdf5: Path | None = None

    def lines(self) -> list[str]:
        """Human-readable summary lines."""
        out = [
            f"wrote {self.out}: {self.registered} of {self.images} images registered, "
            f"{self.kept} of {self.candidates} candidate pairs kept"
        ]
        for reason, n in sorted(self.dropped.items(), key=lambda kv: -kv[1]):
            out.append(f"  dropped {n}: {reason}")
        if self.unregistered:
            out.append(
                f"  not registered: {', '.join(self.unregistered[:10])}"
                + (f" (and {len(self.unregistered) - 10} more)" if len(self.unregistered) > 10 else "")
            )
        if self.null_test:
            nt = self.null_test
            out.append(
                f"  null test: {nt['gt_inliers']} matches within 1 px of the pseudo-GT epipolar lines vs "
                f"{nt['wrong_mean']} +- {nt['wrong_sd']} (max {nt['wrong_max']}) under wrong poses, z = {nt['z']} "
                f"({'ok' if nt['passed'] else 'FAILED'})"
            )
        if self.reused:
            out.append(f"  reused from a previous run: {', '.join(self.reused)}")
        out.append("  time: " + ", ".join(f"{k} {v:.1f} s" for k, v in self.times.items()))
        if self.hdf5 is not None:
            out.append(f"  OANet-layout HDF5: {self.hdf5}")
        return out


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
    from PIL import Image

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
    from PIL import Image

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
    from nacnet.data.colmap import import_pycolmap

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

    Raises:
        ValueError: no model could be built (unrelated pictures, too little overlap or texture).
    """
    from tqdm import tqdm

    pycolmap = _pycolmap()
    times = {} if times is None else times
    reused = [] if reused is None else reused
    work.mkdir(parents=True, exist_ok=True)
    db_path = work / "database.db"
    if not progress:
        pycolmap.logging.minloglevel = 2  # errors only
    else:
        pycolmap.logging.minloglevel = 1  # warnings and errors; the stages get tqdm bars

    # 1. features, one extraction call per camera group (CameraMode.SINGLE: one camera each)
    t0 = time.perf_counter()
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
    times["features"] = time.perf_counter() - t0

    # 2. matching (COLMAP skips the pairs already in the database)
    t0 = time.perf_counter()
    sparse = work / "sparse"
    model = _largest_model(sparse)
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

        # 3. mapping
        t0 = time.perf_counter()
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
        model = _largest_model(sparse)
        times["mapping"] = time.perf_counter() - t0
    else:
        reused.append("matches and model")

    # 4. undistortion
    t0 = time.perf_counter()
    und = work / "undistorted"
    und_model = und / "sparse"
    if not (und_model / "images.bin").is_file():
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
        times["undistortion"] = time.perf_counter() - t0
    else:
        reused.append("undistortion")
    return und_model


# --------------------------------------------------------------------------------------------
# pair selection


@dataclass
class _View:
    name: str
    K: np.ndarray  # (3, 3) OpenCV convention
    size: tuple[int, int]  # (w, h)
    R: np.ndarray
    t: np.ndarray
    points: np.ndarray  # (P, 3) world points observed by this view
    point_ids: set[int]

    @property
    def centre(self) -> np.ndarray:
        return -self.R.T @ self.t


def _views(rec: Any) -> dict[int, _View]:
    from nacnet.data.colmap import pinhole_K, posed_views

    out = {}
    for image_id, v in posed_views(rec).items():
        image = rec.images[image_id]
        ids = [int(p.point3D_id) for p in image.points2D if p.has_point3D()]
        pts = np.array([rec.points3D[i].xyz for i in ids], np.float64).reshape(-1, 3)
        out[image_id] = _View(
            name=v.name,
            K=pinhole_K(v.camera),
            size=(int(v.camera.width), int(v.camera.height)),
            R=v.R,
            t=v.t,
            points=pts,
            point_ids=set(ids),
        )
    return out


def _share_inside(src: _View, dst: _View) -> float:
    """Share of ``src``'s 3D points in front of ``dst`` and projecting inside its image."""
    if len(src.points) == 0:
        return 0.0
    X = src.points @ dst.R.T + dst.t
    front = X[:, 2] > 1e-9
    uv = (X[front, :2] / X[front, 2:]) @ dst.K[:2, :2].T + dst.K[:2, 2]
    w, h = dst.size
    inside = (uv[:, 0] >= -0.5) & (uv[:, 0] <= w - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] <= h - 0.5)
    return float(inside.sum()) / len(src.points)


def _median_depth(v: _View) -> float:
    if len(v.points) == 0:
        return float("nan")
    return float(np.median((v.points @ v.R.T + v.t)[:, 2]))


def select_candidates(views: dict[int, _View], sel: PairSelection) -> tuple[list[dict[str, Any]], dict[str, int]]:
    """Candidate pairs (dicts with ``i, j, rot_deg, baseline_over_depth, covisibility,
    shared_points``) and the selection log (``candidates`` = all pairs, then the number dropped
    by each criterion, in order rotation, baseline, covisibility)."""
    from nacnet.data.pose_check import pose_angles

    ids = sorted(views, key=lambda i: views[i].name)
    log = {"candidates": 0, "rot": 0, "baseline": 0, "covis": 0}
    out = []
    depth = {i: _median_depth(views[i]) for i in ids}
    for a, i in enumerate(ids):
        for j in ids[a + 1 :]:
            v0, v1 = views[i], views[j]
            log["candidates"] += 1
            R = v1.R @ v0.R.T
            rot = pose_angles(R, np.array([1.0, 0, 0]), np.eye(3), np.array([1.0, 0, 0]))[0]
            if rot > sel.max_rotation_deg:
                log["rot"] += 1
                continue
            d = np.nanmean([depth[i], depth[j]])
            base = float(np.linalg.norm(v0.centre - v1.centre) / d) if np.isfinite(d) and d > 0 else 0.0
            if base < sel.min_baseline or base == 0.0:
                log["baseline"] += 1
                continue
            cov = min(_share_inside(v0, v1), _share_inside(v1, v0))
            if cov < sel.min_covisibility:
                log["covis"] += 1
                continue
            out.append(
                {
                    "i": i,
                    "j": j,
                    "rot_deg": rot,
                    "baseline_over_depth": base,
                    "covisibility": cov,
                    "shared_points": len(v0.point_ids & v1.point_ids),
                }
            )
    if sel.max_pairs_per_image is not None:
        used: dict[int, int] = defaultdict(int)
        keep = []
        for c in sorted(out, key=lambda c: (-c["covisibility"], views[c["i"]].name, views[c["j"]].name)):
            if used[c["i"]] < sel.max_pairs_per_image and used[c["j"]] < sel.max_pairs_per_image:
                used[c["i"]] += 1
                used[c["j"]] += 1
                keep.append(c)
        log["per_image_limit"] = len(out) - len(keep)
        out = sorted(keep, key=lambda c: (views[c["i"]].name, views[c["j"]].name))
    return out, log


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
                tmp = path.with_name(f".{path.name}.orient.tmp")
                tmp.write_bytes(bytes(data))
                os.replace(tmp, path)
                return True
            return False
        i = seg_end
    return False


def _fmt(a: np.ndarray) -> str:
    return " ".join(repr(float(v)) for v in np.asarray(a, np.float64).reshape(-1))  # exact float64 round trip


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
    from tqdm import tqdm

    from nacnet.data import pose_check

    if matcher not in ("exhaustive", "sequential"):
        raise ValueError(f"matcher: expected 'exhaustive' or 'sequential', got {matcher!r}")
    if camera not in ("shared", "per-image"):
        raise ValueError(f"camera: expected 'shared' or 'per-image', got {camera!r}")
    if isinstance(max_side, bool) or not isinstance(max_side, (int, np.integer)) or max_side < 64:
        raise ValueError(f"max_side: expected an integer >= 64 (px), got {max_side!r}")
    if isinstance(max_keypoints, bool) or not isinstance(max_keypoints, (int, np.integer)) or max_keypoints < 1:
        raise ValueError(f"max_keypoints: expected a positive integer, got {max_keypoints!r}")
    folder, out = Path(folder), Path(out)
    root, names = find_images(folder, exclude=out)
    _check_out(out, folder)
    work = out / WORK_DIR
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
    pycolmap = _pycolmap()
    rec = pycolmap.Reconstruction(str(und_model))
    views = _views(rec)
    reg_names = {v.name for v in views.values()}
    summary.registered = len(views)
    summary.unregistered = [n for n in names if n not in reg_names]

    # images: the undistorted ones, under out/images/<name>
    img_out = out / "images"
    for v in views.values():
        src = work / "undistorted" / "images" / v.name
        dst = img_out / v.name
        if not dst.is_file() or dst.stat().st_size != src.stat().st_size:
            dst.parent.mkdir(parents=True, exist_ok=True)
            tmp = dst.with_name(f".{dst.name}.tmp")
            shutil.copyfile(src, tmp)
            clear_exif_orientation(tmp)  # the pixels as stored, as the model has them
            os.replace(tmp, dst)

    # pairs
    t0 = time.perf_counter()
    cands, sel_log = select_candidates(views, selection)
    summary.candidates = len(cands)
    kept, dropped, checked = [], [], []
    for c in tqdm(cands, desc="checking pairs", unit="pair", disable=not progress):
        v0, v1 = views[c["i"]], views[c["j"]]
        R = v1.R @ v0.R.T
        t = v1.t - R @ v0.t
        k0, k1 = pose_check.ratio_matches(img_out / v0.name, img_out / v1.name, cache_dir=cache_dir)
        est = pose_check.estimate_pose(k0, k1, v0.K, v1.K, seed=seed)
        cmp = pose_check.compare(R, t, est, k0, k1, v0.K, v1.K)
        ok, why = pose_check.passes(cmp, rule)
        entry = dict(c, R=R, t=t, check=cmp)
        if ok:
            kept.append(entry)
            checked.append((R, t, k0, k1, v0.K, v1.K))
        else:
            dropped.append((entry, why))
            summary.dropped[_reason_class(why)] = summary.dropped.get(_reason_class(why), 0) + 1
    summary.times["pair check"] = time.perf_counter() - t0
    summary.kept = len(kept)
    if not kept:
        reasons = "; ".join(f"{n} x {r}" for r, n in sorted(summary.dropped.items())) or "no candidate pair"
        raise ValueError(
            f"no pair of {folder} passed the selection and the pseudo-GT check "
            f"({len(views)} images registered, {len(cands)} candidate pairs: {reasons}); selection log "
            f"{sel_log}"
        )
    summary.null_test = pose_check.null_test(checked, seed=seed)

    # files
    lines, meta, per_pair = [], [], []
    for k, e in enumerate(kept):
        v0, v1 = views[e["i"]], views[e["j"]]
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = e["R"], e["t"]
        lines.append(f"images/{v0.name} images/{v1.name} 0 0 {_fmt(v0.K)} {_fmt(v1.K)} {_fmt(T)}")
        ch = e["check"]
        meta.append(
            {
                "index": k,
                "image0": f"images/{v0.name}",
                "image1": f"images/{v1.name}",
                "gt_rot_deg": round(e["rot_deg"], 3),
                "baseline_over_depth": round(e["baseline_over_depth"], 4),
                "covisibility": round(e["covisibility"], 3),
                "shared_points": e["shared_points"],
                "check_err_R": round(ch["err_R"], 3),
                "check_err_t": round(ch["err_t"], 3),
                "check_support_ratio": round(ch["support_ratio"], 3),
            }
        )
        per_pair.append(
            {
                "pair": [v0.name, v1.name],
                "n_matches": ch["matches"],
                "gt_rot_deg": round(e["rot_deg"], 2),
                "gt_inliers_1px": ch["support"],
                "gt_inlier_ratio_1px": ch["support"] / max(ch["matches"], 1),
                "poselib_inliers": ch["num_inliers"],
                "poselib_support_1px": ch["support_est"],
                "support_ratio": ch["support_ratio"],
                "err_R": ch["err_R"],
                "err_t": ch["err_t"],
                "err": max(ch["err_R"], ch["err_t"]),
            }
        )
    errs = np.array([p["err"] for p in per_pair])
    nt = summary.null_test
    verdict = (
        f"null test: {nt['gt_inliers']} matches within 1 px of the pseudo-GT epipolar lines vs {nt['wrong_mean']} "
        f"+- {nt['wrong_sd']} (max {nt['wrong_max']}) under 40 wrong poses, z = {nt['z']} "
        f"({'ok' if nt['passed'] else 'FAILED'}, need > max and z >= 3); pair rule: {rule.describe()}"
    )
    verify = {
        "summary": {
            "pairs": len(kept),
            "candidates": len(cands),
            "median_matches": float(np.median([p["n_matches"] for p in per_pair])),
            "mean_gt_inlier_ratio_1px": round(float(np.mean([p["gt_inlier_ratio_1px"] for p in per_pair])), 4),
            "median_err_R": round(float(np.median([p["err_R"] for p in per_pair])), 3),
            "median_err_t": round(float(np.median([p["err_t"] for p in per_pair])), 3),
            "median_err": round(float(np.median(errs)), 3),
            "share_err_lt5": round(float((errs < 5).mean()), 4),
            "share_err_lt10": round(float((errs < 10).mean()), 4),
            "null_test": {k: v for k, v in nt.items() if k != "passed"},
        },
        "verdict": verdict,
        "passed": bool(nt["passed"]),
        "rule": rule.to_dict(),
        "dropped": [
            {
                "pair": [views[e["i"]].name, views[e["j"]].name],
                "reason": why,
                **{k: e["check"].get(k) for k in ("err_R", "err_t", "support_ratio", "num_inliers", "matches")},
            }
            for e, why in dropped
        ],
        "pairs": per_pair,
    }
    atomic_write_text(out / "pairs.txt", "\n".join(lines) + "\n")
    atomic_write_text(out / "pairs_meta.jsonl", "".join(json.dumps(m) + "\n" for m in meta))
    atomic_write_text(out / "verify.json", json.dumps(verify, indent=1))
    summary.times["total"] = time.perf_counter() - t_start
    atomic_write_text(
        out / "README.md",
        _readme(folder, out, root, names, views, summary, sel_log, selection, rule, verify, dropped, settings, rec),
    )
    if hdf5:
        from nacnet.data.prepare import prepare_from_pairs

        summary.hdf5 = out / f"{out.name}-sift-{int(max_keypoints)}.hdf5"
        prepare_from_pairs(
            out, summary.hdf5, max_keypoints=max_keypoints, cache_dir=cache_dir, progress=progress, overwrite=True
        )
    return summary


def _reason_class(why: str) -> str:
    """A drop reason without its numbers, for counting."""
    if why.startswith("no independent pose"):
        return "no independent pose (too few ratio-test matches or RANSAC failed)"
    if why.startswith("PoseLib found"):
        return "too few PoseLib inliers"
    if why.startswith("support ratio"):
        return "pseudo-GT explains too few matches (support ratio)"
    if why.startswith("rotation differs"):
        return "rotation disagrees with PoseLib's"
    if why.startswith("translation direction"):
        return "translation direction disagrees with PoseLib's"
    return why


def _readme(
    folder: Path,
    out: Path,
    root: Path,
    names: list[str],
    views: dict[int, _View],
    s: PhotoSetSummary,
    sel_log: dict[str, int],
    sel: PairSelection,
    rule: CheckRule,
    verify: dict[str, Any],
    dropped: list[tuple[dict[str, Any], str]],
    settings: dict[str, Any],
    rec: Any,
) -> str:
    src_readme = folder / "README.md"
    sizes = sorted({v.size for v in views.values()})
    vs = verify["summary"]
    rots = [m for m in (e["gt_rot_deg"] for e in verify["pairs"])]
    L = [
        f"# {out.name} (from photos)",
        "",
        f"Set folder `{out.name}`, built by `nacnet prepare --from photos` on "
        f"{datetime.datetime.now(datetime.timezone.utc).strftime('%Y-%m-%d %H:%M UTC')}.",
        "",
        f"- **Source**: `{folder.resolve()}` ({len(names)} images under `{root.resolve()}`)"
        + (", its README is copied at the end." if src_readme.is_file() else "."),
        "- **GT**: none; pseudo-GT from a pycolmap incremental reconstruction (SIFT, "
        f"{settings['matcher']} matching, cameras: {settings['camera']}, SIMPLE_RADIAL with EXIF focal priors where "
        f"present; {rec.num_cameras()} camera(s)), undistorted to pinhole; model in `colmap/undistorted/sparse`. "
        "Poses are up to a similarity: only rotations and translation directions are meaningful.",
        f"- **Images**: {s.registered} of {len(names)} registered (undistorted, long side <= {settings['max_side']} px, "
        f"JPEG quality {JPEG_QUALITY}); sizes {sizes}.",
        f"- **Pairs**: {s.kept} kept of {s.candidates} candidates; relative rotation {min(rots):.1f}-{max(rots):.1f} deg "
        f"(median {np.median(rots):.1f}).",
        f"- **How pairs were chosen**: all registered image pairs with relative rotation <= {sel.max_rotation_deg:g} deg, "
        f"baseline / scene depth >= {sel.min_baseline:g} and covisibility >= {sel.min_covisibility:g} (min over both "
        "directions of the share of one view's reconstructed 3D points that project inside the other view)"
        + (f", at most {sel.max_pairs_per_image} pairs per image" if sel.max_pairs_per_image else "")
        + f". Selection log: {json.dumps(sel_log)}.",
        f"- **Pseudo-GT check per pair** (independent of the reconstruction's matches): SIFT-4000 ratio-test (0.8) matches "
        f"of the two stored images, PoseLib 5-point LO-RANSAC at 1 px; kept when {rule.describe()}. "
        "Thresholds measured on sets with true GT: nacnet's `benchmarks/RESULTS.md`, section *Pseudo-GT check*.",
        "",
        "## Format",
        "",
        "`pairs.txt`: one pair per line, 38 columns: `path0 path1 rot0 rot1 K0(9) K1(9) T_0to1(16)` (row-major), paths "
        "relative to this folder, rot flags 0. `T_0to1` maps camera-0 coordinates to camera-1 coordinates "
        "(X1 = R X0 + t). K in pixels of the stored images, integer coordinates at pixel centres (OpenCV; COLMAP's "
        "principal point - 0.5). Images are undistorted (pinhole). `pairs_meta.jsonl`: per pair rotation, baseline, "
        "covisibility, shared 3D points and the check's numbers. `colmap/`: database, model, undistorted images "
        "(a second run of the same command resumes from them).",
        "",
        "## Check of this build",
        "",
        "| pairs | median matches | mean pseudo-GT-inlier ratio (1 px) | median err R / t vs PoseLib (deg) | "
        "share max-err < 5 / < 10 deg | null test: pseudo-GT vs wrong poses (z) |",
        "|---|---|---|---|---|---|",
        f"| {vs['pairs']} | {vs['median_matches']:.0f} | {vs['mean_gt_inlier_ratio_1px']:.3f} | {vs['median_err_R']:.2f} / "
        f"{vs['median_err_t']:.2f} | {vs['share_err_lt5']:.2f} / {vs['share_err_lt10']:.2f} | "
        f"{vs['null_test']['gt_inliers']} vs {vs['null_test']['wrong_mean']} (z = {vs['null_test']['z']}) |",
        "",
        f"Verdict: {verify['verdict']}. Per-pair results: `verify.json`.",
        "",
        f"Time: {', '.join(f'{k} {v:.0f} s' for k, v in s.times.items())}"
        + (f" (reused: {', '.join(s.reused)})" if s.reused else "")
        + ".",
        "",
        "## Images not registered",
        "",
    ]
    L += [f"- `{n}`: not registered by the mapper (too few verified matches to the model)" for n in s.unregistered] or [
        "None."
    ]
    L += ["", "## Dropped pairs", ""]
    if dropped:
        L += ["| image0 | image1 | reason |", "|---|---|---|"]
        L += [f"| {views[e['i']].name} | {views[e['j']].name} | {why} |" for e, why in dropped]
    else:
        L.append("None (of the candidates).")
    L += [
        "",
        f"Candidates not formed: {sel_log['rot']} pairs over the rotation window, {sel_log['baseline']} below the "
        f"baseline, {sel_log['covis']} below the covisibility"
        + (f", {sel_log['per_image_limit']} over the per-image limit" if "per_image_limit" in sel_log else "")
        + ".",
    ]
    if src_readme.is_file():
        L += [
            "",
            "## Source README (copied)",
            "",
            "> " + src_readme.read_text(encoding="utf-8", errors="replace").strip().replace("\n", "\n> "),
        ]
    return "\n".join(L) + "\n"


def settings_of(out: str | os.PathLike) -> dict[str, Any]:
    """The reconstruction settings a set folder was built with (``colmap/settings.json``)."""
    return json.loads((Path(out) / WORK_DIR / SETTINGS_FILE).read_text())


__all__ = [
    "PairSelection",
    "PhotoSetSummary",
    "build_photo_set",
    "camera_groups",
    "find_images",
    "reconstruct",
    "select_candidates",
    "settings_of",
]
