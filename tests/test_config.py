"""Config resolution: defaults <- YAML <- overrides, unknown keys, env expansion, saving."""

from __future__ import annotations

import textwrap

import pytest
import yaml

from nacnet.config import (
    DEFAULT_CONFIG,
    SOURCE_SCHEMAS,
    diff_configs,
    list_configs,
    load_config,
    parse_overrides,
    parse_value,
    save_config,
)


def _write(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(textwrap.dedent(text))
    return p


def test_defaults_only():
    conf = load_config(None)
    assert conf["train"]["lr"] == 1e-4 and conf["train"]["batch_size"] == 32
    assert conf["model"]["dim"] == 512 and conf["model"]["num_res_blocks"] == 6
    assert conf["loss"]["beta_out"] == 10.0
    # the defaults dict itself is never modified
    conf["train"]["lr"] = 5.0
    assert DEFAULT_CONFIG["train"]["lr"] == 1e-4


@pytest.mark.parametrize(
    "text, expected",
    [
        ("3e-4", 3e-4),
        ("1.5", 1.5),
        ("12", 12),
        ("true", True),
        ("null", None),
        ("[1, 2]", [1, 2]),
        ("abc", "abc"),
        ("-2E+3", -2000.0),
        ("{a: 1}", {"a": 1}),
    ],
)
def test_parse_value(text, expected):
    v = parse_value(text)
    assert v == expected and type(v) is type(expected)


def test_overrides_dotted_and_typed(tmp_path):
    p = _write(
        tmp_path,
        "c.yaml",
        """
        train:
          lr: 1e-3        # YAML 1.1 reads this as a string; it must become a float
          steps: 10
        model: {dim: 64}
    """,
    )
    conf = load_config(p, ["train.lr=3e-4", "model.dim=32", "train.lr_milestones=[5, 8]", "seed=7"])
    assert conf["train"]["lr"] == pytest.approx(3e-4) and isinstance(conf["train"]["lr"], float)
    assert conf["model"]["dim"] == 32 and conf["train"]["lr_milestones"] == [5, 8] and conf["seed"] == 7
    assert conf["train"]["steps"] == 10  # from the file
    assert conf["train"]["batch_size"] == 32  # from the defaults
    conf2 = load_config(p)
    assert conf2["train"]["lr"] == pytest.approx(1e-3) and isinstance(conf2["train"]["lr"], float)
    # an int where a float is expected is accepted and becomes a float
    assert isinstance(load_config(None, ["train.lr=1"])["train"]["lr"], float)


@pytest.mark.parametrize(
    "override, key, hint",
    [
        ("train.lrr=1", "train.lrr", "did you mean 'lr'"),  # nested typo with a close match
        ("modle.dim=3", "modle", "did you mean 'model'"),
        ("model.dimm=3", "model.dimm", "did you mean 'dim'"),
        ("loss.beta_outt=3", "loss.beta_outt", "did you mean 'beta_out'"),
        ("data.train.max_match=3", "data.train.max_match", "did you mean 'max_matches'"),
    ],
)
def test_unknown_keys_are_errors_with_close_matches(override, key, hint):
    with pytest.raises(ValueError) as e:
        load_config(None, [override])
    assert repr(key) in str(e.value) and hint in str(e.value)


def test_unknown_keys_in_files_and_sources(tmp_path):
    p = _write(tmp_path, "c.yaml", "train: {stepz: 3}\n")
    with pytest.raises(ValueError, match="train.stepz.*steps"):
        load_config(p)
    p = _write(
        tmp_path,
        "s.yaml",
        """
        data:
          train:
            sources:
              syn: {type: synthetic, num_pair: 5}
    """,
    )
    with pytest.raises(ValueError, match="num_pair.*num_pairs"):
        load_config(p)
    p = _write(
        tmp_path,
        "s2.yaml",
        """
        data:
          train:
            sources:
              syn: {type: synthetic, config: {inlier_ratoi: [0.1, 0.2]}}
    """,
    )
    with pytest.raises(ValueError, match="inlier_ratoi.*inlier_ratio"):
        load_config(p)
    p = _write(
        tmp_path,
        "s3.yaml",
        """
        data:
          train:
            sources:
              x: {type: sqlite}
    """,
    )
    with pytest.raises(ValueError, match="type"):
        load_config(p)


def test_wrong_types_are_errors():
    for ov in ("train.steps=abc", "train.lr=fast", "model.mute_noise=3", "train.lr_milestones=5"):
        with pytest.raises(ValueError):
            load_config(None, [ov])
    with pytest.raises(ValueError, match="key=value"):
        parse_overrides(["train.lr"])


def test_sources_get_their_schema_defaults(tmp_path):
    p = _write(
        tmp_path,
        "c.yaml",
        """
        data:
          train:
            sources:
              syn: {type: synthetic, weight: 2}
              dev: {type: image_pairs, sets: [a]}
    """,
    )
    conf = load_config(p, ["data.train.sources.syn.num_pairs=5"])
    syn = conf["data"]["train"]["sources"]["syn"]
    assert syn["weight"] == 2.0 and syn["num_pairs"] == 5
    assert set(syn) == set(SOURCE_SCHEMAS["synthetic"])
    dev = conf["data"]["train"]["sources"]["dev"]
    assert dev["sets"] == ["a"] and dev["max_keypoints"] == 2000 and set(dev) == set(SOURCE_SCHEMAS["image_pairs"])


def test_env_expansion(tmp_path, monkeypatch):
    p = _write(
        tmp_path,
        "c.yaml",
        """
        data:
          root: ${MY_DATA_ROOT:-/default/data}
          train:
            sources:
              h: {type: hdf5, path: "${MY_DATA}/yfcc-sift-2000-train.hdf5"}
    """,
    )
    monkeypatch.delenv("MY_DATA_ROOT", raising=False)
    monkeypatch.delenv("MY_DATA", raising=False)
    with pytest.raises(ValueError, match="MY_DATA"):
        load_config(p)  # unset, no default
    monkeypatch.setenv("MY_DATA", "/x/y")
    conf = load_config(p)
    assert conf["data"]["root"] == "/default/data"
    assert conf["data"]["train"]["sources"]["h"]["path"] == "/x/y/yfcc-sift-2000-train.hdf5"
    monkeypatch.setenv("MY_DATA_ROOT", "/elsewhere")
    assert load_config(p)["data"]["root"] == "/elsewhere"
    # overrides are expanded as well
    assert load_config(p, ["train.out_dir=${MY_DATA}/runs"])["train"]["out_dir"] == "/x/y/runs"


def test_base_inheritance(tmp_path):
    _write(tmp_path, "a.yaml", "train: {steps: 5, lr: 0.5}\nmodel: {dim: 8}\n")
    p = _write(tmp_path, "b.yaml", "base: a.yaml\ntrain: {steps: 9}\n")
    conf = load_config(p)
    assert conf["train"]["steps"] == 9 and conf["train"]["lr"] == 0.5 and conf["model"]["dim"] == 8
    _write(tmp_path, "loop1.yaml", "base: loop2.yaml\n")
    p = _write(tmp_path, "loop2.yaml", "base: loop1.yaml\n")
    with pytest.raises(ValueError, match="loops"):
        load_config(p)


def test_saved_config_round_trip(tmp_path):
    conf = load_config("cpu-stage2", ["train.steps=3"])
    path = save_config(conf, tmp_path / "run" / "config.yaml")
    assert yaml.safe_load(path.read_text()) == conf
    assert load_config(path) == conf
    assert diff_configs(conf, load_config(path, ["train.lr=1"])) == ["train.lr"]
    assert not list((tmp_path / "run").glob(".*.tmp"))


def test_shipped_configs_resolve():
    names = list_configs()
    for expected in ("cpu-stage1", "cpu-stage2", "yfcc-stage1", "yfcc-stage2", "sun3d-stage1", "sun3d-stage2"):
        assert expected in names
    for name in names:
        conf = load_config(name)
        assert conf["name"] == name
    s1, s2 = load_config("cpu-stage1"), load_config("cpu-stage2")
    # SPEC stages
    assert s1["model"]["mute_noise"] and s1["loss"]["blocks"] == "all" and not s1["loss"]["noise"]
    assert s1["data"]["train"]["clean_inliers"]
    assert not s2["model"]["mute_noise"] and s2["loss"]["blocks"] == "last" and s2["loss"]["noise"]
    assert not s2["data"]["train"]["clean_inliers"] and s2["train"]["init_from"].endswith("cpu-stage1/best.pt")
    # the held-out validation scenes are never trained on
    held = {"strecha_castlep30", "middlebury_dino"}
    for conf in (s1, s2):
        for src in conf["data"]["train"]["sources"].values():
            if src["type"] == "image_pairs":
                assert src["sets"] and not held & set(src["sets"])
        val_sets = {
            s for src in conf["data"]["val"]["sources"].values() if src["type"] == "image_pairs" for s in src["sets"]
        }
        assert val_sets == held
    y1 = load_config("yfcc-stage1")
    assert (y1["model"]["dim"], y1["model"]["num_res_blocks"], y1["model"]["num_nac_blocks"]) == (512, 6, 3)
    assert y1["train"]["lr"] == 1e-4 and y1["train"]["batch_size"] == 32 and y1["train"]["grad_clip"] == 0.5


def test_missing_config_file():
    with pytest.raises(FileNotFoundError, match="shipped"):
        load_config("no-such-config")
    with pytest.raises(FileNotFoundError):
        load_config("/no/such/file.yaml")
