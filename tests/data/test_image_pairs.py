"""Tests of nacnet.data.image_pairs: the pairs.txt reader, set discovery, ImagePairDataset."""

from __future__ import annotations

import os
import pickle
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import require_shared
from torch.utils.data import DataLoader

from nacnet.data import matching as M
from nacnet.data.image_pairs import ImagePairDataset, PairInfo, list_sets, read_pairs_file
from nacnet.data.sample import collate

DATA_ROOT = Path(
    os.environ.get("NACNET_SHARED_DATA", Path(__file__).resolve().parents[3] / "shared" / "data")
)  # as tests/conftest.py
LUND = DATA_ROOT / "lund_door"
needs_data = pytest.mark.usefixtures("needs_lund_door")  # skips, or fails under NACNET_REQUIRE_SHARED=1

# a valid line: identity-ish K, 10 degrees about y, t along x
_c, _s = np.cos(np.radians(10)), np.sin(np.radians(10))
_R = np.array([[_c, 0, _s], [0, 1, 0], [-_s, 0, _c]])
_K = np.array([[500.0, 0, 319.5], [0, 510.0, 239.5], [0, 0, 1]])


def _line(path0="a.png", path1="b.png", rot=(0, 0), K0=_K, K1=_K, R=_R, t=(1.0, 0.0, 0.0), last=(0, 0, 0, 1)):
    T = np.eye(4)
    T[:3, :3], T[:3, 3], T[3] = R, t, last
    nums = [*rot, *np.ravel(K0), *np.ravel(K1), *T.ravel()]
    return " ".join([path0, path1] + [repr(float(v)) if not isinstance(v, str) else v for v in nums])


# -------------------------------------------------------------------------- read_pairs_file


def test_read_pairs_file_valid_with_comments(tmp_path):
    f = tmp_path / "pairs.txt"
    f.write_text("# header comment\n\n" + _line() + "\n   \n" + _line("x/c.jpg", "/abs/d.jpg") + "\n")
    pairs = read_pairs_file(f)
    assert len(pairs) == 2
    p = pairs[0]
    assert isinstance(p, PairInfo) and p.line == 3 and pairs[1].line == 5
    assert p.path0 == tmp_path / "a.png" and p.path1 == tmp_path / "b.png"
    assert pairs[1].path0 == tmp_path / "x" / "c.jpg" and pairs[1].path1 == Path("/abs/d.jpg")
    np.testing.assert_allclose(p.K0, _K)
    np.testing.assert_allclose(p.R, _R, atol=1e-12)
    np.testing.assert_allclose(p.t, [1.0, 0.0, 0.0])
    other = read_pairs_file(f, image_root=tmp_path / "imgs")
    assert other[0].path0 == tmp_path / "imgs" / "a.png"
    assert pickle.loads(pickle.dumps(p)).path0 == p.path0


def test_read_pairs_file_projects_rotation_onto_so3(tmp_path):
    f = tmp_path / "pairs.txt"
    f.write_text(_line(R=_R + 2e-4) + "\n")
    R = read_pairs_file(f)[0].R
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert abs(np.linalg.det(R) - 1) < 1e-12
    np.testing.assert_allclose(R, _R, atol=1e-3)


def _bad_K_singular():
    K = _K.copy()
    K[0, 0] = 0.0
    return K


def _bad_K_row():
    K = _K.copy()
    K[2, 2] = 2.0
    return K


@pytest.mark.parametrize(
    "line, msg",
    [
        (" ".join(_line().split()[:-1]), "expected 38 columns.*got 37"),
        (_line() + " 7", "got 39"),
        (_line().replace("500.0", "abc", 1), "non-numeric value 'abc'"),
        (_line().replace("500.0", "nan", 1), "non-finite value 'nan' in column 5"),
        (_line().replace("510.0", "inf", 1), "non-finite value 'inf'"),
        (_line(K0=_bad_K_singular()), "K0 is singular"),
        (_line(K1=_bad_K_row()), "K1 must be upper triangular"),
        (_line(R=_R * 1.1), "not a rotation matrix"),
        (_line(R=np.diag([1.0, 1.0, -1.0])), "not a rotation matrix"),
        (_line(t=(0.0, 0.0, 0.0)), "zero translation"),
        (_line(last=(0, 0, 1, 1)), "last row"),
        (_line(rot=(1, 0)), "rotation flags.*not supported"),
        (_line(rot=(0.5, 0)), "must be integers"),
    ],
)
def test_read_pairs_file_malformed_lines(tmp_path, line, msg):
    f = tmp_path / "pairs.txt"
    f.write_text("# comment\n" + _line() + "\n" + line + "\n")
    with pytest.raises(ValueError, match=msg) as info:
        read_pairs_file(f)
    assert str(f) in str(info.value) and "line 3" in str(info.value)


def test_read_pairs_file_missing_and_empty(tmp_path):
    with pytest.raises(FileNotFoundError):
        read_pairs_file(tmp_path / "nope.txt")
    f = tmp_path / "pairs.txt"
    f.write_text("# nothing\n\n")
    assert read_pairs_file(f) == []
    f.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(ValueError, match="UTF-8"):
        read_pairs_file(f)


@needs_data
def test_read_pairs_file_real_set():
    pairs = read_pairs_file(LUND / "pairs.txt")
    assert len(pairs) == 58
    v = (LUND / "pairs.txt").read_text().splitlines()[0].split()  # the README's way of reading
    np.testing.assert_array_equal(pairs[0].K0, np.array(v[4:13], float).reshape(3, 3))
    np.testing.assert_array_equal(pairs[0].K1, np.array(v[13:22], float).reshape(3, 3))
    np.testing.assert_allclose(pairs[0].T_0to1, np.array(v[22:38], float).reshape(4, 4), atol=1e-5)
    assert pairs[0].path0 == LUND / "images" / "DSC_0001.jpg"
    assert all(p.path0.is_file() and p.path1.is_file() for p in pairs)


# -------------------------------------------------------------------------------- list_sets


def test_list_sets(tmp_path):
    for name in ("b_set", "a_set"):
        (tmp_path / name).mkdir()
        (tmp_path / name / "pairs.txt").write_text(_line() + "\n")
    (tmp_path / "not_a_set").mkdir()
    (tmp_path / "file.txt").write_text("x")
    assert list_sets(tmp_path) == [tmp_path / "a_set", tmp_path / "b_set"]
    assert list_sets(tmp_path / "a_set") == [tmp_path / "a_set"]
    assert list_sets(tmp_path / "not_a_set") == []
    with pytest.raises(FileNotFoundError):
        list_sets(tmp_path / "missing")


@needs_data
def test_list_sets_real():
    assert LUND in list_sets(DATA_ROOT)


# --------------------------------------------------------------------------- ImagePairDataset


@pytest.fixture(scope="module")
def lund_ds(tmp_path_factory):
    """The first two lund_door pairs with a per-module cache (SIFT is paid once)."""
    require_shared(LUND / "pairs.txt", "the lund_door development set")
    cache = tmp_path_factory.mktemp("cache")
    pairs = read_pairs_file(LUND / "pairs.txt")[:2]
    ds = ImagePairDataset(LUND, cache_dir=cache, pairs=pairs)
    items = [ds[0], ds[1]]
    return ds, items, cache


_KEYS = {
    "name",
    "x",
    "kpts0",
    "kpts1",
    "K0",
    "K1",
    "R",
    "t",
    "E",
    "labels",
    "x_clean",
    "ratios",
    "mutual",
    "image_size0",
    "image_size1",
}


@needs_data
def test_dataset_item_keys_shapes(lund_ds):
    ds, items, _ = lund_ds
    assert len(ds) == 2
    s = items[0]
    assert _KEYS <= set(s)
    assert s["name"] == "lund_door/DSC_0001-DSC_0002"
    n = s["x"].shape[0]
    assert n == 2000
    assert s["x"].shape == s["x_clean"].shape == (n, 4) and s["x"].dtype == torch.float32
    assert s["kpts0"].shape == s["kpts1"].shape == (n, 2)
    assert s["labels"].shape == s["ratios"].shape == s["mutual"].shape == (n,)
    assert s["labels"].dtype == torch.bool and s["mutual"].dtype == torch.bool
    assert s["K0"].shape == s["R"].shape == s["E"].shape == (3, 3)
    assert s["image_size0"].tolist() == [685.0, 1024.0] == s["image_size1"].tolist()
    p = ds.pairs[0]
    np.testing.assert_allclose(s["R"].numpy(), p.R)
    np.testing.assert_allclose(s["t"].numpy(), p.t / np.linalg.norm(p.t))
    np.testing.assert_allclose(s["K0"].numpy(), p.K0)
    # x is K^-1 [u, v, 1] of the pixel keypoints (checked in numpy)
    h = np.c_[s["kpts0"].numpy().astype(np.float64), np.ones(n)] @ np.linalg.inv(p.K0).T
    np.testing.assert_allclose(s["x"][:, :2].numpy(), h[:, :2], atol=1e-6)
    # the same matches as the matcher called directly
    m = M.match_images(p.path0, p.path1, cache=False)
    np.testing.assert_array_equal(s["kpts1"].numpy(), m["kpts1"])
    np.testing.assert_array_equal(s["ratios"].numpy(), m["ratios"])


@needs_data
def test_dataset_labels_sanity_on_real_pairs(lund_ds):
    """GT-inlier share is high among ratio-test matches, lower over all NN matches, and labelled
    inliers lie on the GT epipolar lines (numpy check)."""
    ds, items, _ = lund_ds
    for s, p in zip(items, ds.pairs):
        lab = s["labels"].numpy()
        good = s["ratios"].numpy() < 0.8
        assert lab[good].mean() > 0.9
        assert 0.3 < lab.mean() < lab[good].mean() - 0.1
        t = p.t / np.linalg.norm(p.t)
        E = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]]) @ p.R  # [t]x R
        x = s["x"].numpy().astype(np.float64)
        h0, h1 = np.c_[x[:, :2], np.ones(len(x))], np.c_[x[:, 2:], np.ones(len(x))]
        l1 = h0 @ E.T
        d1 = np.abs(np.sum(h1 * l1, 1)) / np.linalg.norm(l1[:, :2], axis=1)  # normalized units
        f = p.K1[0, 0]
        assert np.median(d1[lab]) * f < 1.0  # px
        assert np.mean(d1[lab] < 3 * 3e-3) > 0.99


@needs_data
def test_dataset_second_access_uses_cache(lund_ds, monkeypatch):
    ds, items, cache = lund_ds
    calls = []
    real = M.detect_sift
    monkeypatch.setattr(M, "detect_sift", lambda *a, **k: calls.append(1) or real(*a, **k))
    again = ds[0]
    assert calls == []
    for k in ("x", "kpts0", "kpts1", "labels", "ratios", "mutual"):
        assert torch.equal(again[k], items[0][k])
    assert any(cache.rglob("*.npz"))
    # a fresh dataset object on the same cache (a new epoch / process) does not recompute either
    ds2 = ImagePairDataset(LUND, cache_dir=cache, pairs=ds.pairs)
    assert ds2.precompute(progress=False) == 4000
    assert calls == []


@needs_data
def test_dataset_with_dataloader_workers(lund_ds):
    ds, items, _ = lund_ds
    ds2 = pickle.loads(pickle.dumps(ds))
    assert len(ds2) == len(ds)
    loader = DataLoader(ds, batch_size=2, num_workers=2, collate_fn=collate)
    (batch,) = list(loader)
    assert batch["x"].shape == (2, 2000, 4) and batch["mask"].all()
    assert batch["name"] == [items[0]["name"], items[1]["name"]]
    assert torch.equal(batch["labels"][1], items[1]["labels"])


def test_dataset_precompute_and_errors(tmp_path, monkeypatch):
    """A tiny synthetic set folder: precompute fills the cache, then items are cache hits."""
    rng = np.random.default_rng(0)
    import cv2

    (tmp_path / "set" / "images").mkdir(parents=True)
    base = cv2.GaussianBlur(rng.integers(0, 256, (120, 160), dtype=np.uint8), (5, 5), 0)
    cv2.imwrite(str(tmp_path / "set" / "images" / "a.png"), base)
    cv2.imwrite(str(tmp_path / "set" / "images" / "b.png"), np.roll(base, 3, axis=1))
    cv2.imwrite(str(tmp_path / "set" / "images" / "flat.png"), np.full((16, 16), 7, np.uint8))
    lines = [_line("images/a.png", "images/b.png"), _line("images/a.png", "images/flat.png")]
    (tmp_path / "set" / "pairs.txt").write_text("\n".join(lines) + "\n")
    cache = tmp_path / "cache"
    ds = ImagePairDataset(tmp_path / "set", max_keypoints=300, cache_dir=cache)
    assert ds.name == "set" and ds.pair_name(1) == "set/a-flat"
    total = ds.precompute(num_workers=2, progress=False)
    assert total == ds.matches(0)["kpts0"].shape[0] and total > 0  # the flat image has no keypoints
    calls = []
    real = M.detect_sift
    monkeypatch.setattr(M, "detect_sift", lambda *a, **k: calls.append(1) or real(*a, **k))
    s = ds[1]
    assert calls == []
    assert s["x"].shape == (0, 4) and s["labels"].shape == (0,)
    assert s["image_size1"].tolist() == [16.0, 16.0]
    assert ds[-1]["name"] == s["name"]
    with pytest.raises(IndexError):
        ds[2]
    # errors
    with pytest.raises(FileNotFoundError, match="set folder"):
        ImagePairDataset(tmp_path / "missing")
    (tmp_path / "set" / "images" / "b.png").unlink()
    with pytest.raises(FileNotFoundError, match="1 image"):
        ImagePairDataset(tmp_path / "set", cache_dir=cache)
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="pairs file"):
        ImagePairDataset(tmp_path / "empty")
    (tmp_path / "empty" / "pairs.txt").write_text("# no pairs\n")
    with pytest.raises(ValueError, match="no pairs"):
        ImagePairDataset(tmp_path / "empty")
    with pytest.raises(ValueError, match="PairInfo"):
        ImagePairDataset(tmp_path / "empty", pairs=["a b"])
    with pytest.raises(ValueError, match="max_keypoints"):
        ImagePairDataset(tmp_path / "set", max_keypoints=0, check_files=False)
    with pytest.raises(ValueError, match="cache=True"):
        ImagePairDataset(tmp_path / "set", cache=False, check_files=False).precompute()
