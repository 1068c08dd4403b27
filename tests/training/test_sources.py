"""Training on each kind of data source through the config: an OANet-layout HDF5 file (written
here with h5py), synthetic pairs with the augmentation section, and the shared image-pair sets."""

from __future__ import annotations

import h5py
import numpy as np
import pytest
import torch

from nacnet.config import load_config, resolve_config
from nacnet.data.sources import build_train_dataset
from nacnet.data.synthetic import SyntheticConfig, SyntheticPairs
from nacnet.training import train


def _write_oanet_file(path, n_pairs, seed):
    """OANet's dump layout: one group per key, one dataset per pair named "0", "1", ..."""
    ds = SyntheticPairs(SyntheticConfig.from_dict({"num_matches": [60, 100]}), num_pairs=n_pairs, seed=seed)
    with h5py.File(path, "w") as f:
        groups = {k: f.create_group(k) for k in ("xs", "Rs", "ts", "ratios", "mutuals")}
        for i in range(n_pairs):
            s = ds[i]
            groups["xs"].create_dataset(str(i), data=s["x"].numpy()[None].astype(np.float32))
            groups["Rs"].create_dataset(str(i), data=s["R"].numpy().astype(np.float32))
            groups["ts"].create_dataset(str(i), data=s["t"].numpy().reshape(3, 1).astype(np.float32))
            groups["ratios"].create_dataset(str(i), data=s["ratios"].numpy().astype(np.float32))
            groups["mutuals"].create_dataset(str(i), data=s["mutual"].numpy().astype(np.float32))
    return path


def test_hdf5_source_trains_and_validates(tmp_path, tiny_config, monkeypatch):
    _write_oanet_file(tmp_path / "toy-train.hdf5", 12, seed=1)
    _write_oanet_file(tmp_path / "toy-val.hdf5", 4, seed=2)
    monkeypatch.setenv("TOY_DATA", str(tmp_path))
    raw = tiny_config(steps=3, val_every=3)
    raw["data"]["train"]["sources"] = {
        "toy": {"type": "hdf5", "path": "${TOY_DATA}/toy-train.hdf5", "cache_dir": str(tmp_path / "cache")}
    }
    raw["data"]["val"]["sources"] = {
        "toyval": {"type": "hdf5", "path": "${TOY_DATA}/toy-val.hdf5", "cache_dir": str(tmp_path / "cache")}
    }
    summary = train(resolve_config(raw), out_dir=tmp_path / "run")
    assert summary["steps"] == 3 and summary["final_val"]["toyval/num_pairs"] == 4
    with pytest.raises(FileNotFoundError):
        bad = tiny_config()
        bad["data"]["train"]["sources"] = {"toy": {"type": "hdf5", "path": str(tmp_path / "missing.hdf5")}}
        train(resolve_config(bad), out_dir=tmp_path / "run2")


def test_augment_section_reaches_the_samples(tiny_config):
    raw = tiny_config()
    raw["data"]["train"]["augment"] = {"subset": [20, 30], "swap_prob": 1.0}
    raw["data"]["train"]["clean_inliers"] = False
    conf = resolve_config(raw)
    ds = build_train_dataset(conf)
    base = SyntheticPairs(SyntheticConfig.from_dict({"num_matches": [60, 120]}), num_pairs=32, seed=11)
    for k in range(6):
        s = ds[k]
        assert 20 <= s["x"].shape[0] <= 30
        i = ds.schedule.locate(k)[1]
        ref = base[i]
        # swapped views: R -> R^T, and every kept match is a swapped original match
        assert torch.allclose(s["R"], ref["R"].T)
        swapped = torch.cat([ref["x"][:, 2:], ref["x"][:, :2]], dim=1)
        assert all(bool((swapped == row).all(dim=1).any()) for row in s["x"])
    with pytest.raises(ValueError, match="swap_prob"):
        bad = tiny_config()
        bad["data"]["train"]["augment"] = {"swap_prb": 0.5}
        build_train_dataset(resolve_config(bad))


def test_synthetic_config_errors_name_the_key(tiny_config):
    """A bad value or a typo inside a synthetic source's config names the full config key."""
    bad = tiny_config()
    bad["data"]["train"]["sources"]["syn"]["config"] = {"inlier_ratio": [0.5, 2.0]}
    with pytest.raises(ValueError, match=r"^data\.train\.sources\.syn\.config: inlier_ratio: expected a range"):
        build_train_dataset(resolve_config(bad))
    typo = tiny_config()
    typo["data"]["train"]["sources"]["syn"]["config"] = {"num_matche": [60, 120]}
    with pytest.raises(ValueError, match=r"data\.train\.sources\.syn\.config\.num_matche'; did you mean 'num_matches'"):
        resolve_config(typo)


def test_cpu_config_data_from_the_shared_sets(shared_data, monkeypatch):
    """The CPU config's sources resolve against the shared data (no training: SIFT may be slow)."""
    monkeypatch.setenv("NACNET_SHARED_DATA", shared_data)
    conf = load_config("cpu-stage1")
    from nacnet.data.sources import _sets_of

    dev = conf["data"]["train"]["sources"]["dev"]
    names = [p.name for p in _sets_of(dev, conf["data"]["root"])]
    assert names == ["instantngp_fox", "lund_door", "strecha_herzjesusp25", "astrovision_vesta"]
    held = conf["data"]["val"]["sources"]["heldout"]
    assert [p.name for p in _sets_of(held, conf["data"]["root"])] == ["strecha_castlep30", "middlebury_dino"]


def test_image_pairs_source_trains(shared_data, tmp_path, tiny_config):
    """A real set folder as a training source (the smallest shared set: 4 images, 6 pairs)."""
    raw = tiny_config(steps=2, batch_size=2)
    raw["data"]["root"] = shared_data
    raw["data"]["train"]["sources"]["vesta"] = {"type": "image_pairs", "sets": ["astrovision_vesta"], "weight": 1.0}
    raw["data"]["train"]["sources"]["syn"]["weight"] = 0.0  # only the real pairs
    summary = train(resolve_config(raw), out_dir=tmp_path / "run")
    assert summary["steps"] == 2 and summary["num_skipped"] == 0
