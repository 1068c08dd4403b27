"""``nacnet train`` on the command line (in-process through :func:`nacnet.cli.main`)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
import yaml

from nacnet.cli import main


def test_help_documents_the_command(capsys):
    with pytest.raises(SystemExit) as e:
        main(["train", "--help"])
    assert e.value.code == 0
    text = capsys.readouterr().out
    for needle in ("--config", "--resume", "--out", "key=value", "torchrun", "cpu-stage1"):
        assert needle in text


def test_print_config_with_overrides(capsys):
    assert main(["train", "--config", "cpu-stage1", "--print-config", "train.lr=3e-4", "model.dim=64"]) == 0
    conf = yaml.safe_load(capsys.readouterr().out)
    assert conf["train"]["lr"] == pytest.approx(3e-4) and conf["model"]["dim"] == 64


def test_user_errors_are_one_line_exit_2(capsys, tmp_path):
    assert main(["train", "--config", "cpu-stage1", "train.lrr=1"]) == 2
    err = capsys.readouterr().err
    assert "unknown config key 'train.lrr'" in err and "did you mean 'lr'" in err
    assert len(err.strip().splitlines()) == 1
    assert main(["train", "--config", "nope"]) == 2
    assert main(["train"]) == 2
    assert "--config is required" in capsys.readouterr().err


def test_train_and_resume_from_the_command_line(tmp_path, tiny_config, write_yaml, capsys):
    cfg = write_yaml(tmp_path / "tiny.yaml", tiny_config(steps=4, checkpoint_every=2))
    out = tmp_path / "run"
    assert main(["train", "--config", str(cfg), "--out", str(out)]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["steps"] == 4 and printed["weights"].endswith("weights.pt")
    assert main(["train", "--config", str(cfg), "--out", str(out)]) == 2  # exists: needs --resume
    # --resume alone continues from the run folder's saved config; more steps as an override
    assert main(["train", "--resume", "--out", str(out), "train.steps=6"]) == 0
    assert json.loads(capsys.readouterr().out)["steps"] == 6


def test_deprecated_config_key_warns_on_the_command_line(tmp_path):
    """`data.prepare` (now `data.precompute`) still loads, and `nacnet train` shows its warning
    (Python hides DeprecationWarnings of library code unless the command turns them on)."""
    cfg = tmp_path / "old.yaml"
    cfg.write_text("base: cpu-stage1\ndata:\n  prepare: false\n")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONWARNINGS"}
    r = subprocess.run(
        [sys.executable, "-m", "nacnet", "train", "--config", str(cfg), "--print-config"],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    assert "config key 'data.prepare' is deprecated" in r.stderr
    assert "precompute: false" in r.stdout and "prepare:" not in r.stdout
