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

import hashlib
import json
import os
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from nacnet.data.colmap import import_pycolmap
from nacnet.data.photo_pairs import _views
from nacnet.data.photo_report import _fmt
from nacnet.data.photo_sfm import JPEG_QUALITY, WORK_DIR, find_images
from nacnet.data.photos import clear_exif_orientation
from nacnet.data.registry_entry import (  # re-exported: public names of this module (the format, export)
    _MODEL_FILES,
    BUILD_STAMP,
    KINDS,
    REGISTRY_FILE,
    ROLES,
    SCENES_DIR,
    VALIDATION_DIR,
    WIDE_SET,
    Scene,
    _camera_record,
    _replace_dir,
    default_registry,
    default_shared_data,
    export_entry,
    load_registry,
    read_entry,
    sha256_file,
)
from nacnet.data.registry_wide import absolute_poses, wide_pairs  # re-exported: public names of this module
from nacnet.io import atomic_write_text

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


def _check_source_images(name: str, root: Path, entry: dict[str, Any]) -> None:
    """FileNotFoundError / ValueError when a source image of the entry is missing or changed (SHA-256)."""
    for n, h in entry["source_sha256"].items():
        p = root / n
        if not p.is_file():
            raise FileNotFoundError(f"{name}: source image missing: {p}")
        if sha256_file(p) != h:
            raise ValueError(
                f"{name}: source image {p} differs from the one the registry entry was built from "
                "(SHA-256): rebuild the entry with nacnet prepare --from photos"
            )


def _undistort_entry(pycolmap: Any, model_src: Path, work: Path, root: Path, entry: dict[str, Any], name: str) -> Any:
    """The committed model (``model_src``) copied to ``work/model``, undistorted from ``root``
    into ``work/undistorted`` with the SfM build's options; returns the undistorted
    reconstruction. ValueError when its cameras differ from the entry's (another pycolmap)."""
    (work / "model").mkdir(parents=True)
    for f in _MODEL_FILES:
        src = model_src / f
        if src.is_file():
            shutil.copyfile(src, work / "model" / f)
    opts = pycolmap.UndistortCameraOptions()
    opts.max_image_size = int(entry["settings"]["max_side"])
    pycolmap.undistort_images(
        str(work / "undistorted"),
        str(work / "model"),
        str(root),
        undistort_options=opts,
        jpeg_quality=JPEG_QUALITY,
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
    return und


def _pair_files(
    views: dict[str, Any], pairs: list[dict[str, Any]]
) -> tuple[list[str], list[dict[str, Any]], list[dict[str, Any]]]:
    """``(pairs.txt lines, pairs_meta.jsonl records, verify.json pairs)`` of the entry's pairs,
    poses ``T_0to1`` from the undistorted views (by image name)."""
    lines, meta, per_pair = [], [], []
    for k, p in enumerate(pairs):
        v0, v1 = views[p["image0"]], views[p["image1"]]
        R = v1.R @ v0.R.T
        t = v1.t - R @ v0.t
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, t
        lines.append(f"images/{v0.name} images/{v1.name} 0 0 {_fmt(v0.K)} {_fmt(v1.K)} {_fmt(T)}")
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
    return lines, meta, per_pair


def _scene_readme(
    name: str, registry: Path, root: Path, sc: Scene | None, entry: dict[str, Any], num_pairs: int
) -> str:
    """The ``README.md`` of a set built from the registry."""
    f = entry["figures"]
    return "\n".join(
        [
            f"# {name} (from the scene registry)",
            "",
            f"Built by `nacnet prepare --from registry` from `{registry / SCENES_DIR / name}` (no SfM): the committed "
            f"reconstruction, undistorted from `{root}`; pairs and their check figures are the registry's.",
            "",
            f"- **Kind / role**: {sc.kind} / {sc.role}" if sc else "- **Kind / role**: not in registry.json",
            f"- **Source**: {sc.source}" if sc else "",
            f"- **Licence**: {sc.licence}" if sc else "",
            f"- **Pairs**: {num_pairs}; registered images {entry['registered']} of {entry['images']}; pose check: median "
            f"err R / t vs PoseLib {f['median_err_R']} / {f['median_err_t']} deg, null test z = {f['null_test']['z']}.",
            "",
            "Format: `../shared/data/README.md` (T_0to1 maps camera-0 to camera-1 coordinates; K in OpenCV pixels).",
            "",
        ]
    )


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
    root, _ = find_images(photo_folder)
    if check_sources:
        _check_source_images(name, root, entry)

    pycolmap = import_pycolmap()
    pycolmap.logging.minloglevel = 2
    tmp = out.with_name(out.name + ".partial")
    if tmp.exists():
        shutil.rmtree(tmp)
    work = tmp / WORK_DIR
    und = _undistort_entry(pycolmap, registry / SCENES_DIR / name / "model", work, root, entry, name)

    views = {v.name: v for v in _views(und).values()}
    img_out = tmp / "images"
    used = sorted({n for p in pairs for n in (p["image0"], p["image1"])})
    for n in used:
        if n not in views:
            raise ValueError(f"{name}: pair image {n} is not a registered image of the entry's model")
    for n in sorted(views):
        dst = img_out / n
        dst.parent.mkdir(parents=True, exist_ok=True)
        os.replace(work / "undistorted" / "images" / n, dst)
        clear_exif_orientation(dst)  # as build_photo_set: the pixels as stored
    lines, meta, per_pair = _pair_files(views, pairs)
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
    atomic_write_text(tmp / "README.md", _scene_readme(name, registry, root, scenes.get(name), entry, len(lines)))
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
