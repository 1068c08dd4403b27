"""The scene registry: every real scene's reconstruction and pairs, committed once (``datasets/``).

A photo folder's pseudo-GT (:mod:`nacnet.data.photos`) costs minutes to an hour of pycolmap on the
CPU and is not bit-reproducible across machines (the mapper is multi-threaded). The registry
keeps, per scene, what a set needs so that a fresh machine rebuilds it **without running the SfM
mapper** and gets the same pairs and poses exactly:

``datasets/registry.json``
    every scene: ``type`` (``"photos"``: a folder of ``../shared/data/photos``; ``"gt"``: a shared
    set with true GT, used as it is), ``folder`` (relative to the shared data root), ``kind``
    (:data:`KINDS`), ``role`` (``"training"`` / ``"validation"``), ``source``, ``licence``,
    ``non_commercial`` / ``licence_class``, the build settings (``camera``, ``matcher``, ``max_side``, ``seed``)
    and, for ``"gt"`` sets, the SHA-256 of their ``pairs.txt`` (the fixed pair list).
``datasets/scenes/<name>/model/``
    the reconstruction in COLMAP text format (``cameras.txt``, ``images.txt``, ``rigs.txt``,
    ``frames.txt``; ``points3D.txt`` empty, no 2-D points): the distorted cameras
    (``SIMPLE_RADIAL``) and the ``cam_from_world`` pose of every registered image, written with
    17 significant digits (exact float64 round trip).
``datasets/scenes/<name>/entry.json``
    the undistorted (pinhole) cameras the build must reproduce, the SHA-256 of every source
    image, and the build's figures (registered images, candidates, kept pairs, drop reasons,
    null test, median agreement with PoseLib).
``datasets/scenes/<name>/pairs.jsonl``
    the kept pairs, one JSON object per line, in ``pairs.txt`` order: ``image0``, ``image1``
    (names relative to the photo folder's image root), selection figures (``gt_rot_deg``,
    ``baseline_over_depth``, ``covisibility``, ``shared_points``) and the pose check's numbers.
``datasets/validation/``
    the fixed validation lists (``validation.json``: per kind, the scenes and their pairs;
    ``wide_baseline.txt``: 30-60 deg pairs of the validation scenes with true GT).

:func:`build_scene` rebuilds one photo scene: it writes the committed model as a COLMAP model,
undistorts the source images with ``pycolmap.undistort_images`` (the same call and options as
the SfM build), checks that the undistorted cameras equal the committed ones, and writes the set
folder (``pairs.txt`` etc., the format of ``../shared/data``) from the committed pair list; the
pose check is not run again (its figures come from the registry). :func:`build_registry` does
every scene plus the wide-baseline set (CLI: ``nacnet prepare --from registry datasets --out
DIR``). :func:`export_entry` writes an entry from a set built by ``nacnet prepare --from
photos`` (a reviewed commit; training never writes to the registry).

Coordinates: ``T_0to1 = cam1_from_world * cam0_from_world^-1`` (X1 = R X0 + t), K in OpenCV
pixel convention (COLMAP's principal point - 0.5), as everywhere in nacnet.
"""

from __future__ import annotations

import datetime
import hashlib
import json
import os
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from nacnet.io import atomic_write_text

KINDS = ("building", "object", "internet landmark", "indoor", "driving")
ROLES = ("training", "validation")
REGISTRY_FILE = "registry.json"
SCENES_DIR = "scenes"
VALIDATION_DIR = "validation"
WIDE_SET = "wide_baseline"
BUILD_STAMP = ".registry_build.json"
_FORMAT_VERSION = 1
_MODEL_FILES = ("cameras.txt", "images.txt", "rigs.txt", "frames.txt", "points3D.txt")


def default_registry() -> Path:
    """The repository's ``datasets/`` folder (or ``$NACNET_REGISTRY``)."""
    env = os.environ.get("NACNET_REGISTRY")
    if env:
        return Path(os.path.expanduser(env))
    return Path(__file__).resolve().parents[2] / "datasets"


def default_shared_data() -> Path:
    """``$NACNET_SHARED_DATA``, else ``../shared/data`` beside the repository."""
    env = os.environ.get("NACNET_SHARED_DATA")
    if env:
        return Path(os.path.expanduser(env))
    return Path(__file__).resolve().parents[2].parent / "shared" / "data"


def _replace_dir(tmp: Path, dst: Path) -> None:
    """Put the finished folder ``tmp`` in place of ``dst`` (removed first if it exists)."""
    if dst.exists():
        shutil.rmtree(dst)
    os.replace(tmp, dst)


def sha256_file(path: str | os.PathLike) -> str:
    """Hex SHA-256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


@dataclass(frozen=True)
class Scene:
    """One registry scene (a ``registry.json`` record); see the module docstring."""

    name: str
    type: str
    folder: str
    kind: str
    role: str
    source: str
    licence: str
    non_commercial: bool
    settings: dict[str, Any]
    pairs_sha256: str | None = None
    notes: str = ""
    licence_class: str = ""

    @staticmethod
    def from_dict(name: str, d: dict[str, Any]) -> Scene:
        """Validate and read one record (``ValueError`` naming the scene and the field)."""
        where = f"registry scene {name!r}"
        for key in ("type", "folder", "kind", "role", "source", "licence"):
            if not isinstance(d.get(key), str) or not d[key]:
                raise ValueError(f"{where}: field {key!r} missing or not a non-empty string")
        if d["type"] not in ("photos", "gt"):
            raise ValueError(f"{where}: type must be 'photos' or 'gt', got {d['type']!r}")
        if d["kind"] not in KINDS:
            raise ValueError(f"{where}: kind must be one of {KINDS}, got {d['kind']!r}")
        if d["role"] not in ROLES:
            raise ValueError(f"{where}: role must be one of {ROLES}, got {d['role']!r}")
        if not isinstance(d.get("non_commercial"), bool):
            raise ValueError(f"{where}: non_commercial must be true or false")
        return Scene(
            name=name,
            type=d["type"],
            folder=d["folder"],
            kind=d["kind"],
            role=d["role"],
            source=d["source"],
            licence=d["licence"],
            non_commercial=d["non_commercial"],
            settings=dict(d.get("settings") or {}),
            pairs_sha256=d.get("pairs_sha256"),
            notes=str(d.get("notes") or ""),
            licence_class=str(d.get("licence_class") or ""),
        )


def load_registry(registry: str | os.PathLike | None = None) -> dict[str, Scene]:
    """The scenes of ``registry/registry.json`` by name, in file order.

    Raises:
        FileNotFoundError: no ``registry.json``; ValueError: a malformed record.
    """
    registry = Path(registry) if registry is not None else default_registry()
    path = registry / REGISTRY_FILE
    if not path.is_file():
        raise FileNotFoundError(f"scene registry not found: {path} (expected the repository's datasets/ folder)")
    data = json.loads(path.read_text(encoding="utf-8"))
    if data.get("version") != _FORMAT_VERSION:
        raise ValueError(
            f"{path}: registry format version {data.get('version')!r}, this nacnet reads {_FORMAT_VERSION}"
        )
    return {name: Scene.from_dict(name, d) for name, d in data["scenes"].items()}


def read_entry(registry: str | os.PathLike, name: str) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """``(entry.json, pairs.jsonl records)`` of a photo scene's entry."""
    d = Path(registry) / SCENES_DIR / name
    if not (d / "entry.json").is_file():
        raise FileNotFoundError(f"registry entry not found: {d / 'entry.json'}")
    entry = json.loads((d / "entry.json").read_text(encoding="utf-8"))
    pairs = [json.loads(line) for line in (d / "pairs.jsonl").read_text(encoding="utf-8").splitlines() if line.strip()]
    return entry, pairs


# --------------------------------------------------------------------------------------------
# export: a set built by SfM -> a registry entry


def _camera_record(cam: Any) -> dict[str, Any]:
    return {
        "camera_id": int(cam.camera_id),
        "model": str(cam.model.name),
        "width": int(cam.width),
        "height": int(cam.height),
        "params": [float(v) for v in cam.params],
    }


def export_entry(
    set_dir: str | os.PathLike, registry: str | os.PathLike, name: str, photo_folder: str | os.PathLike
) -> Path:
    """Write ``registry/scenes/<name>/`` from a set folder built by ``nacnet prepare --from photos``.

    Copies the set's reconstruction (the largest model under ``SET/colmap/sparse``, the one the
    set was undistorted from) without its 3-D points and 2-D observations, in COLMAP text
    format; the undistorted cameras (``SET/colmap/undistorted/sparse``); the kept pairs of
    ``SET/pairs.txt`` with the figures of ``pairs_meta.jsonl`` and ``verify.json``; and the
    SHA-256 of every source image. The scene's ``registry.json`` record (kind, role, licence) is
    written by hand: a reviewed commit.

    Args:
        set_dir: the set folder. registry: the registry folder. name: the scene name.
        photo_folder: the photo folder it was built from (its images are hashed).
    Returns:
        the entry folder.
    Raises:
        FileNotFoundError / ValueError: not a set built by ``--from photos``.
    """
    from nacnet.data import photos
    from nacnet.data.colmap import import_pycolmap

    pycolmap = import_pycolmap()
    set_dir = Path(set_dir)
    work = set_dir / photos.WORK_DIR
    if not (work / photos.SETTINGS_FILE).is_file():
        raise ValueError(f"{set_dir} is not a set built by nacnet prepare --from photos (no colmap/settings.json)")
    settings = json.loads((work / photos.SETTINGS_FILE).read_text())
    model_dir = photos._largest_model(work / "sparse")
    if model_dir is None:
        raise ValueError(f"{set_dir}: no reconstruction under colmap/sparse")
    rec = pycolmap.Reconstruction(str(model_dir))
    und = pycolmap.Reconstruction(str(work / "undistorted" / "sparse"))
    unposed = sorted(im.name for im in rec.images.values() if not im.has_pose)
    if unposed:  # pycolmap's mapper writes registered images only; anything else would not round-trip
        raise ValueError(f"{model_dir}: images without a pose in the model ({', '.join(unposed[:5])})")
    rec.delete_all_points2D_and_points3D()

    entry_dir = Path(registry) / SCENES_DIR / name
    tmp = entry_dir.with_name(f".{name}.partial")
    if tmp.exists():
        shutil.rmtree(tmp)
    (tmp / "model").mkdir(parents=True)
    rec.write_text(str(tmp / "model"))
    # COLMAP's text header carries statistics (mean observations): drop comments for stable diffs
    for f in _MODEL_FILES:
        p = tmp / "model" / f
        if p.is_file():
            lines = [ln for ln in p.read_text().splitlines() if not ln.startswith("#")]
            p.write_text("\n".join(lines) + ("\n" if lines else ""))

    pairs_lines = [ln.split() for ln in (set_dir / "pairs.txt").read_text().splitlines() if ln.strip()]
    meta = [json.loads(ln) for ln in (set_dir / "pairs_meta.jsonl").read_text().splitlines() if ln.strip()]
    verify = json.loads((set_dir / "verify.json").read_text())
    if len(meta) != len(pairs_lines) or len(verify["pairs"]) != len(pairs_lines):
        raise ValueError(f"{set_dir}: pairs.txt, pairs_meta.jsonl and verify.json disagree on the number of pairs")
    records = []
    for cols, m, v in zip(pairs_lines, meta, verify["pairs"]):
        n0, n1 = cols[0].removeprefix("images/"), cols[1].removeprefix("images/")
        if [n0, n1] != v["pair"]:
            raise ValueError(f"{set_dir}: verify.json pair {v['pair']} out of step with pairs.txt ({n0}, {n1})")
        records.append(
            {
                "image0": n0,
                "image1": n1,
                **{k: m[k] for k in ("gt_rot_deg", "baseline_over_depth", "covisibility", "shared_points")},
                "check": {
                    k: v[k]
                    for k in (
                        "n_matches",
                        "gt_inliers_1px",
                        "poselib_inliers",
                        "poselib_support_1px",
                        "support_ratio",
                        "err_R",
                        "err_t",
                    )
                },
            }
        )
    src_root, _ = photos.find_images(photo_folder)
    names = sorted(im.name for im in rec.images.values())
    hashes = {n: sha256_file(src_root / n) for n in names}
    vs = verify["summary"]
    readme = (set_dir / "README.md").read_text() if (set_dir / "README.md").is_file() else ""
    entry = {
        "version": _FORMAT_VERSION,
        "name": name,
        "settings": {
            k: settings[k]
            for k in ("matcher", "max_side", "camera", "seed", "mapper", "sift_max_features")
            if k in settings
        },
        "images": len(settings["images"]),
        "registered": len(names),
        "unregistered": sorted(set(settings["images"]) - set(names)),
        "source_sha256": hashes,
        "undistorted_cameras": [_camera_record(c) for _, c in sorted(und.cameras.items())],
        "image_cameras": {im.name: int(im.camera_id) for im in und.images.values() if im.has_pose},
        "figures": {
            "candidates": vs["candidates"],
            "kept": vs["pairs"],
            "dropped": _count_reasons(verify.get("dropped", [])),
            "median_err_R": vs["median_err_R"],
            "median_err_t": vs["median_err_t"],
            "median_err": vs["median_err"],
            "share_err_lt5": vs["share_err_lt5"],
            "mean_gt_inlier_ratio_1px": vs["mean_gt_inlier_ratio_1px"],
            "null_test": vs["null_test"],
            "passed": verify["passed"],
            "rule": verify["rule"],
        },
        "built_with": {
            "pycolmap": str(getattr(pycolmap, "__version__", "?")),
            "exported": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
            "set_readme_time": next((ln for ln in readme.splitlines() if "built by" in ln), ""),
        },
    }
    atomic_write_text(tmp / "entry.json", json.dumps(entry, indent=1) + "\n")
    atomic_write_text(tmp / "pairs.jsonl", "".join(json.dumps(r) + "\n" for r in records))
    _replace_dir(tmp, entry_dir)
    return entry_dir


def _count_reasons(dropped: list[dict[str, Any]]) -> dict[str, int]:
    from nacnet.data.photos import _reason_class

    out: dict[str, int] = {}
    for d in dropped:
        r = _reason_class(d["reason"])
        out[r] = out.get(r, 0) + 1
    return out


# --------------------------------------------------------------------------------------------
# build: a registry entry -> a set folder, without SfM


def _entry_digest(registry: Path, name: str) -> str:
    h = hashlib.sha256()
    d = registry / SCENES_DIR / name
    for p in sorted(list((d / "model").glob("*.txt")) + [d / "entry.json", d / "pairs.jsonl"]):
        h.update(p.name.encode())
        h.update(p.read_bytes())
    return h.hexdigest()


def is_built(out: Path, digest: str) -> bool:
    """Whether ``out`` holds a finished build of the entry with this digest."""
    stamp = out / BUILD_STAMP
    if not stamp.is_file() or not (out / "pairs.txt").is_file():
        return False
    try:
        return json.loads(stamp.read_text()).get("entry_sha256") == digest
    except (OSError, ValueError):
        return False


def build_scene(
    name: str,
    out: str | os.PathLike,
    *,
    registry: str | os.PathLike | None = None,
    shared_data: str | os.PathLike | None = None,
    photo_folder: str | os.PathLike | None = None,
    check_sources: bool = True,
    log: Callable[[str], None] = print,
) -> Path:
    """Build the set folder of a photo scene from its registry entry, without SfM.

    Steps: the committed model -> a COLMAP model folder; ``pycolmap.undistort_images`` of the
    source images (``shared_data/<folder>/images``, or ``photo_folder``) with the SfM build's
    options; the undistorted cameras must equal the entry's (``ValueError`` otherwise: another
    pycolmap would silently change K); then ``images/``, ``pairs.txt``, ``pairs_meta.jsonl``,
    ``verify.json`` (the registry's check figures), ``README.md``. A finished build with the same
    entry is reused (``out/.registry_build.json``); an interrupted one starts again (written to
    ``out.partial``, renamed when complete).

    Args:
        name: the scene. out: the set folder to write. registry: the registry folder (default
        :func:`default_registry`). shared_data: the shared data root (default
        :func:`default_shared_data`). photo_folder: the source photo folder instead of the
        registry's. check_sources: compare the source images' SHA-256 with the entry's.
    Returns:
        ``out``.
    Raises:
        FileNotFoundError: missing entry or images; ValueError: changed source images, or
        undistorted cameras that differ from the entry's.
    """
    from nacnet.data import photos
    from nacnet.data.colmap import import_pycolmap

    registry = Path(registry) if registry is not None else default_registry()
    out = Path(out)
    digest = _entry_digest(registry, name)
    if is_built(out, digest):
        return out
    entry, pairs = read_entry(registry, name)
    scenes = load_registry(registry) if (registry / REGISTRY_FILE).is_file() else {}
    if photo_folder is None:
        if name not in scenes:
            raise ValueError(f"scene {name!r} is not in {registry / REGISTRY_FILE}: give the photo folder")
        photo_folder = Path(shared_data if shared_data is not None else default_shared_data()) / scenes[name].folder
    root, _ = photos.find_images(photo_folder)
    if check_sources:
        for n, h in entry["source_sha256"].items():
            p = root / n
            if not p.is_file():
                raise FileNotFoundError(f"{name}: source image missing: {p}")
            if sha256_file(p) != h:
                raise ValueError(
                    f"{name}: source image {p} differs from the one the registry entry was built from "
                    "(SHA-256): rebuild the entry with nacnet prepare --from photos"
                )

    pycolmap = import_pycolmap()
    pycolmap.logging.minloglevel = 2
    tmp = out.with_name(out.name + ".partial")
    if tmp.exists():
        shutil.rmtree(tmp)
    work = tmp / photos.WORK_DIR
    (work / "model").mkdir(parents=True)
    for f in _MODEL_FILES:
        src = registry / SCENES_DIR / name / "model" / f
        if src.is_file():
            shutil.copyfile(src, work / "model" / f)
    opts = pycolmap.UndistortCameraOptions()
    opts.max_image_size = int(entry["settings"]["max_side"])
    pycolmap.undistort_images(
        str(work / "undistorted"),
        str(work / "model"),
        str(root),
        undistort_options=opts,
        jpeg_quality=photos.JPEG_QUALITY,
    )
    und = pycolmap.Reconstruction(str(work / "undistorted" / "sparse"))
    want = {c["camera_id"]: c for c in entry["undistorted_cameras"]}
    for cid, cam in und.cameras.items():
        got, ref = _camera_record(cam), want.get(int(cid))
        if (
            ref is None
            or got["model"] != ref["model"]
            or (got["width"], got["height"]) != (ref["width"], ref["height"])
            or not np.allclose(got["params"], ref["params"], rtol=1e-12, atol=1e-9)
        ):
            raise ValueError(
                f"{name}: undistorted camera {cid} is {got}, the registry entry has {ref} "
                "(another pycolmap version?): the set would not be the registry's"
            )

    views = {v.name: v for v in photos._views(und).values()}
    img_out = tmp / "images"
    lines, meta, per_pair = [], [], []
    used = sorted({n for p in pairs for n in (p["image0"], p["image1"])})
    for n in used:
        if n not in views:
            raise ValueError(f"{name}: pair image {n} is not a registered image of the entry's model")
    for n in sorted(views):
        dst = img_out / n
        dst.parent.mkdir(parents=True, exist_ok=True)
        os.replace(work / "undistorted" / "images" / n, dst)
        photos.clear_exif_orientation(dst)  # as build_photo_set: the pixels as stored
    for k, p in enumerate(pairs):
        v0, v1 = views[p["image0"]], views[p["image1"]]
        R = v1.R @ v0.R.T
        t = v1.t - R @ v0.t
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, t
        lines.append(f"images/{v0.name} images/{v1.name} 0 0 {photos._fmt(v0.K)} {photos._fmt(v1.K)} {photos._fmt(T)}")
        ch = p["check"]
        meta.append(
            {
                "index": k,
                "image0": f"images/{v0.name}",
                "image1": f"images/{v1.name}",
                **{key: p[key] for key in ("gt_rot_deg", "baseline_over_depth", "covisibility", "shared_points")},
                "check_err_R": None if ch["err_R"] is None else round(ch["err_R"], 3),
                "check_err_t": None if ch["err_t"] is None else round(ch["err_t"], 3),
                "check_support_ratio": round(ch["support_ratio"], 3),
            }
        )
        per_pair.append({"pair": [v0.name, v1.name], **ch})
    shutil.rmtree(work / "undistorted" / "images", ignore_errors=True)
    atomic_write_text(tmp / "pairs.txt", "\n".join(lines) + "\n")
    atomic_write_text(tmp / "pairs_meta.jsonl", "".join(json.dumps(m) + "\n" for m in meta))
    atomic_write_text(
        tmp / "verify.json",
        json.dumps(
            {
                "summary": entry["figures"],
                "from_registry": True,
                "passed": entry["figures"]["passed"],
                "pairs": per_pair,
            },
            indent=1,
        ),
    )
    sc = scenes.get(name)
    f = entry["figures"]
    atomic_write_text(
        tmp / "README.md",
        "\n".join(
            [
                f"# {name} (from the scene registry)",
                "",
                f"Built by `nacnet prepare --from registry` from `{registry / SCENES_DIR / name}` (no SfM): the committed "
                f"reconstruction, undistorted from `{root}`; pairs and their check figures are the registry's.",
                "",
                f"- **Kind / role**: {sc.kind} / {sc.role}" if sc else "- **Kind / role**: not in registry.json",
                f"- **Source**: {sc.source}" if sc else "",
                f"- **Licence**: {sc.licence}" if sc else "",
                f"- **Pairs**: {len(lines)}; registered images {entry['registered']} of {entry['images']}; pose check: median "
                f"err R / t vs PoseLib {f['median_err_R']} / {f['median_err_t']} deg, null test z = {f['null_test']['z']}.",
                "",
                "Format: `../shared/data/README.md` (T_0to1 maps camera-0 to camera-1 coordinates; K in OpenCV pixels).",
                "",
            ]
        ),
    )
    atomic_write_text(tmp / BUILD_STAMP, json.dumps({"entry_sha256": digest, "scene": name}) + "\n")
    _replace_dir(tmp, out)
    return out


def build_wide_set(
    out: str | os.PathLike, *, registry: str | os.PathLike | None = None, shared_data: str | os.PathLike | None = None
) -> Path:
    """The wide-baseline validation set folder: ``registry/validation/wide_baseline.txt`` (38
    columns, images ``images/<set>/<file>``) with the images copied from the shared GT sets."""
    registry = Path(registry) if registry is not None else default_registry()
    shared = Path(shared_data) if shared_data is not None else default_shared_data()
    src = registry / VALIDATION_DIR / f"{WIDE_SET}.txt"
    out = Path(out)
    digest = hashlib.sha256(src.read_bytes()).hexdigest()
    if is_built(out, digest):
        return out
    tmp = out.with_name(out.name + ".partial")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    for line in src.read_text().splitlines():
        if not line.strip() or line.startswith("#"):
            continue
        for rel in line.split()[:2]:
            _, set_name, file = rel.split("/", 2)
            dst = tmp / rel
            if not dst.is_file():
                dst.parent.mkdir(parents=True, exist_ok=True)
                shutil.copyfile(shared / set_name / "images" / file, dst)
    shutil.copyfile(src, tmp / "pairs.txt")
    meta = registry / VALIDATION_DIR / f"{WIDE_SET}_meta.jsonl"
    if meta.is_file():
        shutil.copyfile(meta, tmp / "pairs_meta.jsonl")
    atomic_write_text(
        tmp / "README.md",
        f"# {WIDE_SET}\n\nWide-baseline validation pairs (30-60 deg, true GT), "
        f"copied from `{src}` by `nacnet prepare --from registry`; see `datasets/README.md`.\n",
    )
    atomic_write_text(tmp / BUILD_STAMP, json.dumps({"entry_sha256": digest, "scene": WIDE_SET}) + "\n")
    _replace_dir(tmp, out)
    return out


def build_registry(
    out_root: str | os.PathLike,
    *,
    registry: str | os.PathLike | None = None,
    shared_data: str | os.PathLike | None = None,
    scenes: list[str] | None = None,
    progress: bool = True,
    log: Callable[[str], None] = print,
) -> dict[str, Path]:
    """Build every photo scene of the registry (or ``scenes``) into ``out_root/<name>`` and the
    wide-baseline set into ``out_root/wide_baseline``; the ``"gt"`` scenes are used from the
    shared data as they are (their ``pairs.txt`` SHA-256 is checked). Cached and resumable:
    finished scenes are skipped. Returns the set folder of every scene (``"gt"``: the shared one).

    Raises:
        ValueError: an unknown scene name, a shared GT set whose pairs changed.
    """
    from tqdm import tqdm

    registry = Path(registry) if registry is not None else default_registry()
    shared = Path(shared_data) if shared_data is not None else default_shared_data()
    out_root = Path(out_root).expanduser()
    out_root.mkdir(parents=True, exist_ok=True)
    reg = load_registry(registry)
    names = list(reg) if scenes is None else list(scenes)
    unknown = [n for n in names if n not in reg and n != WIDE_SET]
    if unknown:
        raise ValueError(f"unknown scene(s) {unknown}: the registry has {sorted(reg)} and {WIDE_SET!r}")
    done: dict[str, Path] = {}
    bar = tqdm(names + ([WIDE_SET] if scenes is None else []), desc="registry sets", unit="set", disable=not progress)
    for n in bar:
        bar.set_postfix_str(n)
        if n == WIDE_SET:
            done[n] = build_wide_set(out_root / WIDE_SET, registry=registry, shared_data=shared)
            continue
        sc = reg[n]
        if sc.type == "gt":
            p = shared / sc.folder / "pairs.txt"
            if not p.is_file():
                raise FileNotFoundError(f"{n}: shared set not found: {p}")
            if sc.pairs_sha256 and sha256_file(p) != sc.pairs_sha256:
                raise ValueError(
                    f"{n}: {p} differs from the pair list the registry fixed (SHA-256): the validation pairs would move"
                )
            done[n] = shared / sc.folder
            continue
        done[n] = build_scene(n, out_root / n, registry=registry, shared_data=shared, log=log)
    return done


# --------------------------------------------------------------------------------------------
# wide-baseline validation pairs from the shared sets with true GT


def absolute_poses(pairs: list[Any]) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray], dict[str, float]]:
    """Per-image ``cam_from_world`` (4, 4) and K (3, 3) of a shared GT set, recovered from its
    pair list by chaining ``T_0to1`` over a spanning tree (breadth first from the first image of
    the first pair; world = that camera). The pairs of one set share one GT frame and unit, so
    ``T_j = T_0to1(i, j) T_i`` holds for every pair: the largest discrepancy of a pair not on the
    tree (rotation in degrees, translation relative to |t|) is returned as a check.

    Args:
        pairs: :class:`nacnet.data.image_pairs.PairInfo` of one set.
    Returns:
        ``(T by image name, K by image name, {"max_rot_deg", "max_trans_rel"})``; images not
        connected to the first one are left out.
    """
    from nacnet.data.pose_check import pose_angles

    if not pairs:
        raise ValueError("absolute_poses: no pairs")
    adj: dict[str, list[tuple[str, np.ndarray]]] = {}
    K: dict[str, np.ndarray] = {}
    for p in pairs:
        a, b = p.path0.name, p.path1.name
        adj.setdefault(a, []).append((b, p.T_0to1))
        adj.setdefault(b, []).append((a, np.linalg.inv(p.T_0to1)))
        K[a], K[b] = p.K0, p.K1
    start = pairs[0].path0.name
    T = {start: np.eye(4)}
    queue = [start]
    while queue:
        a = queue.pop(0)
        for b, Tab in adj[a]:
            if b not in T:
                T[b] = Tab @ T[a]
                queue.append(b)
    worst_r, worst_t = 0.0, 0.0
    for p in pairs:
        a, b = p.path0.name, p.path1.name
        if a in T and b in T:
            Trel = T[b] @ np.linalg.inv(T[a])
            worst_r = max(
                worst_r, pose_angles(Trel[:3, :3], np.array([1.0, 0, 0]), p.T_0to1[:3, :3], np.array([1.0, 0, 0]))[0]
            )
            worst_t = max(
                worst_t,
                float(np.linalg.norm(Trel[:3, 3] - p.T_0to1[:3, 3]) / max(np.linalg.norm(p.T_0to1[:3, 3]), 1e-12)),
            )
    return T, {n: K[n] for n in T}, {"max_rot_deg": worst_r, "max_trans_rel": worst_t}


def wide_pairs(
    shared_data: str | os.PathLike,
    sets: list[str],
    *,
    min_deg: float = 30.0,
    max_deg: float = 60.0,
    min_support: int = 30,
    seed: int = 0,
    cache_dir: str | os.PathLike | None = None,
    progress: bool = True,
) -> tuple[list[str], list[dict[str, Any]]]:
    """Wide-baseline pairs (GT rotation in ``(min_deg, max_deg]``) of shared sets with true GT.

    Candidates: every two images of a set whose chained GT poses (:func:`absolute_poses`) differ
    by a rotation in the window. Kept when the true GT explains the two images' SIFT ratio-test
    matches (the pose check's SIFT-4000, ratio 0.8): at least ``min_support`` matches within
    1 px (Sampson) of the GT epipolar geometry, and more than under every one of 40 perturbed
    poses (R off 3-10 deg, t off 5-20 deg; :func:`nacnet.data.pose_check.null_test` on the pair
    alone) with z >= 3. No pose is estimated: the selection is by the GT only, so it favours
    no estimator (it needs SIFT matches on the true epipolar lines, which every method's input
    needs too).

    Returns:
        ``(pairs.txt lines with paths images/<set>/<file>, meta records)``.
    """
    from tqdm import tqdm

    from nacnet.data import pose_check
    from nacnet.data.image_pairs import read_pairs_file
    from nacnet.data.photos import _fmt

    shared = Path(shared_data)
    lines, meta = [], []
    for s in sets:
        prs = read_pairs_file(shared / s / "pairs.txt")
        T, K, chk = absolute_poses(prs)
        if chk["max_rot_deg"] > 1e-4 or chk["max_trans_rel"] > 1e-4:
            raise ValueError(
                f"{s}: its pairs are not one consistent GT frame (chained poses off by "
                f"{chk['max_rot_deg']:.2g} deg / {chk['max_trans_rel']:.2g} relative)"
            )
        names = sorted(T)
        cands = []
        for a_i, a in enumerate(names):
            for b in names[a_i + 1 :]:
                Trel = T[b] @ np.linalg.inv(T[a])
                rot = pose_check.pose_angles(Trel[:3, :3], np.array([1.0, 0, 0]), np.eye(3), np.array([1.0, 0, 0]))[0]
                if min_deg < rot <= max_deg and np.linalg.norm(Trel[:3, 3]) > 0:
                    cands.append((a, b, Trel, rot))
        for a, b, Trel, rot in tqdm(cands, desc=f"wide pairs {s}", unit="pair", disable=not progress):
            k0, k1 = pose_check.ratio_matches(shared / s / "images" / a, shared / s / "images" / b, cache_dir=cache_dir)
            R, t = Trel[:3, :3], Trel[:3, 3]
            sup = pose_check.support(R, t, k0, k1, K[a], K[b])
            nt = pose_check.null_test([(R, t, k0, k1, K[a], K[b])], seed=seed)
            ok = sup >= min_support and nt["passed"]
            rec = {
                "set": s,
                "image0": f"images/{s}/{a}",
                "image1": f"images/{s}/{b}",
                "gt_rot_deg": round(rot, 3),
                "matches": int(len(k0)),
                "gt_support_1px": int(sup),
                "null_wrong_max": nt["wrong_max"],
                "null_z": nt["z"],
                "kept": bool(ok),
            }
            meta.append(rec)
            if ok:
                lines.append(f"images/{s}/{a} images/{s}/{b} 0 0 {_fmt(K[a])} {_fmt(K[b])} {_fmt(Trel)}")
    return lines, meta


__all__ = [
    "absolute_poses",
    "wide_pairs",
    "KINDS",
    "ROLES",
    "Scene",
    "build_registry",
    "build_scene",
    "build_wide_set",
    "default_registry",
    "default_shared_data",
    "export_entry",
    "load_registry",
    "read_entry",
    "sha256_file",
]
