"""``nacnet prepare --from photos``: reconstruction of a photo folder into a checked pair set.

The main test rebuilds 8 images of ``lund_door`` (a shared set with true GT) at a small size and
compares the kept pairs' pseudo-GT with the true GT: relative rotations and translation
directions (the pseudo-GT is up to a similarity).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

pytest.importorskip("pycolmap")

from nacnet.data import pose_check  # noqa: E402
from nacnet.data.image_pairs import read_pairs_file  # noqa: E402
from nacnet.data.photos import build_photo_set, find_images  # noqa: E402

NUM_IMAGES = 8
MAX_SIDE = 400
# Tolerances against the true GT. The shared lund_door GT (a COLMAP model at 1024 px) agrees with
# Olsson's independent cameras to 0.2-0.6 deg (its README): a pseudo-GT better than 1 deg in
# rotation is as good as the reference allows, and far below the 3-10 deg errors of the wrong
# poses the check must reject. Translation directions are less well conditioned on short
# baselines (median baseline / depth of these pairs about 0.2), hence 3 deg.
TOL_ROT_DEG = 1.0
TOL_DIR_DEG = 3.0


@pytest.fixture(scope="module")
def lund(tmp_path_factory):
    from conftest import SHARED_DATA, require_shared

    shared_data = require_shared(SHARED_DATA)
    src = Path(shared_data) / "lund_door" / "images"
    photos = tmp_path_factory.mktemp("photos") / "lund"
    (photos / "images").mkdir(parents=True)
    for p in sorted(src.glob("*.jpg"))[:NUM_IMAGES]:
        shutil.copy(p, photos / "images" / p.name)
    out = tmp_path_factory.mktemp("sets") / "lund_photos"
    summary = build_photo_set(photos, out, max_side=MAX_SIDE, progress=False, log=lambda s: None)
    return photos, out, summary, Path(shared_data) / "lund_door"


def test_lund_reconstructs_and_agrees_with_true_gt(lund):
    photos, out, summary, gt_dir = lund
    assert summary.registered == NUM_IMAGES and summary.unregistered == []
    for f in ("pairs.txt", "pairs_meta.jsonl", "verify.json", "README.md", "colmap/database.db"):
        assert (out / f).is_file(), f
    pairs = read_pairs_file(out / "pairs.txt")
    assert len(pairs) == summary.kept >= 15
    gt = {(p.path0.name, p.path1.name): p for p in read_pairs_file(gt_dir / "pairs.txt")}
    errs = []
    for p in pairs:
        img = cv2.imread(str(p.path0))
        h, w = img.shape[:2]
        assert max(h, w) <= MAX_SIDE
        # K in OpenCV pixels of the stored image: the true K scaled by the size ratio (pixel-centre convention)
        K_gt = gt[next(k for k in gt if k[0] == p.path0.name or k[1] == p.path0.name)]
        K_gt = K_gt.K0 if K_gt.path0.name == p.path0.name else K_gt.K1
        s = w / (2 * K_gt[0, 2] + 1)
        assert abs(p.K0[0, 2] - ((K_gt[0, 2] + 0.5) * s - 0.5)) < 0.5 + 1e-6  # principal point fixed at the centre
        assert p.K0[0, 0] == pytest.approx(K_gt[0, 0] * s, rel=0.02)  # self-calibrated focal within 2 %
        key = (p.path0.name, p.path1.name)
        if key in gt:
            errs.append(pose_check.pose_angles(p.R, p.t, gt[key].R, gt[key].t))
    assert len(errs) >= 0.8 * len(pairs)
    errs = np.array(errs)
    print(
        f"pseudo-GT vs true GT on {len(errs)} pairs: rotation median {np.median(errs[:, 0]):.3f} max "
        f"{errs[:, 0].max():.3f} deg, translation direction median {np.median(errs[:, 1]):.3f} max "
        f"{errs[:, 1].max():.3f} deg"
    )
    assert errs[:, 0].max() < TOL_ROT_DEG
    assert errs[:, 1].max() < TOL_DIR_DEG
    verify = json.loads((out / "verify.json").read_text())
    assert verify["passed"] and verify["summary"]["null_test"]["z"] >= 3
    meta = [json.loads(line) for line in (out / "pairs_meta.jsonl").read_text().splitlines()]
    assert [m["image0"] for m in meta] == [f"images/{p.path0.name}" for p in pairs]
    assert all(m["gt_rot_deg"] <= 30 and m["covisibility"] >= 0.3 for m in meta)


def test_second_run_resumes(lund):
    photos, out, summary, _ = lund
    before = (out / "pairs.txt").read_text()
    again = build_photo_set(photos, out, max_side=MAX_SIDE, progress=False, log=lambda s: None)
    assert set(again.reused) == {"features", "matches and model", "undistortion"}
    assert (out / "pairs.txt").read_text() == before
    with pytest.raises(ValueError, match="other settings"):
        build_photo_set(photos, out, max_side=MAX_SIDE + 100, progress=False)


def test_set_is_read_by_benchmark_and_training(lund, tmp_path):
    """The acceptance criterion: ``nacnet benchmark --data SET`` and an ``image_pairs`` training
    source whose ``root`` is the sets' folder (outside data.root) read the set."""
    from nacnet.cli import main
    from nacnet.config import SOURCE_SCHEMAS
    from nacnet.training.data import build_source

    _, out, summary, _ = lund
    rc = main(
        [
            "benchmark",
            "--data",
            str(out),
            "--methods",
            "poselib",
            "--out",
            str(tmp_path / "bench"),
            "--max-pairs",
            "3",
            "--no-progress",
            "--quiet",
        ]
    )
    assert rc == 0
    assert (tmp_path / "bench" / "results.json").is_file()
    src = dict(SOURCE_SCHEMAS["image_pairs"], root=str(out.parent), sets=[out.name])
    ds = build_source(src, "/nonexistent/data/root")
    assert len(ds) == summary.kept
    sample = ds[0]
    assert sample["x"].shape[-1] == 4 and int(sample["labels"].sum()) > 0


def test_unrelated_pictures_error(shared_data, tmp_path):
    folder = tmp_path / "mixed"
    folder.mkdir()
    for name in ("astrovision_vesta", "middlebury_dino", "bundler_kermit", "instantngp_fox"):
        first = sorted((Path(shared_data) / name / "images").iterdir())[0]
        img = cv2.imread(str(first))
        s = 256 / max(img.shape[:2])
        cv2.imwrite(str(folder / f"{name}.jpg"), cv2.resize(img, None, fx=s, fy=s, interpolation=cv2.INTER_AREA))
    with pytest.raises(ValueError, match="one scene"):
        build_photo_set(folder, tmp_path / "out", max_side=256, progress=False)


def test_one_image_and_no_images(shared_data, tmp_path):
    (tmp_path / "one").mkdir()
    shutil.copy(sorted((Path(shared_data) / "lund_door" / "images").iterdir())[0], tmp_path / "one" / "a.jpg")
    with pytest.raises(ValueError, match="only one image"):
        find_images(tmp_path / "one")
    (tmp_path / "none").mkdir()
    (tmp_path / "none" / "notes.txt").write_text("no pictures here")
    with pytest.raises(ValueError, match="no images found"):
        build_photo_set(tmp_path / "none", tmp_path / "out")
    with pytest.raises(FileNotFoundError):
        find_images(tmp_path / "missing")


@pytest.mark.parametrize("folder", ["one", "none"])
def test_cli_errors_are_one_line_exit_2(shared_data, tmp_path, capsys, folder):
    from nacnet.cli import main

    (tmp_path / folder).mkdir()
    if folder == "one":
        shutil.copy(sorted((Path(shared_data) / "lund_door" / "images").iterdir())[0], tmp_path / folder / "a.jpg")
    rc = main(["prepare", "--from", "photos", str(tmp_path / folder), "--out", str(tmp_path / "out"), "--no-progress"])
    err = capsys.readouterr().err.strip()
    assert rc == 2
    assert len(err.splitlines()) == 1 and err.startswith("nacnet prepare: error:")
    assert ("only one image" if folder == "one" else "no images found") in err


def test_sampson_px_matches_opencv():
    rng = np.random.default_rng(0)
    F = rng.normal(size=(3, 3))
    k0, k1 = rng.uniform(0, 500, (50, 2)), rng.uniform(0, 500, (50, 2))
    ref = np.array([cv2.sampsonDistance(np.r_[a, 1.0][:, None], np.r_[b, 1.0][:, None], F) for a, b in zip(k0, k1)])
    np.testing.assert_allclose(pose_check.sampson_px(F, k0, k1) ** 2, ref, rtol=1e-9)


def test_perturb_magnitudes():
    rng = np.random.default_rng(1)
    R0 = cv2.Rodrigues(np.array([0.1, -0.2, 0.3]))[0]
    t0 = np.array([1.0, 0.2, -0.3])
    for _ in range(20):
        R, t = pose_check.perturb(R0, t0, rng)
        eR, et = pose_check.pose_angles(R, t, R0, t0)
        assert 3.0 - 1e-9 <= eR <= 10.0 + 1e-9 and 5.0 - 1e-9 <= et <= 20.0 + 1e-9
        assert np.linalg.norm(t) == pytest.approx(np.linalg.norm(t0))


def test_check_rule_on_true_gt_and_wrong_poses(shared_data):
    """The rule keeps true-GT pairs of a set with GT and rejects wrong poses near them."""
    pairs = read_pairs_file(Path(shared_data) / "lund_door" / "pairs.txt")[:2]
    rule = pose_check.CheckRule()
    rng = np.random.default_rng(0)
    for p in pairs:
        k0, k1 = pose_check.ratio_matches(p.path0, p.path1)
        est = pose_check.estimate_pose(k0, k1, p.K0, p.K1)
        assert pose_check.passes(pose_check.compare(p.R, p.t, est, k0, k1, p.K0, p.K1), rule)[0]
        for _ in range(5):
            Rw, tw = pose_check.perturb(p.R, p.t, rng)
            ok, why = pose_check.passes(pose_check.compare(Rw, tw, est, k0, k1, p.K0, p.K1), rule)
            assert not ok and why


def test_sequential_matcher_and_hdf5(lund, tmp_path):
    """--matcher sequential on 6 frames in name order, and --format hdf5 (the OANet layout of
    the kept pairs, read back by OANetHDF5Dataset)."""
    from nacnet.data.oanet_hdf5 import OANetHDF5Dataset

    photos = lund[0]
    folder = tmp_path / "seq"
    folder.mkdir()
    for p in sorted((photos / "images").iterdir())[:6]:
        shutil.copy(p, folder / p.name)
    out = tmp_path / "seq_set"
    s = build_photo_set(
        folder,
        out,
        matcher="sequential",
        max_side=256,
        hdf5=True,
        max_keypoints=500,
        progress=False,
        log=lambda m: None,
    )
    assert s.registered == 6 and s.kept > 0
    assert s.hdf5 == out / "seq_set-sift-500.hdf5"
    ds = OANetHDF5Dataset(s.hdf5)
    assert len(ds) == s.kept
    pairs = read_pairs_file(out / "pairs.txt")
    np.testing.assert_allclose(ds[0]["R"].double().numpy(), pairs[0].R, atol=1e-6)


def test_camera_groups_by_device(tmp_path):
    from PIL import Image

    from nacnet.data.photos import camera_groups

    def save(name, make, model, size=(64, 48)):
        im = Image.new("RGB", size)
        exif = Image.Exif()
        if make:
            exif[271], exif[272] = make, model
        im.save(tmp_path / name, exif=exif)

    save("a.jpg", "Canon", "A10")
    save("b.jpg", "Canon", "A10")
    save("c.jpg", "NIKON", "D3X")
    save("d.jpg", None, None)
    save("e.jpg", None, None, size=(48, 64))
    names = ["a.jpg", "b.jpg", "c.jpg", "d.jpg", "e.jpg"]
    assert camera_groups(tmp_path, names, "shared") == [["a.jpg", "b.jpg"], ["c.jpg"], ["d.jpg"], ["e.jpg"]]
    assert camera_groups(tmp_path, names, "per-image") == [[n] for n in names]
    with pytest.raises(ValueError, match="camera"):
        camera_groups(tmp_path, names, "single")


def test_find_images_skips_the_output_set_inside_the_folder(tmp_path):
    (tmp_path / "set" / "images").mkdir(parents=True)
    (tmp_path / "sub").mkdir()
    for name in ("a.jpg", "sub/b.PNG", "set/images/a.jpg", ".hidden.jpg", "notes.txt"):
        (tmp_path / name).write_bytes(b"x")
    root, names = find_images(tmp_path, exclude=tmp_path / "set")
    assert root == tmp_path and names == ["a.jpg", "sub/b.PNG"]


@pytest.mark.parametrize("orientation", [6, 8, 3])
def test_clear_exif_orientation_keeps_pixels_and_other_bytes(tmp_path, orientation):
    """pycolmap keeps the source's EXIF in the undistorted JPEG; an Orientation tag other than 1
    would make cv2.imread rotate the image against its K and pose. Reference: PIL's EXIF reader
    and OpenCV's decoder with the orientation ignored."""
    from PIL import Image

    from nacnet.data.photos import clear_exif_orientation

    rng = np.random.default_rng(0)
    img = Image.fromarray(rng.integers(0, 255, (48, 80, 3), dtype=np.uint8))
    exif = Image.Exif()
    exif[0x0112] = orientation
    exif[0x010F] = "TestMake"  # another IFD0 tag that must survive
    path = tmp_path / "a.jpg"
    img.save(path, quality=92, exif=exif.tobytes())
    before = path.read_bytes()
    raw = cv2.imread(str(path), cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
    assert cv2.imread(str(path)).shape[:2] == ((80, 48) if orientation in (6, 8) else (48, 80))

    assert clear_exif_orientation(path) is True
    after = path.read_bytes()
    assert len(after) == len(before) and sum(a != b for a, b in zip(before, after)) == 1
    with Image.open(path) as im:
        assert im.getexif()[0x0112] == 1 and im.getexif()[0x010F] == "TestMake"
    np.testing.assert_array_equal(cv2.imread(str(path)), raw)  # now read as stored
    assert clear_exif_orientation(path) is False  # already 1: untouched

    plain = tmp_path / "b.jpg"
    img.save(plain, quality=92)  # no EXIF at all
    data = plain.read_bytes()
    assert clear_exif_orientation(plain) is False and plain.read_bytes() == data
    png = tmp_path / "c.png"
    img.save(png)
    assert clear_exif_orientation(png) is False
