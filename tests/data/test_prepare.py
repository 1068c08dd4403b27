"""``nacnet prepare`` end to end on 3 images of lund_door: from the image-pair folder and from a
COLMAP reconstruction written with pycolmap from the same GT poses; read back with h5py and with
OANetHDF5Dataset, checked against independent computations (numpy, OpenCV)."""

from __future__ import annotations

import os
import shutil
from collections import Counter
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest
from conftest import require_shared
from helpers import essential_np

from nacnet.cli import main as cli_main
from nacnet.data.image_pairs import read_pairs_file
from nacnet.data.matching import match_images
from nacnet.data.oanet_hdf5 import OANET_KEYS, OANetHDF5Dataset
from nacnet.data.prepare import NoPairsError, PairRecord, write_oanet_hdf5

pycolmap = pytest.importorskip("pycolmap")

IMAGES = ("DSC_0001.jpg", "DSC_0002.jpg", "DSC_0003.jpg")
SHARED_DATA = os.environ.get("NACNET_SHARED_DATA", str(Path(__file__).resolve().parents[3] / "shared" / "data"))


@pytest.fixture(scope="module")
def set_folder(tmp_path_factory) -> Path:
    src = Path(SHARED_DATA).resolve() / "lund_door"
    require_shared(src / "pairs.txt", "the lund_door development set")
    root = tmp_path_factory.mktemp("door3")
    (root / "images").mkdir()
    for name in IMAGES:
        shutil.copy(src / "images" / name, root / "images" / name)
    lines = [
        ln
        for ln in (src / "pairs.txt").read_text().splitlines()
        if ln.split() and Path(ln.split()[0]).name in IMAGES and Path(ln.split()[1]).name in IMAGES
    ]
    assert len(lines) == 3
    (root / "pairs.txt").write_text("\n".join(lines) + "\n")
    return root


def build_model(set_folder: Path, out: Path, width: int | None = None, n_points: int = 120, extra_12: int = 0) -> Path:
    """A COLMAP reconstruction of the 3 images from the GT poses (image 0 = world frame), PINHOLE
    camera = pairs.txt K with the principal point shifted +0.5 (COLMAP pixel convention), and 3D
    points in front of camera 0 observed by all 3 images (plus ``extra_12`` seen by images 1-2)."""
    pairs = read_pairs_file(set_folder / "pairs.txt")
    K = pairs[0].K0
    poses = [np.eye(4), pairs[0].T_0to1, pairs[1].T_0to1]
    w, h = width or 685, 1024
    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera.create_from_model_name(1, "PINHOLE", 1.0, w, h)
    cam.params = [K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5]
    rec.add_camera_with_trivial_rig(cam)
    rng = np.random.default_rng(0)
    d = np.linalg.norm(poses[1][:3, 3])
    m = 6 * (n_points + extra_12)
    X = np.column_stack([rng.uniform(-0.2, 0.2, m), rng.uniform(-0.3, 0.3, m), np.ones(m)]) * rng.uniform(
        4 * d, 8 * d, (m, 1)
    )
    uv = [cam.img_from_cam(X @ T[:3, :3].T + T[:3, 3]) for T in poses]
    inside = np.all([(u[:, 0] > 0) & (u[:, 0] < w) & (u[:, 1] > 0) & (u[:, 1] < h) for u in uv], axis=0)
    idx = np.flatnonzero(inside)[: n_points + extra_12]
    assert len(idx) == n_points + extra_12
    for k, (name, T) in enumerate(zip(IMAGES, poses), start=1):
        rec.add_image_with_trivial_frame(
            pycolmap.Image(name=name, keypoints=uv[k - 1][idx], camera_id=1, image_id=k), pycolmap.Rigid3d(T[:3, :])
        )
    for j, pid in enumerate(idx):
        track = pycolmap.Track()
        for k in (1, 2, 3) if j < n_points else (1, 2):
            track.add_element(k, j)
        rec.add_point3D(X[pid], track)
    out.mkdir(parents=True, exist_ok=True)
    rec.write(str(out))
    return out


@pytest.fixture(scope="module")
def prepared(set_folder, tmp_path_factory):
    out = tmp_path_factory.mktemp("prep") / "door3-sift-2000.hdf5"
    assert cli_main(["prepare", "--from", "pairs", str(set_folder), "--out", str(out), "--no-progress"]) == 0
    return out


def _reference_labels(x, R, t, thr=3e-3):
    """SPEC labels with OpenCV's optimal correction and numpy depths (no nacnet code)."""
    E = essential_np(R, t / np.linalg.norm(t))
    c0, c1 = cv2.correctMatches(E, x[None, :, :2].astype(np.float64), x[None, :, 2:].astype(np.float64))
    c0, c1 = c0[0], c1[0]
    disp = 0.5 * (np.linalg.norm(c0 - x[:, :2], axis=1) + np.linalg.norm(c1 - x[:, 2:], axis=1))
    h0 = np.column_stack([c0, np.ones(len(x))]) @ R.T
    h1 = np.column_stack([c1, np.ones(len(x))])
    tu = t / np.linalg.norm(t)
    # z0 (R h0) - z1 h1 = -t, least squares per match (2x2 normal equations)
    a, b, c = (h0 * h0).sum(1), -(h0 * h1).sum(1), (h1 * h1).sum(1)
    r0, r1 = -(h0 @ tu), (h1 @ tu)
    det = a * c - b * b
    z0, z1 = (c * r0 - b * r1) / det, (a * r1 - b * r0) / det
    return (disp <= thr) & (z0 > 0) & (z1 > 0)


def test_prepare_pairs_layout_and_content(prepared, set_folder, capsys):
    pairs = read_pairs_file(set_folder / "pairs.txt")
    with h5py.File(prepared, "r") as f:
        assert set(OANET_KEYS) <= set(f.keys())
        assert f.attrs["nacnet_format"] == "oanet-v1" and f.attrs["num_pairs"] == 3
        names = [n.decode() if isinstance(n, bytes) else n for n in f["pair_names"][()]]
        assert names == [f"images/{p.path0.name} images/{p.path1.name}" for p in pairs]
        for k in OANET_KEYS:
            assert isinstance(f[k], h5py.Group) and sorted(f[k].keys()) == ["0", "1", "2"]
        for i, p in enumerate(pairs):
            g = {k: f[k][str(i)][()] for k in OANET_KEYS}
            n = g["xs"].shape[1]
            assert g["xs"].shape == (1, n, 4) and 1000 < n <= 2000
            expected = {
                "ys": (n, 1),
                "Rs": (3, 3),
                "ts": (3, 1),
                "ratios": (n,),
                "mutuals": (n,),
                "cx1s": (1,),
                "cy1s": (1,),
                "cx2s": (1,),
                "cy2s": (1,),
                "f1s": (2,),
                "f2s": (2,),
            }
            for k, shape in expected.items():
                assert g[k].shape == shape and g[k].dtype == np.float32, k
            # independent: normalization with numpy, GT from pairs.txt, epipolar distance in numpy
            m = match_images(p.path0, p.path1, 2000)
            kh0 = np.column_stack([m["kpts0"], np.ones(n)]) @ np.linalg.inv(p.K0).T
            kh1 = np.column_stack([m["kpts1"], np.ones(n)]) @ np.linalg.inv(p.K1).T
            x_ref = np.column_stack([kh0[:, :2], kh1[:, :2]])
            np.testing.assert_allclose(g["xs"][0], x_ref, atol=1e-6)
            np.testing.assert_allclose(g["Rs"], p.R, atol=1e-6)
            np.testing.assert_allclose(g["ts"][:, 0], p.t / np.linalg.norm(p.t), atol=1e-6)
            E = essential_np(p.R, p.t / np.linalg.norm(p.t))
            xx = g["xs"][0].astype(np.float64)
            h0 = np.column_stack([xx[:, :2], np.ones(n)])
            h1 = np.column_stack([xx[:, 2:], np.ones(n)])
            Ex0, Etx1 = h0 @ E.T, h1 @ E
            r = (h1 * Ex0).sum(1)
            ys = r**2 * (1 / (Ex0[:, :2] ** 2).sum(1) + 1 / (Etx1[:, :2] ** 2).sum(1))
            np.testing.assert_allclose(g["ys"][:, 0], ys, rtol=1e-3, atol=1e-9)
            np.testing.assert_allclose(g["ratios"], m["ratios"])
            np.testing.assert_array_equal(g["mutuals"], m["mutual"].astype(np.float32))
            np.testing.assert_allclose(
                [g["cx1s"][0], g["cy1s"][0], *g["f1s"]], [p.K0[0, 2], p.K0[1, 2], p.K0[0, 0], p.K0[1, 1]], rtol=1e-6
            )
            np.testing.assert_allclose(
                [g["cx2s"][0], g["cy2s"][0], *g["f2s"]], [p.K1[0, 2], p.K1[1, 2], p.K1[0, 0], p.K1[1, 1]], rtol=1e-6
            )


def test_prepared_file_reads_back_with_the_dataset(prepared):
    ds = OANetHDF5Dataset(prepared)
    assert len(ds) == 3
    for i in range(3):
        s = ds[i]
        ref = _reference_labels(s["x"].double().numpy(), s["R"].numpy(), s["t"].numpy())
        assert (s["labels"].numpy() == ref).mean() >= 0.999
        ratio_ok = s["ratios"].numpy() < 0.8
        share_filtered = s["labels"].numpy()[ratio_ok].mean()
        assert share_filtered > 0.9  # lund_door: ~93% of ratio-test matches within 1 px of the GT lines
        assert s["labels"].numpy().mean() < share_filtered
        f = OANetHDF5Dataset(prepared, ratio_threshold=0.8)[i]
        assert len(f["x"]) == ratio_ok.sum() and f["labels"].float().mean() > 0.9


def test_prepare_colmap_matches_the_pairs_route(prepared, set_folder, tmp_path, capsys):
    model = build_model(set_folder, tmp_path / "sparse" / "0", extra_12=30)
    out = tmp_path / "colmap.hdf5"
    rc = cli_main(
        [
            "prepare",
            "--from",
            "colmap",
            str(model),
            "--images",
            str(set_folder / "images"),
            "--out",
            str(out),
            "--min-covisibility",
            "100",
            "--no-progress",
        ]
    )
    assert rc == 0
    assert "wrote 3 pairs" in capsys.readouterr().out
    with h5py.File(prepared) as a, h5py.File(out) as b:
        # co-visibility order: 1-2 (150 shared points) first, then 1-3 and 2-3 (120 each)
        names = [n.decode() if isinstance(n, bytes) else n for n in b["pair_names"][()]]
        assert names == ["DSC_0001.jpg DSC_0002.jpg", "DSC_0001.jpg DSC_0003.jpg", "DSC_0002.jpg DSC_0003.jpg"]
        for i in range(3):
            np.testing.assert_allclose(b["xs"][str(i)][()], a["xs"][str(i)][()], atol=1e-6)
            for k in ("Rs", "ts", "cx1s", "cy1s", "f1s", "cx2s", "cy2s", "f2s", "ratios", "mutuals"):
                np.testing.assert_allclose(b[k][str(i)][()], a[k][str(i)][()], atol=1e-5, err_msg=k)
    assert len(OANetHDF5Dataset(out, cache=False)) == 3
    # per-image limit: each image in at most one pair -> only the most co-visible pair 1-2
    out1 = tmp_path / "one.hdf5"
    assert (
        cli_main(
            [
                "prepare",
                "--from",
                "colmap",
                str(model),
                "--images",
                str(set_folder / "images"),
                "--out",
                str(out1),
                "--min-covisibility",
                "100",
                "--max-pairs-per-image",
                "1",
                "--no-progress",
            ]
        )
        == 0
    )
    with h5py.File(out1) as f:
        assert len(f["xs"]) == 1 and f["pair_names"][0] in (b"DSC_0001.jpg DSC_0002.jpg", "DSC_0001.jpg DSC_0002.jpg")


def test_colmap_helpers_against_formulas():
    from nacnet.data.colmap import covisibility, normalize_keypoints, pinhole_K, select_pairs

    cam = pycolmap.Camera.create_from_model_name(1, "SIMPLE_RADIAL", 500.0, 640, 480)
    cam.params = [500.0, 320.5, 240.5, -0.08]  # f, cx, cy, k (COLMAP pixel convention)
    rng = np.random.default_rng(1)
    xn = rng.uniform(-0.5, 0.5, (50, 2))
    r2 = (xn**2).sum(1, keepdims=True)
    u_colmap = 500.0 * xn * (1 + -0.08 * r2) + np.array([320.5, 240.5])
    u_opencv = u_colmap - 0.5
    np.testing.assert_allclose(normalize_keypoints(cam, u_opencv), xn, atol=1e-9)
    np.testing.assert_allclose(pinhole_K(cam), [[500.0, 0, 320.0], [0, 500.0, 240.0], [0, 0, 1]])
    assert normalize_keypoints(cam, np.zeros((0, 2))).shape == (0, 2)
    # co-visibility from tracks, greedy selection
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(cam)
    for k in range(1, 5):
        rec.add_image_with_trivial_frame(
            pycolmap.Image(name=f"{k}.jpg", keypoints=np.zeros((20, 2)), camera_id=1, image_id=k), pycolmap.Rigid3d()
        )
    tracks = [(1, 2, 3)] * 5 + [(1, 2)] * 4 + [(3, 4)] * 7 + [(2, 4)] * 2
    used: Counter = Counter()
    for tr in tracks:
        t = pycolmap.Track()
        for im in tr:
            t.add_element(im, used[im])
            used[im] += 1
        rec.add_point3D(np.array([0.0, 0.0, 1.0]), t)
    cov = covisibility(rec)
    assert cov == Counter({(1, 2): 9, (1, 3): 5, (2, 3): 5, (3, 4): 7, (2, 4): 2})
    assert select_pairs(cov, 3, None) == [(1, 2, 9), (3, 4, 7), (1, 3, 5), (2, 3, 5)]
    assert select_pairs(cov, 3, 1) == [(1, 2, 9), (3, 4, 7)]
    assert select_pairs(cov, 6, 5) == [(1, 2, 9), (3, 4, 7)]
    with pytest.raises(ValueError, match="min_covisibility"):
        select_pairs(cov, 0, None)


def test_prepare_errors(prepared, set_folder, tmp_path, capsys):
    def run(*args):
        rc = cli_main(["prepare", *args, "--no-progress"])
        return rc, capsys.readouterr().err

    rc, err = run("--from", "pairs", str(set_folder), "--out", str(prepared))
    assert rc == 2 and "output exists" in err and "--overwrite" in err
    rc, err = run("--from", "colmap", str(set_folder), "--out", str(tmp_path / "a.hdf5"))
    assert rc == 2 and "--images" in err
    rc, err = run(
        "--from",
        "colmap",
        str(tmp_path / "nope"),
        "--images",
        str(set_folder / "images"),
        "--out",
        str(tmp_path / "a.hdf5"),
    )
    assert rc == 2 and "model folder not found" in err
    rc, err = run(
        "--from", "colmap", str(set_folder), "--images", str(set_folder / "images"), "--out", str(tmp_path / "a.hdf5")
    )
    assert rc == 2 and "not a COLMAP model folder" in err
    rc, err = run("--from", "pairs", str(tmp_path / "nope"), "--out", str(tmp_path / "a.hdf5"))
    assert rc == 2 and "not found" in err
    rc, err = run("--from", "pairs", str(set_folder), "--out", str(tmp_path / "no" / "dir" / "a.hdf5"))
    assert rc == 2 and "output folder does not exist" in err
    model = build_model(set_folder, tmp_path / "m684", width=684)
    rc, err = run(
        "--from",
        "colmap",
        str(model),
        "--images",
        str(set_folder / "images"),
        "--out",
        str(tmp_path / "b.hdf5"),
        "--min-covisibility",
        "10",
    )
    assert rc == 2 and "685x1024 px but its COLMAP camera is 684x1024" in err
    model = build_model(set_folder, tmp_path / "m", n_points=20)
    rc, err = run(
        "--from", "colmap", str(model), "--images", str(set_folder / "images"), "--out", str(tmp_path / "c.hdf5")
    )
    assert rc == 2 and "no image pair shares at least 50 3D points" in err
    rc, err = run(
        "--from",
        "colmap",
        str(model),
        "--images",
        str(tmp_path),
        "--out",
        str(tmp_path / "c.hdf5"),
        "--min-covisibility",
        "10",
    )
    assert rc == 2 and "not found under" in err
    assert not any(p.name.endswith(".tmp") for p in tmp_path.iterdir())


def test_blank_images_are_skipped_then_nothing_written(tmp_path):
    root = tmp_path / "blank"
    (root / "images").mkdir(parents=True)
    for name in ("a.png", "b.png"):
        cv2.imwrite(str(root / "images" / name), np.full((64, 80), 128, np.uint8))
    K = "100 0 40 0 100 32 0 0 1"
    T = "1 0 0 1 0 1 0 0 0 0 1 0 0 0 0 1"
    (root / "pairs.txt").write_text(f"images/a.png images/b.png 0 0 {K} {K} {T}\n")
    out = tmp_path / "blank.hdf5"
    with pytest.raises(NoPairsError, match="no matches"):
        from nacnet.data.prepare import prepare_from_pairs

        prepare_from_pairs(root, out, progress=False)
    assert not out.exists() and not any(p.suffix == ".tmp" for p in tmp_path.iterdir())


def test_writer_is_atomic(tmp_path):
    rng = np.random.default_rng(0)

    def record(i):
        return PairRecord(
            x=rng.uniform(-1, 1, (10, 4)),
            R=np.eye(3),
            t=np.array([1.0, 0, 0]),
            ratios=np.ones(10),
            mutual=np.zeros(10, bool),
            K0=np.eye(3),
            K1=np.eye(3),
            name=f"p{i}",
        )

    def failing():
        yield record(0)
        raise RuntimeError("disk full")

    out = tmp_path / "w.hdf5"
    with pytest.raises(RuntimeError, match="disk full"):
        write_oanet_hdf5(out, failing(), progress=False)
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(NoPairsError):
        write_oanet_hdf5(out, iter(()), progress=False)
    assert list(tmp_path.iterdir()) == []
    assert write_oanet_hdf5(out, (record(i) for i in range(2)), progress=False) == 2
    os.chmod(out, 0o644)
    ds = OANetHDF5Dataset(out, cache=False)
    assert len(ds) == 2 and ds[1]["x"].shape == (10, 4)
