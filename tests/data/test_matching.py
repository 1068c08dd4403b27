"""Tests of nacnet.data.matching: image loading, SIFT, nearest-neighbour matching, disk cache.

References are independent of the code under test: OpenCV's own imread/cvtColor/SIFT/BFMatcher,
brute-force numpy distances, and the ground-truth epipolar geometry of a real pair in numpy.
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import require_shared

from nacnet.data import matching as M

DATA_ROOT = Path(
    os.environ.get("NACNET_SHARED_DATA", Path(__file__).resolve().parents[3] / "shared" / "data")
)  # as tests/conftest.py
LUND = DATA_ROOT / "lund_door"
needs_data = pytest.mark.usefixtures("needs_lund_door")  # skips, or fails under NACNET_REQUIRE_SHARED=1


def _first_pair() -> tuple[Path, Path, np.ndarray, np.ndarray, np.ndarray]:
    v = (LUND / "pairs.txt").read_text().splitlines()[0].split()
    K0 = np.array(v[4:13], float).reshape(3, 3)
    K1 = np.array(v[13:22], float).reshape(3, 3)
    T = np.array(v[22:38], float).reshape(4, 4)
    return LUND / v[0], LUND / v[1], K0, K1, T


@pytest.fixture(scope="module")
def real_pair():
    """Grayscale images, SIFT features and matches of lund_door's first pair (computed once)."""
    p0, p1, K0, K1, T = _first_pair()
    g0 = cv2.cvtColor(cv2.imread(str(p0)), cv2.COLOR_BGR2GRAY)
    g1 = cv2.cvtColor(cv2.imread(str(p1)), cv2.COLOR_BGR2GRAY)
    k0, d0 = M.detect_sift(g0)
    k1, d1 = M.detect_sift(g1)
    m = M.match_images(p0, p1, cache=False)
    return dict(p0=p0, p1=p1, K0=K0, K1=K1, T=T, g0=g0, g1=g1, k0=k0, d0=d0, k1=k1, d1=d1, m=m)


@pytest.fixture(scope="module")
def small_images(tmp_path_factory):
    """Two 320-px crops of a real pair saved as PNG (fast SIFT for cache tests)."""
    require_shared(LUND / "pairs.txt", "the lund_door development set")
    p0, p1, *_ = _first_pair()
    d = tmp_path_factory.mktemp("small")
    out = []
    for i, p in enumerate((p0, p1)):
        img = cv2.imread(str(p))[300:620, 100:420]
        f = d / f"img{i}.png"
        cv2.imwrite(str(f), img)
        out.append(f)
    return out


# ------------------------------------------------------------------------------- load_image


@needs_data
def test_load_image_matches_opencv_reading(real_pair):
    gray, scale = M.load_image(real_pair["p0"])
    assert gray.dtype == np.uint8 and gray.shape == (1024, 685)
    np.testing.assert_array_equal(scale, [1.0, 1.0])
    # the lineage's reading: cv2.imread (BGR) then BGR2GRAY
    np.testing.assert_array_equal(gray, real_pair["g0"])


def test_load_image_16bit_png(tmp_path):
    rng = np.random.default_rng(0)
    img16 = rng.integers(0, 65536, size=(40, 30), dtype=np.uint16)
    f = tmp_path / "g16.png"
    cv2.imwrite(str(f), img16)
    gray, _ = M.load_image(f)
    assert gray.dtype == np.uint8 and gray.shape == (40, 30)
    np.testing.assert_array_equal(gray, np.round(img16 / 257.0).astype(np.uint8))


def test_load_image_16bit_color_png(tmp_path):
    rng = np.random.default_rng(1)
    bgr16 = rng.integers(0, 65536, size=(20, 24, 3), dtype=np.uint16)
    f = tmp_path / "c16.png"
    cv2.imwrite(str(f), bgr16)
    gray, _ = M.load_image(f)
    ref = bgr16.astype(np.float64) @ np.array([0.114, 0.587, 0.299]) / 257.0
    assert np.abs(gray.astype(np.float64) - ref).max() <= 1.0


def test_load_image_rgba_png_drops_alpha(tmp_path):
    rng = np.random.default_rng(2)
    bgra = rng.integers(0, 256, size=(30, 40, 4), dtype=np.uint8)
    f = tmp_path / "rgba.png"
    cv2.imwrite(str(f), bgra)
    gray, _ = M.load_image(f)
    np.testing.assert_array_equal(gray, cv2.cvtColor(np.ascontiguousarray(bgra[:, :, :3]), cv2.COLOR_BGR2GRAY))


def test_load_image_arrays():
    rng = np.random.default_rng(3)
    rgb = rng.integers(0, 256, size=(12, 17, 3), dtype=np.uint8)
    ref = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    np.testing.assert_array_equal(M.load_image(rgb, color_order="rgb")[0], ref)
    np.testing.assert_array_equal(M.load_image(rgb[:, :, ::-1].copy())[0], ref)  # BGR default
    rgba = np.concatenate([rgb, np.zeros((12, 17, 1), np.uint8)], axis=2)
    np.testing.assert_array_equal(M.load_image(rgba, color_order="rgb")[0], ref)
    g = rgb[:, :, 0]
    np.testing.assert_array_equal(M.load_image(g[:, :, None])[0], g)
    np.testing.assert_array_equal(M.load_image(g / 255.0)[0], g)


@pytest.mark.parametrize(
    "arr, msg",
    [
        (np.zeros((0, 5), np.uint8), "zero size"),
        (np.zeros((5, 0, 3), np.uint8), "zero size"),
        (np.zeros((4, 4), np.int32), "dtype"),
        (np.full((4, 4), 2.0), r"\[0, 1\]"),
        (np.full((4, 4), np.nan), "finite"),
        (np.zeros((4, 4, 2), np.uint8), "shape"),
        (np.zeros((2, 4, 4, 3), np.uint8), "shape"),
    ],
)
def test_load_image_bad_arrays(arr, msg):
    with pytest.raises(ValueError, match=msg):
        M.load_image(arr)


def test_load_image_bad_arguments():
    with pytest.raises(ValueError, match="color_order"):
        M.load_image(np.zeros((4, 4, 3), np.uint8), color_order="xyz")
    with pytest.raises(ValueError, match="max_size"):
        M.load_image(np.zeros((4, 4), np.uint8), max_size=0)
    with pytest.raises(ValueError, match="file path or a numpy array"):
        M.load_image(123)


def test_load_image_bad_files(tmp_path):
    with pytest.raises(FileNotFoundError, match="not found"):
        M.load_image(tmp_path / "missing.jpg")
    with pytest.raises(ValueError, match="not a file"):
        M.load_image(tmp_path)
    empty = tmp_path / "empty.jpg"
    empty.write_bytes(b"")
    with pytest.raises(ValueError, match="empty"):
        M.load_image(empty)
    text = tmp_path / "text.jpg"
    text.write_text("this is not an image\n" * 20)
    with pytest.raises(ValueError, match="could not decode"):
        M.load_image(text)


@needs_data
def test_load_image_truncated_files(tmp_path, real_pair):
    data = real_pair["p0"].read_bytes()
    jpg = tmp_path / "trunc.jpg"
    jpg.write_bytes(data[: len(data) // 2])  # OpenCV alone would decode this with a grey half
    with pytest.raises(ValueError, match="truncated"):
        M.load_image(jpg)
    png_full = tmp_path / "full.png"
    cv2.imwrite(str(png_full), real_pair["g0"][:200, :200])
    png = tmp_path / "trunc.png"
    png.write_bytes(png_full.read_bytes()[:-300])
    with pytest.raises(ValueError):
        M.load_image(png)


@needs_data
def test_load_image_downscales_and_keypoints_map_back(real_pair):
    """An image upsampled 2x, downscaled for SIFT, must give keypoints in its own (2x) pixels."""
    g0 = real_pair["g0"]
    big = cv2.resize(g0, (g0.shape[1] * 2, g0.shape[0] * 2), interpolation=cv2.INTER_LINEAR)
    gray, scale = M.load_image(big, max_size=1024)
    assert gray.shape == (1024, 685)
    np.testing.assert_allclose(scale, [2.0, 2.0])
    m = M.match_images(g0, big, max_size=1024, cache=False)
    np.testing.assert_array_equal(m["image_size1"], [1370, 2048])
    good = m["ratios"] < 0.8
    assert good.sum() > 500
    # OpenCV pixel-centre convention: u_big = 2 (u + 0.5) - 0.5
    err = np.linalg.norm(m["kpts1"][good] - (2.0 * (m["kpts0"][good] + 0.5) - 0.5), axis=1)
    assert np.median(err) < 0.3, np.median(err)


# ------------------------------------------------------------------------------- detect_sift


@needs_data
def test_detect_sift_shapes_strongest_and_deterministic(real_pair):
    k0, d0 = real_pair["k0"], real_pair["d0"]
    assert k0.shape == (2000, 2) and k0.dtype == np.float32
    assert d0.shape == (2000, 128) and d0.dtype == np.float32
    k, d = M.detect_sift(real_pair["g0"], max_keypoints=100)
    assert k.shape == (100, 2) and d.shape == (100, 128)
    k2, d2 = M.detect_sift(real_pair["g0"], max_keypoints=100)
    np.testing.assert_array_equal(k, k2)
    np.testing.assert_array_equal(d, d2)
    # reference: OpenCV directly, all keypoints, the 100 largest responses
    ref = cv2.SIFT_create(nfeatures=0, contrastThreshold=1e-5).detect(real_pair["g0"], None)
    resp = np.sort([r.response for r in ref])[::-1]
    ours = {(round(x, 3), round(y, 3)) for x, y in k.tolist()}
    strongest = {(round(r.pt[0], 3), round(r.pt[1], 3)) for r in ref if r.response >= resp[99]}
    assert ours <= strongest  # (several orientations may share one position)
    assert len(ours) >= 50
    assert np.all(k[:, 0] >= -0.5) and np.all(k[:, 0] <= 684.5) and np.all(k[:, 1] <= 1023.5)


def test_detect_sift_no_keypoints_and_bad_input():
    k, d = M.detect_sift(np.full((16, 16), 128, np.uint8))
    assert k.shape == (0, 2) and d.shape == (0, 128)
    assert k.dtype == np.float32 and d.dtype == np.float32
    with pytest.raises(ValueError, match="uint8"):
        M.detect_sift(np.zeros((16, 16), np.float32))
    with pytest.raises(ValueError, match="uint8"):
        M.detect_sift(np.zeros((16, 16, 3), np.uint8))
    with pytest.raises(ValueError, match="zero size"):
        M.detect_sift(np.zeros((0, 16), np.uint8))
    with pytest.raises(ValueError, match="max_keypoints"):
        M.detect_sift(np.zeros((16, 16), np.uint8), max_keypoints=0)


# ------------------------------------------------------------------------- match_descriptors


def _brute_force(d0: np.ndarray, d1: np.ndarray):
    d0, d1 = d0.astype(np.float64), d1.astype(np.float64)
    D = (
        np.concatenate(
            [np.sqrt(((d0[i : i + 16, None, :] - d1[None, :, :]) ** 2).sum(-1)) for i in range(0, len(d0), 16)]
        )
        if len(d0)
        else np.zeros((0, len(d1)))
    )
    idx = D.argmin(1)
    s = np.sort(D, axis=1)
    ratio = s[:, 0] / s[:, 1] if d1.shape[0] > 1 else np.ones(d0.shape[0])
    mutual = D.argmin(0)[idx] == np.arange(d0.shape[0])
    return idx, ratio, mutual


@needs_data
def test_match_descriptors_equals_brute_force_on_sift(real_pair):
    d0, d1 = real_pair["d0"][::7], real_pair["d1"][::3]  # subsets keep the reference cheap
    idx, ratio, mutual = M.match_descriptors(d0, d1)
    ridx, rratio, rmutual = _brute_force(d0, d1)
    np.testing.assert_array_equal(idx, ridx)
    np.testing.assert_allclose(ratio, rratio, rtol=1e-6)
    np.testing.assert_array_equal(mutual, rmutual)
    assert idx.dtype == np.int64 and ratio.dtype == np.float32 and mutual.dtype == bool
    # OpenCV's brute-force matcher agrees on the nearest neighbour
    knn = cv2.BFMatcher(cv2.NORM_L2).knnMatch(d0, d1, k=2)
    np.testing.assert_array_equal(idx, [m[0].trainIdx for m in knn])
    # chunking does not change anything
    idx2, ratio2, mutual2 = M.match_descriptors(d0, d1, chunk_size=13)
    np.testing.assert_array_equal(idx2, idx)
    np.testing.assert_array_equal(ratio2, ratio)
    np.testing.assert_array_equal(mutual2, mutual)


def test_match_descriptors_float_descriptors_and_ties():
    rng = np.random.default_rng(4)
    d0 = rng.normal(size=(50, 8))
    d1 = rng.normal(size=(70, 8))
    idx, ratio, mutual = M.match_descriptors(d0, d1, chunk_size=16)
    ridx, rratio, rmutual = _brute_force(d0, d1)
    np.testing.assert_array_equal(idx, ridx)
    np.testing.assert_allclose(ratio, rratio, rtol=1e-5)
    np.testing.assert_array_equal(mutual, rmutual)
    # exact duplicates: lowest index wins, ratio 1 (ambiguous)
    v, w = np.ones(4), np.zeros(4)
    idx, ratio, mutual = M.match_descriptors(v[None], np.stack([w, v, v]))
    assert idx.tolist() == [1] and ratio.tolist() == [1.0] and mutual.tolist() == [True]


def test_match_descriptors_few_candidates():
    d0 = np.array([[0.0, 0.0], [3.0, 4.0]])
    idx, ratio, mutual = M.match_descriptors(d0, np.array([[0.0, 1.0]]))
    assert idx.tolist() == [0, 0]
    assert ratio.tolist() == [1.0, 1.0]  # one candidate: no second neighbour
    assert mutual.tolist() == [True, False]
    for a, b in ((np.zeros((0, 2)), d0), (d0, np.zeros((0, 2)))):
        idx, ratio, mutual = M.match_descriptors(a, b)
        assert idx.shape == ratio.shape == mutual.shape == (0,)


def test_match_descriptors_bad_input():
    with pytest.raises(ValueError, match="same dimension"):
        M.match_descriptors(np.zeros((3, 4)), np.zeros((3, 5)))
    with pytest.raises(ValueError, match=r"\(N, D\)"):
        M.match_descriptors(np.zeros(3), np.zeros((3, 3)))
    with pytest.raises(ValueError, match="finite"):
        M.match_descriptors(np.full((2, 2), np.nan), np.zeros((3, 2)))
    with pytest.raises(ValueError, match="chunk_size"):
        M.match_descriptors(np.zeros((2, 2)), np.zeros((3, 2)), chunk_size=0)


# ------------------------------------------------------------------------------ match_images


@needs_data
def test_match_images_output_contract(real_pair):
    m = real_pair["m"]
    assert set(m) == {"kpts0", "kpts1", "ratios", "mutual", "image_size0", "image_size1"}
    assert m["kpts0"].shape == m["kpts1"].shape == (2000, 2)
    assert m["kpts0"].dtype == m["kpts1"].dtype == np.float32
    assert m["ratios"].shape == m["mutual"].shape == (2000,)
    assert m["ratios"].dtype == np.float32 and m["mutual"].dtype == bool
    assert np.all((m["ratios"] > 0) & (m["ratios"] <= 1))
    np.testing.assert_array_equal(m["image_size0"], [685, 1024])
    np.testing.assert_array_equal(m["image_size1"], [685, 1024])
    # every image-0 keypoint once; image-1 side = its nearest neighbour's keypoint
    np.testing.assert_array_equal(m["kpts0"], real_pair["k0"])
    idx, _, _ = _brute_force(real_pair["d0"][:200], real_pair["d1"])
    np.testing.assert_array_equal(m["kpts1"][:200], real_pair["k1"][idx])
    # arrays (BGR or gray) give the same result as paths
    m2 = M.match_images(cv2.imread(str(real_pair["p0"])), real_pair["g1"], cache=False)
    for k in m:
        np.testing.assert_array_equal(m2[k], m[k])


@needs_data
def test_match_images_against_ground_truth_epipolar_geometry(real_pair):
    """Ratio-test matches lie on the GT epipolar lines; under a wrong pose they do not."""
    m, K0, K1, T = real_pair["m"], real_pair["K0"], real_pair["K1"], real_pair["T"]

    def line_distance(R, t):
        tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
        F = np.linalg.inv(K1).T @ tx @ R @ np.linalg.inv(K0)
        h0 = np.c_[m["kpts0"], np.ones(len(m["kpts0"]))]
        h1 = np.c_[m["kpts1"], np.ones(len(m["kpts1"]))]
        lines1 = h0 @ F.T  # epipolar lines in image 1
        lines0 = h1 @ F
        r = np.abs(np.sum(h1 * lines1, axis=1))
        return np.maximum(r / np.linalg.norm(lines1[:, :2], axis=1), r / np.linalg.norm(lines0[:, :2], axis=1))

    good = m["ratios"] < 0.8
    assert good.sum() > 500
    dist = line_distance(T[:3, :3], T[:3, 3])
    assert np.mean(dist[good] < 2.0) > 0.9
    assert np.mean(dist < 2.0) > 0.4  # unfiltered: many outliers, but most good ones kept
    assert np.mean(dist[good] < 2.0) > np.mean(dist < 2.0) + 0.1
    # null test: translation direction rotated by 30 degrees about the y axis
    c, s = np.cos(np.radians(30)), np.sin(np.radians(30))
    Ry = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    wrong = line_distance(T[:3, :3], Ry @ T[:3, 3])
    assert np.mean(wrong[good] < 2.0) < 0.3


def test_match_images_without_keypoints():
    flat = np.full((16, 16), 100, np.uint8)
    rng = np.random.default_rng(5)
    textured = cv2.GaussianBlur(rng.integers(0, 256, (64, 64), dtype=np.uint8), (3, 3), 0)
    assert M.detect_sift(textured)[0].shape[0] >= 2
    for a, b in ((flat, textured), (textured, flat), (flat, flat)):
        m = M.match_images(a, b, cache=False)
        assert m["kpts0"].shape == m["kpts1"].shape == (0, 2)
        assert m["ratios"].shape == m["mutual"].shape == (0,)
    m = M.match_images(flat, textured, cache=False)
    np.testing.assert_array_equal(m["image_size0"], [16, 16])
    np.testing.assert_array_equal(m["image_size1"], [64, 64])


def test_match_images_bad_arguments(tmp_path):
    with pytest.raises(FileNotFoundError):
        M.match_images(tmp_path / "nope.png", tmp_path / "nope2.png", cache_dir=tmp_path)
    with pytest.raises(ValueError, match="max_keypoints"):
        M.match_images(np.zeros((8, 8), np.uint8), np.zeros((8, 8), np.uint8), max_keypoints=-1)


# ------------------------------------------------------------------------------------ cache


class _Counter:
    def __init__(self, fn):
        self.fn, self.calls = fn, 0

    def __call__(self, *a, **k):
        self.calls += 1
        return self.fn(*a, **k)


@pytest.fixture
def counters(monkeypatch):
    sift = _Counter(M.detect_sift)
    nn = _Counter(M.match_descriptors)
    monkeypatch.setattr(M, "detect_sift", sift)
    monkeypatch.setattr(M, "match_descriptors", nn)
    return sift, nn


def test_cache_hits_do_not_recompute(tmp_path, small_images, counters):
    sift, nn = counters
    a, b = small_images
    first = M.match_images(a, b, cache_dir=tmp_path)
    assert (sift.calls, nn.calls) == (2, 1)
    second = M.match_images(a, b, cache_dir=tmp_path)
    assert (sift.calls, nn.calls) == (2, 1)
    for k in first:
        np.testing.assert_array_equal(second[k], first[k])
        assert second[k].dtype == first[k].dtype
    # reversed pair: features from the cache, matching recomputed
    rev = M.match_images(b, a, cache_dir=tmp_path)
    assert (sift.calls, nn.calls) == (2, 2)
    # the cached result equals a fresh computation (uint8 descriptor storage is lossless)
    fresh = M.match_images(b, a, cache=False)
    for k in rev:
        np.testing.assert_array_equal(rev[k], fresh[k])
    # another setting is another entry
    M.match_images(a, b, 500, cache_dir=tmp_path)
    assert sift.calls == 6
    files = list(tmp_path.rglob("*"))
    assert not [f for f in files if f.name.endswith(".tmp")]
    assert len([f for f in files if f.suffix == ".npz"]) == 4 + 3  # features 2x2, matches 3


def test_cache_env_var_changed_file_and_corrupt_entry(tmp_path, small_images, counters, monkeypatch):
    sift, nn = counters
    root = tmp_path / "envcache"
    monkeypatch.setenv("NACNET_CACHE", str(root))
    work = tmp_path / "work"
    work.mkdir()
    a = work / "a.png"
    a.write_bytes(small_images[0].read_bytes())
    b = small_images[1]
    M.match_images(a, b)
    assert (sift.calls, nn.calls) == (2, 1)
    assert len(list(root.rglob("*.npz"))) == 3
    # new content at the same path: recomputed for that image only
    cv2.imwrite(str(a), cv2.imread(str(small_images[0]))[:, ::-1])
    M.match_images(a, b)
    assert (sift.calls, nn.calls) == (3, 2)
    # identical images: features from the cache, every keypoint matches itself
    m = M.match_images(b, b)
    assert (sift.calls, nn.calls) == (3, 3)
    assert np.mean(m["mutual"]) > 0.99
    assert np.mean(np.all(m["kpts0"] == m["kpts1"], axis=1)) > 0.99
    assert len(list(root.rglob("*.npz"))) == 6
    # a corrupt entry is a miss, not a crash
    for f in root.rglob("*.npz"):
        f.write_bytes(b"garbage")
    M.match_images(a, b)
    assert (sift.calls, nn.calls) == (5, 4)
    M.match_images(a, b)
    assert (sift.calls, nn.calls) == (5, 4)


def test_no_cache_writes_nothing(tmp_path, small_images, counters, monkeypatch):
    sift, _ = counters
    monkeypatch.setenv("NACNET_CACHE", str(tmp_path / "c"))
    M.match_images(*small_images, cache=False)
    M.match_images(*small_images, cache=False)
    assert sift.calls == 4
    assert not (tmp_path / "c").exists()
    # arrays are never cached
    img = cv2.imread(str(small_images[0]))
    M.match_images(img, img)
    assert sift.calls == 6 and not (tmp_path / "c").exists()


def test_extract_features_cached_and_equal_to_detect_sift(tmp_path, small_images, counters):
    sift, _ = counters
    f = M.extract_features(small_images[0], cache_dir=tmp_path)
    assert set(f) == {"kpts", "descriptors", "image_size"}
    assert sift.calls == 1
    k, d = M.detect_sift(cv2.cvtColor(cv2.imread(str(small_images[0])), cv2.COLOR_BGR2GRAY))
    assert sift.calls == 2
    again = M.extract_features(small_images[0], cache_dir=tmp_path)
    assert sift.calls == 2
    for got in (f, again):
        np.testing.assert_array_equal(got["kpts"], k)
        np.testing.assert_array_equal(got["descriptors"], d)
        assert got["descriptors"].dtype == np.float32
        np.testing.assert_array_equal(got["image_size"], [320, 320])
    # match_images reuses these cached features
    M.match_images(small_images[0], small_images[0], cache_dir=tmp_path)
    assert sift.calls == 2
