"""OANetHDF5Dataset on small files written here in exactly OANet's layout (h5py, float32)."""

from __future__ import annotations

import os
import pickle
import shutil
import sqlite3

import cv2
import h5py
import numpy as np
import pytest
import torch
from helpers import essential_np, scene_np
from torch.utils.data import DataLoader

import nacnet.data.oanet_hdf5 as oh
from nacnet.data.oanet_hdf5 import OANET_KEYS, OANetHDF5Dataset
from nacnet.data.sample import collate, make_sample

N_IN, N_OUT, N_BEHIND = 70, 50, 8


def _pair(rng: np.random.Generator):
    """A pair in normalized coordinates: noisy inliers, uniform outliers, and matches on the
    epipolar geometry but behind camera 0 (outliers by cheirality only)."""
    x, R, t, X0 = scene_np(rng, N_IN + N_BEHIND, noise=0.0)
    x[:N_IN] += 5e-4 * rng.normal(size=(N_IN, 4))
    Xb = -X0[N_IN:]
    Xb1 = Xb @ R.T + t
    behind = np.column_stack([Xb[:, :2] / Xb[:, 2:], Xb1[:, :2] / Xb1[:, 2:]])
    xs = np.concatenate([x[:N_IN], rng.uniform(-0.8, 0.8, (N_OUT, 4)), behind])
    perm = rng.permutation(len(xs))
    n = len(xs)
    return {
        "x": xs[perm],
        "R": R,
        "t": t * rng.uniform(0.5, 3.0),  # t stored unit in OANet; scaled here to test
        "ratios": rng.uniform(0.3, 1.0, n),
        "mutual": rng.random(n) < 0.4,
        "K0": np.array([[800.0, 0.0, 511.5], [0.0, 790.0, 383.5], [0.0, 0.0, 1.0]]),
        "K1": np.array([[700.0, 0.0, 320.0], [0.0, 700.0, 239.5], [0.0, 0.0, 1.0]]),
    }


def _symmetric_epipolar_np(E, x):
    x0 = np.column_stack([x[:, :2], np.ones(len(x))])
    x1 = np.column_stack([x[:, 2:], np.ones(len(x))])
    Ex0 = x0 @ E.T
    Etx1 = x1 @ E
    r = (x1 * Ex0).sum(1)
    return r**2 * (1 / (Ex0[:, :2] ** 2).sum(1) + 1 / (Etx1[:, :2] ** 2).sum(1))


def write_oanet(path, pairs, variant: str = "oanet", drop: tuple[str, ...] = ()):
    """Write ``pairs`` with h5py in OANet's dump layout (``yfcc.py`` + ``datasets.py``):
    float32, xs (1, N, 4), ys (N, 1), Rs (3, 3), ts (3, 1) unit, ratios (N,), mutuals (N,)
    float, cx*/cy* (1,), f* (2,). ``variant="alt"`` uses the other shapes seen in the wild."""
    with h5py.File(path, "w") as f:
        groups = {k: f.create_group(k) for k in OANET_KEYS if k not in drop}
        for i, p in enumerate(pairs):
            x, n = p["x"], len(p["x"])
            t = p["t"] / np.linalg.norm(p["t"])
            E = essential_np(p["R"], t)
            alt = variant == "alt"
            arrays = {
                "xs": x if alt else x.reshape(1, n, 4),
                "ys": _symmetric_epipolar_np(E, x).reshape(n, 1),
                "Rs": p["R"],
                "ts": t.reshape(3) if alt else t.reshape(3, 1),
                "ratios": p["ratios"].reshape(n, 1) if alt else p["ratios"],
                "mutuals": (p["mutual"].astype(np.float64).reshape(1, n) if alt else p["mutual"].astype(np.float64)),
            }
            for v, K in ((1, p["K0"]), (2, p["K1"])):
                arrays[f"cx{v}s"] = np.array([K[0, 2]])
                arrays[f"cy{v}s"] = np.array([K[1, 2]])
                arrays[f"f{v}s"] = np.array([[K[0, 0], K[1, 1]]]) if alt else np.array([K[0, 0], K[1, 1]])
            for k, g in groups.items():
                g.create_dataset(str(i), data=np.asarray(arrays[k], dtype=np.float32))


def reference_labels(x: np.ndarray, R: np.ndarray, t: np.ndarray, thr: float = 3e-3) -> np.ndarray:
    """SPEC labels from OpenCV's optimal correction + numpy midpoint depths (independent of nacnet)."""
    E = essential_np(R, t / np.linalg.norm(t))
    c0, c1 = cv2.correctMatches(E, x[None, :, :2].astype(np.float64), x[None, :, 2:].astype(np.float64))
    c0, c1 = c0[0], c1[0]
    disp = 0.5 * (np.linalg.norm(c0 - x[:, :2], axis=1) + np.linalg.norm(c1 - x[:, 2:], axis=1))
    h0 = np.column_stack([c0, np.ones(len(x))])
    h1 = np.column_stack([c1, np.ones(len(x))])
    tu = t / np.linalg.norm(t)
    A = np.stack([h0 @ R.T, -h1], axis=-1)  # z0 R h0 - z1 h1 = -t
    z = (
        np.linalg.lstsq(A[0], -tu, rcond=None)[0]
        if len(x) == 1
        else np.stack([np.linalg.lstsq(a, -tu, rcond=None)[0] for a in A])
    )
    return (disp <= thr) & (z[:, 0] > 0) & (z[:, 1] > 0)


@pytest.fixture(scope="module")
def pairs():
    rng = np.random.default_rng(42)
    return [_pair(rng) for _ in range(4)]


@pytest.fixture
def h5file(tmp_path, pairs):
    path = tmp_path / "yfcc-sift-2000-test.hdf5"
    write_oanet(path, pairs)
    return path


def test_items_follow_spec_and_layout(h5file, pairs, tmp_path):
    ds = OANetHDF5Dataset(h5file, cache_dir=tmp_path / "cache")
    assert len(ds) == len(pairs) and ds.keys == frozenset(OANET_KEYS)
    assert ds._h5 is None  # __init__ closed the file
    for i, p in enumerate(pairs):
        s = ds[i]
        assert s["name"] == f"yfcc-sift-2000-test/{i}"
        x32 = p["x"].astype(np.float32)
        np.testing.assert_array_equal(s["x"].numpy(), x32)
        np.testing.assert_allclose(s["R"].numpy(), p["R"], atol=1e-7)
        np.testing.assert_allclose(s["t"].numpy(), p["t"] / np.linalg.norm(p["t"]), atol=1e-7)
        np.testing.assert_allclose(s["K0"].numpy(), p["K0"], rtol=1e-7)
        np.testing.assert_allclose(s["K1"].numpy(), p["K1"], rtol=1e-7)
        np.testing.assert_allclose(s["ratios"].numpy(), p["ratios"].astype(np.float32))
        np.testing.assert_array_equal(s["mutual"].numpy(), p["mutual"])
        ref = reference_labels(x32.astype(np.float64), s["R"].numpy(), s["t"].numpy())
        np.testing.assert_array_equal(s["labels"].numpy(), ref)
        assert 0 < ref.sum() < len(ref)
        # identical to make_sample on the same stored values
        with h5py.File(h5file) as f:
            R_st, t_st = f["Rs"][str(i)][()], f["ts"][str(i)][()]
        m = make_sample(R_st, t_st.reshape(3), x=x32, ratios=p["ratios"], mutual=p["mutual"], K0=s["K0"], K1=s["K1"])
        for k in ("x", "labels", "x_clean", "E", "virtual", "ratios", "mutual"):
            assert torch.equal(s[k], m[k]), k
        # noise-free points lie on the GT epipolar geometry
        lab = s["labels"].numpy()
        E = s["E"].numpy()
        xc = s["x_clean"].double().numpy()[lab]
        assert (
            np.abs(
                np.einsum(
                    "ni,ij,nj->n",
                    np.column_stack([xc[:, 2:], np.ones(len(xc))]),
                    E,
                    np.column_stack([xc[:, :2], np.ones(len(xc))]),
                )
            ).max()
            < 1e-6
        )


def test_cache_makes_second_epoch_free(h5file, tmp_path, monkeypatch):
    cache = tmp_path / "cache"
    first = [OANetHDF5Dataset(h5file, cache_dir=cache)[i] for i in range(4)]
    calls = []
    real = oh.make_sample

    def counting(*args, **kwargs):
        x = kwargs.get("x")
        if x is not None and len(x) > 0:
            calls.append(len(x))
        return real(*args, **kwargs)

    monkeypatch.setattr(oh, "make_sample", counting)
    ds = OANetHDF5Dataset(h5file, cache_dir=cache)  # a new object: what a new epoch / worker sees
    assert ds.label_cache.count() == 4
    second = [ds[i] for i in range(4)]
    assert calls == []  # no OTM at all on the second pass
    for a, b in zip(first, second):
        assert set(a) == set(b)
        for k in a:
            assert torch.equal(a[k], b[k]) if torch.is_tensor(a[k]) else a[k] == b[k], k
    # the cache key follows the file: rewriting it gives a new cache file
    old = ds.label_cache.path
    os.utime(h5file, ns=(os.stat(h5file).st_atime_ns, os.stat(h5file).st_mtime_ns + 10**9))
    assert OANetHDF5Dataset(h5file, cache_dir=cache).label_cache.path != old
    # no cache: always computed, same result
    nc = OANetHDF5Dataset(h5file, cache=False)
    assert nc.label_cache is None and torch.equal(nc[1]["labels"], first[1]["labels"])
    assert len(calls) == 1


def test_cache_entry_layout_and_cost(h5file, tmp_path):
    ds = OANetHDF5Dataset(h5file, cache_dir=tmp_path / "cache")
    labels, x_clean = ds.ground_truth(2)
    con = sqlite3.connect(ds.label_cache.path)
    n, inl, xc = con.execute("SELECT n, inliers, x_clean FROM pairs WHERE idx = 2").fetchone()
    con.close()
    assert n == len(labels)
    np.testing.assert_array_equal(np.frombuffer(inl, "<u2"), np.flatnonzero(labels))
    np.testing.assert_array_equal(np.frombuffer(xc, "<f4").reshape(-1, 4), x_clean[labels])
    assert len(inl) + len(xc) == 18 * labels.sum()


def test_filters(h5file, pairs, tmp_path):
    full = OANetHDF5Dataset(h5file, cache_dir=tmp_path / "cache")
    ds = OANetHDF5Dataset(h5file, ratio_threshold=0.8, max_matches=40, cache_dir=tmp_path / "cache")
    mu = OANetHDF5Dataset(h5file, mutual_only=True, cache_dir=tmp_path / "cache")
    for i, p in enumerate(pairs):
        f, s, m = full[i], ds[i], mu[i]
        keep = np.flatnonzero(p["ratios"].astype(np.float32) < 0.8)[:40]
        np.testing.assert_array_equal(s["x"].numpy(), p["x"].astype(np.float32)[keep])
        for k in ("labels", "x_clean", "ratios", "mutual"):
            assert torch.equal(s[k], f[k][keep]), k
        assert (s["ratios"] < 0.8).all() and len(s["x"]) <= 40
        assert torch.equal(m["x"], f["x"][f["mutual"]]) and m["mutual"].all()


def test_shape_variants_give_the_same_samples(tmp_path, pairs, h5file):
    alt = tmp_path / "alt.hdf5"
    write_oanet(alt, pairs, variant="alt")
    a = OANetHDF5Dataset(h5file, cache=False)
    b = OANetHDF5Dataset(alt, cache=False)
    for i in (0, 3):
        sa, sb = a[i], b[i]
        for k in ("x", "labels", "x_clean", "R", "t", "K0", "K1", "ratios", "mutual"):
            assert torch.equal(sa[k], sb[k]), k
    # single focal length: fx = fy
    one = tmp_path / "onef.hdf5"
    write_oanet(one, pairs[:1])
    with h5py.File(one, "a") as f:
        del f["f1s"]["0"]
        f["f1s"].create_dataset("0", data=np.array([650.0], np.float32))
    K0 = OANetHDF5Dataset(one, cache=False)[0]["K0"]
    assert K0[0, 0] == K0[1, 1] == 650.0
    # minimal file: xs, Rs, ts only
    mini = tmp_path / "mini.hdf5"
    write_oanet(mini, pairs[:2], drop=tuple(k for k in OANET_KEYS if k not in ("xs", "Rs", "ts")))
    s = OANetHDF5Dataset(mini, cache=False)[1]
    assert "K0" not in s and torch.equal(s["ratios"], torch.ones(len(s["x"]))) and not s["mutual"].any()
    assert torch.equal(s["labels"], a[1]["labels"])


def test_workers_pickling_and_collate(h5file, tmp_path):
    ds = OANetHDF5Dataset(h5file, cache_dir=tmp_path / "cache", ratio_threshold=0.9)
    expected = [ds[i] for i in range(len(ds))]  # opens the file in this (parent) process
    assert ds._h5 is not None
    clone = pickle.loads(pickle.dumps(ds))
    assert clone._h5 is None and torch.equal(clone[2]["x"], expected[2]["x"])
    loader = DataLoader(ds, batch_size=2, num_workers=2, collate_fn=collate, shuffle=False)
    batches = list(loader)
    assert [n for b in batches for n in b["name"]] == [s["name"] for s in expected]
    for b in batches:
        for j, name in enumerate(b["name"]):
            s = expected[int(name.split("/")[-1])]
            n = len(s["x"])
            assert torch.equal(b["x"][j, :n], s["x"]) and torch.equal(b["labels"][j, :n], s["labels"])
    ds.close()
    fresh = OANetHDF5Dataset(h5file, cache_dir=tmp_path / "cache2")
    assert fresh.precompute(num_workers=2, progress=False) == len(fresh)
    assert fresh.label_cache.count() == len(fresh)
    assert fresh.precompute(num_workers=0, progress=False) == 0


def test_corrupt_cache_falls_back_with_a_warning(h5file, tmp_path):
    ds = OANetHDF5Dataset(h5file, cache_dir=tmp_path / "cache")
    path = ds.label_cache.path
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(b"this is not an sqlite database" * 100)
    ref = OANetHDF5Dataset(h5file, cache=False)[0]
    with pytest.warns(RuntimeWarning, match="disabled"):
        s = ds[0]
    assert torch.equal(s["labels"], ref["labels"])


# ------------------------------------------------------------------ hostile files


def test_missing_file_and_not_hdf5(tmp_path):
    with pytest.raises(FileNotFoundError):
        OANetHDF5Dataset(tmp_path / "nope.hdf5")
    bad = tmp_path / "text.hdf5"
    bad.write_text("not hdf5")
    with pytest.raises(ValueError, match="cannot open as HDF5"):
        OANetHDF5Dataset(bad)


def test_truncated_file(h5file, tmp_path):
    cut = tmp_path / "cut.hdf5"
    data = h5file.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match=r"cut.hdf5.*truncated"):
        OANetHDF5Dataset(cut)


def test_missing_group(tmp_path, pairs):
    path = tmp_path / "norot.hdf5"
    write_oanet(path, pairs[:2], drop=("Rs",))
    with pytest.raises(ValueError, match=r"norot.hdf5.*\['Rs'\]"):
        OANetHDF5Dataset(path)
    path2 = tmp_path / "noratio.hdf5"
    write_oanet(path2, pairs[:2], drop=("ratios",))
    OANetHDF5Dataset(path2)  # fine without filtering
    with pytest.raises(ValueError, match="ratios"):
        OANetHDF5Dataset(path2, ratio_threshold=0.8)


def test_inconsistent_groups_and_pairs(tmp_path, pairs):
    path = tmp_path / "short.hdf5"
    write_oanet(path, pairs[:3])
    with h5py.File(path, "a") as f:
        del f["ts"]["2"]
    with pytest.raises(ValueError, match=r"'ts' holds 2 pairs but 'xs' holds 3"):
        OANetHDF5Dataset(path)
    with h5py.File(path, "a") as f:
        f["ts"].create_dataset("7", data=np.ones((3, 1), np.float32))
    ds = OANetHDF5Dataset(path, cache=False)
    ds[1]
    with pytest.raises(ValueError, match=r"group 'ts' has no dataset '2'"):
        ds[2]


@pytest.mark.parametrize(
    "key,data,match",
    [
        ("xs", np.zeros((1, 5, 3)), r"'xs/0' has shape \(1, 5, 3\); expected \(1, N, 4\)"),
        ("ratios", np.zeros(7), r"'ratios/0' has shape \(7,\); expected \(128,\)"),
        ("mutuals", np.zeros((2, 64)), r"'mutuals/0' has shape \(2, 64\)"),
        ("Rs", np.eye(4), r"'Rs/0' has shape \(4, 4\); expected \(3, 3\)"),
        ("ts", np.zeros((3, 1)), r"'ts/0' is zero"),
        ("f1s", np.array([1.0, 2.0, 3.0]), r"'f1s/0' has 3 values"),
        ("cx2s", np.array([1.0, 2.0]), r"'cx2s/0' has shape \(2,\)"),
        ("f2s", np.array([-5.0, 5.0]), r"focal lengths must be positive"),
        ("xs", np.full((1, 128, 4), np.nan), r"'xs/0' holds non-finite values"),
    ],
)
def test_wrong_shapes_name_file_key_and_pair(tmp_path, pairs, key, data, match):
    path = tmp_path / "bad.hdf5"
    write_oanet(path, pairs[:2])
    with h5py.File(path, "a") as f:
        del f[key]["0"]
        f[key].create_dataset("0", data=np.asarray(data, np.float32))
    ds = OANetHDF5Dataset(path, cache=False)
    ds[1]
    with pytest.raises(ValueError, match=match) as info:
        ds[0]
    assert "bad.hdf5" in str(info.value)


def test_bad_arguments_and_index(h5file):
    for kwargs in (dict(ratio_threshold=0), dict(ratio_threshold="0.8"), dict(max_matches=0), dict(threshold=-1.0)):
        with pytest.raises(ValueError):
            OANetHDF5Dataset(h5file, **kwargs)
    ds = OANetHDF5Dataset(h5file, cache=False)
    with pytest.raises(IndexError):
        ds[4]
    assert ds[-1]["name"].endswith("/3")


def test_group_is_a_dataset(tmp_path):
    path = tmp_path / "flat.hdf5"
    with h5py.File(path, "w") as f:
        f.create_dataset("xs", data=np.zeros((2, 5, 4)))
    with pytest.raises(ValueError, match="'xs' must be a group"):
        OANetHDF5Dataset(path)


def test_copy_of_file_is_a_different_cache_entry(h5file, tmp_path):
    other = tmp_path / "copy.hdf5"
    shutil.copy(h5file, other)
    a = OANetHDF5Dataset(h5file, cache_dir=tmp_path / "c")
    b = OANetHDF5Dataset(other, cache_dir=tmp_path / "c")
    assert a.label_cache.path != b.label_cache.path
