"""The scene registry's format (:mod:`nacnet.data.registry`): the committed records, read and written.

:func:`load_registry` reads ``registry.json`` (one :class:`Scene` per scene), :func:`read_entry`
one scene's ``entry.json`` and ``pairs.jsonl``; :func:`export_entry` writes a scene's entry
(model in COLMAP text format, undistorted cameras, kept pairs with their check figures, SHA-256
of the source images) from a set built by ``nacnet prepare --from photos``. The files and their
fields are described in :mod:`nacnet.data.registry`, which re-exports every name here.
Coordinates: ``T_0to1`` (X1 = R X0 + t), K in OpenCV pixel convention.
"""

from __future__ import annotations

import datetime
import hashlib
import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from nacnet.data.colmap import import_pycolmap
from nacnet.data.photo_pairs import _reason_class
from nacnet.data.photo_sfm import WORK_DIR, _largest_model, find_images
from nacnet.data.photos import SETTINGS_FILE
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


def _write_model(rec: Any, model_dir: Path) -> None:
    """``rec`` in COLMAP text format under ``model_dir``, without the comment headers (their
    statistics, e.g. mean observations, would make unstable diffs)."""
    rec.write_text(str(model_dir))
    for f in _MODEL_FILES:
        p = model_dir / f
        if p.is_file():
            lines = [ln for ln in p.read_text().splitlines() if not ln.startswith("#")]
            atomic_write_text(p, "\n".join(lines) + ("\n" if lines else ""))


def _pair_records(set_dir: Path) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """``(records, verify)``: the kept pairs of ``set_dir/pairs.txt`` with their figures from
    ``pairs_meta.jsonl`` and ``verify.json`` (the ``pairs.jsonl`` records of an entry), and the
    set's ``verify.json``; ValueError when the three files disagree."""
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
    return records, verify


def _entry_record(
    name: str,
    settings: dict[str, Any],
    names: list[str],
    hashes: dict[str, str],
    und: Any,
    verify: dict[str, Any],
    pycolmap_version: str,
    readme: str,
) -> dict[str, Any]:
    """The ``entry.json`` content of a scene (module docstring of :mod:`nacnet.data.registry`)."""
    vs = verify["summary"]
    return {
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
            "pycolmap": pycolmap_version,
            "exported": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
            "set_readme_time": next((ln for ln in readme.splitlines() if "built by" in ln), ""),
        },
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
    pycolmap = import_pycolmap()
    set_dir = Path(set_dir)
    work = set_dir / WORK_DIR
    if not (work / SETTINGS_FILE).is_file():
        raise ValueError(f"{set_dir} is not a set built by nacnet prepare --from photos (no colmap/settings.json)")
    settings = json.loads((work / SETTINGS_FILE).read_text())
    model_dir = _largest_model(work / "sparse")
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
    _write_model(rec, tmp / "model")
    records, verify = _pair_records(set_dir)
    src_root, _ = find_images(photo_folder)
    names = sorted(im.name for im in rec.images.values())
    hashes = {n: sha256_file(src_root / n) for n in names}
    readme = (set_dir / "README.md").read_text() if (set_dir / "README.md").is_file() else ""
    version = str(getattr(pycolmap, "__version__", "?"))
    entry = _entry_record(name, settings, names, hashes, und, verify, version, readme)
    atomic_write_text(tmp / "entry.json", json.dumps(entry, indent=1) + "\n")
    atomic_write_text(tmp / "pairs.jsonl", "".join(json.dumps(r) + "\n" for r in records))
    _replace_dir(tmp, entry_dir)
    return entry_dir


def _count_reasons(dropped: list[dict[str, Any]]) -> dict[str, int]:
    out: dict[str, int] = {}
    for d in dropped:
        r = _reason_class(d["reason"])
        out[r] = out.get(r, 0) + 1
    return out
