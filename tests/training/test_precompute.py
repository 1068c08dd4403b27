"""Precomputed samples (``data.precompute``): computed once, equal to the source's own samples,
reused from the disk cache, recomputed when unreadable; training with them gives the same
weights. The names from before the rename ("prepare") still work, with a DeprecationWarning."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch
from torch.utils.data import Dataset

from nacnet.config import load_config, resolve_config
from nacnet.data.precompute import PRECOMPUTED_KEYS, PrecomputedSource
from nacnet.data.sources import build_train_dataset, precomputed_path
from nacnet.data.synthetic import SyntheticConfig, SyntheticPairs
from nacnet.pretrained import read_weights
from nacnet.training import train

SYN = {"num_matches": [40, 90]}


class _Counting(Dataset):
    """A source that counts how many items were computed."""

    def __init__(self, ds):
        self.ds, self.calls = ds, 0

    def __len__(self):
        return len(self.ds)

    def __getitem__(self, i):
        self.calls += 1
        return self.ds[i]


def _source(n=5, seed=21):
    return SyntheticPairs(SyntheticConfig.from_dict(SYN), num_pairs=n, seed=seed)


def test_precomputed_items_equal_the_source_items(tmp_path):
    src = _source()
    prep = PrecomputedSource(src, tmp_path / "p.pt", progress=False)
    assert len(prep) == len(src) and not prep.loaded
    for i in range(len(src)):
        ref, got = src[i], prep[i]
        assert got["name"] == ref["name"]
        assert set(got) == {"name", *PRECOMPUTED_KEYS}
        for k in PRECOMPUTED_KEYS:
            assert got[k].dtype == ref[k].dtype and torch.equal(got[k], ref[k]), k
    # items are copies: changing one does not change the store
    item = prep[0]
    item["x"].zero_()
    assert torch.equal(prep[0]["x"], src[0]["x"])
    with pytest.raises(IndexError):
        prep[len(src)]


def test_disk_cache_is_reused_and_an_unreadable_entry_recomputed(tmp_path):
    path = tmp_path / "p.pt"
    first = _Counting(_source())
    PrecomputedSource(first, path, progress=False)
    assert first.calls == 5 and path.is_file()
    again = _Counting(_source())
    prep = PrecomputedSource(again, path, progress=False)
    assert again.calls == 0 and prep.loaded
    assert torch.equal(prep[3]["labels"], _source()[3]["labels"])
    path.write_bytes(b"not a torch file")
    broken = _Counting(_source())
    prep = PrecomputedSource(broken, path, progress=False)
    assert broken.calls == 5 and not prep.loaded
    # an entry of another length (e.g. a stale file) is not used either
    other = _Counting(_source(n=3))
    assert PrecomputedSource(other, path, progress=False).loaded is False and other.calls == 3


def test_cache_key_follows_what_changes_the_samples(tmp_path):
    conf = resolve_config({"data": {"train": {"sources": {"s": {"type": "synthetic", "num_pairs": 4, "seed": 1}}}}})
    src = conf["data"]["train"]["sources"]["s"]
    root = conf["data"]["root"]
    p = precomputed_path(src, root, tmp_path)
    assert p.parent == tmp_path / "train-samples"
    assert precomputed_path(dict(src, weight=7.0), root, tmp_path) == p  # the mix weight does not change samples
    assert precomputed_path(dict(src, seed=2), root, tmp_path) != p
    assert precomputed_path(dict(src, num_pairs=5), root, tmp_path) != p
    assert precomputed_path(dict(src, config={"num_matches": [10, 20]}), root, tmp_path) != p


def test_training_with_precomputed_samples_gives_the_same_weights(tmp_path, tiny_config):
    raw = tiny_config(steps=4, batch_size=4)
    raw["data"]["train"]["augment"] = {
        "subset": [30, 80],
        "swap_prob": 0.5,
        "rotate_prob": 0.5,
        "max_rotation_deg": 30.0,
    }
    plain = train(resolve_config(raw), out_dir=tmp_path / "plain")
    raw["data"]["precompute"] = True
    raw["data"]["precompute_cache_dir"] = str(tmp_path / "cache")
    conf = resolve_config(raw)
    ds = build_train_dataset(conf)
    assert all(isinstance(s, PrecomputedSource) for s in ds.sources)
    precomputed = train(conf, out_dir=tmp_path / "precomputed")
    assert list((tmp_path / "cache" / "train-samples").glob("*.pt"))
    a = read_weights(plain["weights"])["state_dict"]
    b = read_weights(precomputed["weights"])["state_dict"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert np.isclose(plain["final_val"]["f1"], precomputed["final_val"]["f1"])


def test_code_digest_follows_the_sample_modules_only(tmp_path, monkeypatch):
    import nacnet
    from nacnet.data.precompute import code_digest

    pkg = tmp_path / "nacnet"
    for rel in (
        "data/sample.py",
        "data/synthetic.py",
        "data/image_pairs.py",
        "data/matching.py",
        "geometry/solver.py",
        "data/photos.py",
    ):
        (pkg / rel).parent.mkdir(parents=True, exist_ok=True)
        (pkg / rel).write_text(f"# {rel}\n")
    monkeypatch.setattr(nacnet, "__file__", str(pkg / "__init__.py"))
    d0 = code_digest()
    (pkg / "data" / "photos.py").write_text("# changed\n")  # not a sample module
    (pkg / "data" / "colmap.py").write_text("# new\n")
    assert code_digest() == d0
    (pkg / "geometry" / "solver.py").write_text("# changed\n")
    d1 = code_digest()
    assert d1 != d0
    (pkg / "data" / "synthetic.py").write_text("# changed\n")
    assert code_digest() != d1


def test_deprecated_prepare_names_still_work_with_a_warning():
    import nacnet.data.precompute as pre
    import nacnet.training.data as old

    for module in (old, pre):
        with pytest.warns(DeprecationWarning, match="PrecomputedSource"):
            assert module.PreparedSource is PrecomputedSource
        with pytest.warns(DeprecationWarning, match="PRECOMPUTED_KEYS"):
            assert module.PREPARED_KEYS == PRECOMPUTED_KEYS
    with pytest.warns(DeprecationWarning, match="precomputed_path"):
        assert old.prepared_path is precomputed_path
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the new names and the plain re-exports do not warn
        assert old.PrecomputedSource is PrecomputedSource and old.build_train_dataset is build_train_dataset
    with pytest.raises(AttributeError):
        old.no_such_name  # noqa: B018


def test_deprecated_prepare_config_keys_are_read_as_precompute(tmp_path):
    (tmp_path / "base.yaml").write_text("data:\n  prepare: true\n  prepare_cache_dir: /somewhere\n")
    (tmp_path / "child.yaml").write_text("base: base.yaml\ndata:\n  precompute: false\n")
    with pytest.warns(DeprecationWarning, match="data.prepare"):
        conf = load_config(tmp_path / "base.yaml")
    assert conf["data"]["precompute"] is True and conf["data"]["precompute_cache_dir"] == "/somewhere"
    assert "prepare" not in conf["data"] and "prepare_cache_dir" not in conf["data"]
    with pytest.warns(DeprecationWarning):
        child = load_config(tmp_path / "child.yaml")  # the later file wins, whichever name it uses
    assert child["data"]["precompute"] is False
    with pytest.warns(DeprecationWarning, match="overrides"):
        conf = resolve_config({}, ["data.prepare=true"])
    assert conf["data"]["precompute"] is True
    with pytest.warns(DeprecationWarning), pytest.raises(ValueError, match="both set"):
        resolve_config({"data": {"prepare": True, "precompute": False}})
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert resolve_config({"data": {"precompute": True}})["data"]["precompute"] is True


def test_a_run_started_with_the_old_key_names_resumes_exactly(tmp_path, tiny_config):
    """A checkpoint whose saved config has ``data.prepare`` / ``data.prepare_cache_dir`` (a run of
    an older nacnet) resumes under the new names and ends as an uninterrupted run."""
    from nacnet.training import checkpoint as ckpt

    def raw(steps, **data):
        r = tiny_config(steps=steps, batch_size=4, checkpoint_every=2)
        r["data"].update(data)
        return r

    cache = str(tmp_path / "cache")
    full = train(resolve_config(raw(5, precompute=True, precompute_cache_dir=cache)), out_dir=tmp_path / "full")
    part = tmp_path / "part"
    train(resolve_config(raw(3, precompute=True, precompute_cache_dir=cache)), out_dir=part)
    state = ckpt.load_checkpoint(part / "last.pt")
    d = state["config"]["data"]
    d["prepare"], d["prepare_cache_dir"] = d.pop("precompute"), d.pop("precompute_cache_dir")
    ckpt.atomic_save(state, part / "last.pt")
    with pytest.warns(DeprecationWarning):
        conf = resolve_config(raw(5, prepare=True, prepare_cache_dir=cache))
    resumed = train(conf, out_dir=part, resume=True)
    assert resumed["start_step"] == 3 and resumed["steps"] == 5
    a = read_weights(full["weights"])["state_dict"]
    b = read_weights(resumed["weights"])["state_dict"]
    assert all(torch.equal(a[k], b[k]) for k in a)
