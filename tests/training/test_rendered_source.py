"""The ``rendered`` data source in a training config: ``nacnet train`` on rendered pairs mixed
with synthetic ones by weight, the validation scenes left out of the textures, config errors
that name the key."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import torch
import yaml

from nacnet.cli import main
from nacnet.config import resolve_config
from nacnet.data import rendered as rd
from nacnet.data.sources import build_train_dataset

# small, fast pairs (the tests' budget: a few seconds)
SMALL = {"size0": [110, 120], "max_keypoints": 150, "min_true_inliers": 5, "max_tries": 2}


def _photo_root(tmp_path):
    """Two photo sets in the shared data's layout, one of them named like a validation scene."""
    root = tmp_path / "photos_root"
    rng = np.random.default_rng(0)
    for name, n in (("facade", 2), ("strecha_castlep30", 1)):
        d = root / "photos" / name / "images"
        d.mkdir(parents=True)
        for i in range(n):
            img = np.zeros((150, 200, 3), np.float32)
            for cells, amp in ((4, 90.0), (12, 60.0), (40, 40.0)):
                img += amp * cv2.resize(
                    rng.standard_normal((cells, cells * 4 // 3, 3)).astype(np.float32),
                    (200, 150),
                    interpolation=cv2.INTER_CUBIC,
                )
            cv2.imwrite(str(d / f"{i}.png"), np.clip(img + 128, 0, 255).astype(np.uint8))
    return root


def _source(root, tmp_path, **kw):
    return {
        "type": "rendered",
        "root": str(root),
        "num_pairs": 4,
        "seed": 5,
        "config": dict(SMALL),
        "cache_dir": str(tmp_path / "cache"),
        **kw,
    }


def test_nacnet_train_reads_a_rendered_source(tmp_path, tiny_config, capsys):
    root = _photo_root(tmp_path)
    raw = tiny_config(steps=2, batch_size=2)
    raw["data"]["train"]["sources"]["ren"] = _source(root, tmp_path, weight=1.0, num_pairs=2)
    raw["data"]["val"]["sources"]["renval"] = _source(root, tmp_path, seed=6, num_pairs=1)
    cfg = tmp_path / "ren.yaml"
    cfg.write_text(yaml.safe_dump(raw, sort_keys=False))
    assert main(["train", "--config", str(cfg), "--out", str(tmp_path / "run")]) == 0
    assert json.loads(capsys.readouterr().out)["steps"] == 2
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["final_val"]["renval/num_pairs"] == 1
    # the rendered pairs were written to the disk cache (training and validation sets)
    assert len(list((tmp_path / "cache" / "rendered").glob("*/*.npz"))) >= 2


def test_rendered_source_is_weighted_and_leaves_out_the_validation_scenes(tmp_path, tiny_config):
    root = _photo_root(tmp_path)
    raw = tiny_config()
    raw["data"]["train"]["sources"]["syn"]["weight"] = 1.0
    raw["data"]["train"]["sources"]["ren"] = _source(root, tmp_path, weight=3.0)
    conf = resolve_config(raw)
    assert conf["data"]["train"]["sources"]["ren"]["exclude"] is None  # the schema's default
    ds = build_train_dataset(conf)
    names = ds.names
    # the schedule draws the sources in the ratio of their weights (3 : 1)
    drawn = np.array([ds.schedule.locate(k)[0] for k in range(4000)])
    share = float((drawn == names.index("ren")).mean())
    assert abs(share - 0.75) < 0.03
    # a rendered sample of the mix: the training keys, the photo from "facade" only
    k = next(k for k in range(100) if ds.schedule.locate(k)[0] == names.index("ren"))
    s = ds[k]
    assert s["x"].shape[1] == 4 and s["labels"].dtype == torch.bool
    ren = ds.sources[names.index("ren")]
    ren = getattr(ren, "dataset", ren)
    assert isinstance(ren, rd.RenderedPairs)
    assert {p.parent.parent.name for p in ren.photos} == {"facade"}
    # exclude: [] keeps every set
    raw["data"]["train"]["sources"]["ren"]["exclude"] = []
    ren_all = build_train_dataset(resolve_config(raw)).sources[names.index("ren")]
    assert {p.parent.parent.name for p in getattr(ren_all, "dataset", ren_all).photos} == {
        "facade",
        "strecha_castlep30",
    }


def test_rendered_config_errors_name_the_key(tmp_path, tiny_config):
    root = _photo_root(tmp_path)
    typo = tiny_config()
    typo["data"]["train"]["sources"]["ren"] = _source(root, tmp_path, config={"size_0": [100, 120]})
    with pytest.raises(ValueError, match=r"data\.train\.sources\.ren\.config\.size_0'; did you mean 'size0'"):
        resolve_config(typo)
    bad = tiny_config()
    bad["data"]["train"]["sources"]["ren"] = _source(root, tmp_path, config={"num_planes": [1, 2]})
    with pytest.raises(ValueError, match=r"^data\.train\.sources\.ren: num_planes"):
        build_train_dataset(resolve_config(bad))
    missing = tiny_config()
    missing["data"]["train"]["sources"]["ren"] = _source(root, tmp_path, sets=["nope"])
    with pytest.raises(FileNotFoundError, match="nope"):
        build_train_dataset(resolve_config(missing))
