"""The scene registry: a set rebuilt from a registry entry equals the one SfM built.

A small folder (5 images of ``lund_door`` at 320 px) is reconstructed by ``nacnet prepare --from
photos`` (pycolmap SfM), exported into a registry entry, and rebuilt from the entry into a fresh
folder with pycolmap's feature extraction, matching and mapper disabled. The reference for the
poses is the SfM build's own binary model, composed with pycolmap's ``Rigid3d`` algebra (not
nacnet's numpy code): same pairs in the same order, K and T_0to1 to 1e-9, identical images.
The committed registry is checked for its acceptance figures (scenes, kinds, split by scene).
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pycolmap")

from nacnet.data.image_pairs import read_pairs_file  # noqa: E402
from nacnet.data.photos import build_photo_set  # noqa: E402
from nacnet.data.registry import KINDS, build_scene, default_registry, export_entry, load_registry  # noqa: E402

NUM_IMAGES = 5
MAX_SIDE = 320


@pytest.fixture(scope="module")
def sfm_and_registry(tmp_path_factory):
    from conftest import SHARED_DATA

    shared = Path(os.path.abspath(SHARED_DATA))
    if not shared.is_dir():
        pytest.skip(f"shared data not found at {shared}")
    photos = tmp_path_factory.mktemp("photos") / "lund5"
    (photos / "images").mkdir(parents=True)
    for p in sorted((shared / "lund_door" / "images").glob("*.jpg"))[:NUM_IMAGES]:
        shutil.copy(p, photos / "images" / p.name)
    sfm = tmp_path_factory.mktemp("sets") / "lund5"
    summary = build_photo_set(photos, sfm, max_side=MAX_SIDE, progress=False, log=lambda s: None)
    assert summary.kept >= 3
    reg = tmp_path_factory.mktemp("registry")
    export_entry(sfm, reg, "lund5", photos)
    return photos, sfm, reg


def _no_sfm(monkeypatch):
    import pycolmap

    def forbidden(*a, **k):
        raise AssertionError("SfM ran while building from the registry")

    for fn in ("extract_features", "match_exhaustive", "match_sequential", "incremental_mapping"):
        monkeypatch.setattr(pycolmap, fn, forbidden)


def test_registry_build_equals_sfm_build(sfm_and_registry, tmp_path, monkeypatch):
    import pycolmap

    photos, sfm, reg = sfm_and_registry
    _no_sfm(monkeypatch)
    out = build_scene("lund5", tmp_path / "lund5", registry=reg, photo_folder=photos)

    ref_pairs = read_pairs_file(sfm / "pairs.txt")
    got_pairs = read_pairs_file(out / "pairs.txt")
    assert [(p.path0.name, p.path1.name) for p in got_pairs] == [(p.path0.name, p.path1.name) for p in ref_pairs]

    # independent reference: the SfM build's binary model, pycolmap's own pose algebra
    und = pycolmap.Reconstruction(str(sfm / "colmap" / "undistorted" / "sparse"))
    by_name = {im.name: im for im in und.images.values()}
    for p in got_pairs:
        i0, i1 = by_name[p.path0.name], by_name[p.path1.name]
        T_ref = (i1.cam_from_world() * i0.cam_from_world().inverse()).matrix()
        np.testing.assert_allclose(p.T_0to1[:3, :4], T_ref, atol=1e-9, rtol=0)
        for K, im in ((p.K0, i0), (p.K1, i1)):
            K_ref = np.array(und.cameras[im.camera_id].calibration_matrix())
            K_ref[:2, 2] -= 0.5  # OpenCV pixel centres
            np.testing.assert_allclose(K, K_ref, atol=1e-9, rtol=0)
        for name in (p.path0.name, p.path1.name):
            assert (out / "images" / name).read_bytes() == (sfm / "images" / name).read_bytes(), name
    # the whole pair lists agree line by line (same formatting)
    assert (out / "pairs.txt").read_text() == (sfm / "pairs.txt").read_text()
    assert (out / "pairs_meta.jsonl").read_text() == (sfm / "pairs_meta.jsonl").read_text()

    # a second call reuses the finished build; a changed source image is refused
    stamp = (out / ".registry_build.json").stat().st_mtime_ns
    build_scene("lund5", out, registry=reg, photo_folder=photos)
    assert (out / ".registry_build.json").stat().st_mtime_ns == stamp
    bad = tmp_path / "bad"
    shutil.copytree(photos, bad)
    victim = sorted((bad / "images").iterdir())[0]
    victim.write_bytes(victim.read_bytes()[:-10])
    with pytest.raises(ValueError, match="differs from the one the registry entry"):
        build_scene("lund5", tmp_path / "other", registry=reg, photo_folder=bad)


def test_entry_has_no_points_and_is_exact_text(sfm_and_registry):
    _, sfm, reg = sfm_and_registry
    model = reg / "scenes" / "lund5" / "model"
    assert (model / "points3D.txt").read_text().strip() == ""
    lines = [ln for ln in (model / "images.txt").read_text().splitlines()]
    assert all(ln == "" for ln in lines[1::2]), "2-D observations must not be stored"
    entry = json.loads((reg / "scenes" / "lund5" / "entry.json").read_text())
    assert entry["registered"] == NUM_IMAGES and len(entry["source_sha256"]) == NUM_IMAGES


def test_cli_model_reuse(sfm_and_registry, tmp_path, monkeypatch):
    from nacnet.cli import main

    photos, sfm, reg = sfm_and_registry
    _no_sfm(monkeypatch)
    rc = main(
        [
            "prepare",
            "--from",
            "photos",
            str(photos),
            "--out",
            str(tmp_path / "s"),
            "--model",
            str(reg / "scenes" / "lund5"),
            "--no-progress",
        ]
    )
    assert rc == 0
    assert (tmp_path / "s" / "pairs.txt").read_text() == (sfm / "pairs.txt").read_text()


def test_committed_registry_acceptance():
    reg = default_registry()
    if not (reg / "registry.json").is_file():
        pytest.skip("no committed registry")
    scenes = load_registry(reg)
    assert len(scenes) >= 25
    val = json.loads((reg / "validation" / "validation.json").read_text())
    kinds = {g["kind"] for g in val["groups"]}
    assert set(KINDS) <= kinds
    n_pairs = sum(len(g["pairs"]) for g in val["groups"])
    assert n_pairs >= 350
    val_scenes = {s for g in val["groups"] for s in g["scenes"]}
    for name in val_scenes:
        assert scenes[name].role == "validation", name
    for name, sc in scenes.items():
        if sc.role == "validation":
            assert name in val_scenes, name
        if sc.type == "photos":
            assert (reg / "scenes" / name / "entry.json").is_file(), name
    for gt in ("strecha_castlep30", "middlebury_dino", "sceaux_castle", "bundler_kermit"):
        assert scenes[gt].role == "validation"


def test_committed_scene_rebuilds_without_sfm(tmp_path, monkeypatch):
    """A committed entry (bundler_et, 9 images) rebuilt from ../shared with SfM disabled: the
    entry's pairs in order, T_0to1 equal to pycolmap's own composition of the committed model's
    poses (1e-9), K equal to pycolmap's undistorted camera, the rotation angles the entry
    recorded at export, and images readable in the orientation of their K."""
    import cv2
    import pycolmap
    from conftest import SHARED_DATA

    from nacnet.data.pose_check import pose_angles
    from nacnet.data.registry import read_entry

    reg = default_registry()
    if not (reg / "scenes" / "bundler_et" / "entry.json").is_file():
        pytest.skip("no committed bundler_et entry")
    shared = Path(os.path.abspath(SHARED_DATA))
    if not (shared / "photos" / "bundler_et").is_dir():
        pytest.skip(f"shared photos not found at {shared}")
    _no_sfm(monkeypatch)
    out = build_scene("bundler_et", tmp_path / "bundler_et", registry=reg, shared_data=shared)
    entry, recs = read_entry(reg, "bundler_et")
    got = read_pairs_file(out / "pairs.txt")
    assert [(p.path0.name, p.path1.name) for p in got] == [(r["image0"], r["image1"]) for r in recs]

    model = pycolmap.Reconstruction(str(reg / "scenes" / "bundler_et" / "model"))
    by_name = {im.name: im for im in model.images.values()}
    cams = {c["camera_id"]: c for c in entry["undistorted_cameras"]}
    for p, r in zip(got, recs):
        i0, i1 = by_name[p.path0.name], by_name[p.path1.name]
        T_ref = (i1.cam_from_world() * i0.cam_from_world().inverse()).matrix()
        np.testing.assert_allclose(p.T_0to1[:3, :4], T_ref, atol=1e-9, rtol=0)
        rot = pose_angles(p.T_0to1[:3, :3], np.array([1.0, 0, 0]), np.eye(3), np.array([1.0, 0, 0]))[0]
        assert abs(rot - r["gt_rot_deg"]) < 2e-3
        for K, name in ((p.K0, p.path0.name), (p.K1, p.path1.name)):
            c = cams[entry["image_cameras"][name]]
            cam = pycolmap.Camera.create_from_model_name(1, c["model"], 1.0, c["width"], c["height"])
            cam.params = c["params"]
            K_ref = np.array(cam.calibration_matrix())
            K_ref[:2, 2] -= 0.5
            np.testing.assert_allclose(K, K_ref, atol=1e-9, rtol=0)
            img = cv2.imread(str(out / "images" / name))
            assert img.shape[:2] == (c["height"], c["width"]), name
