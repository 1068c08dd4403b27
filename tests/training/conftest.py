"""Tiny training configs for the trainer tests (a model of width 16-32 on small synthetic sets)."""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Any

import pytest
import yaml

REPO = Path(__file__).resolve().parents[2]


def tiny_raw(steps: int = 20, batch_size: int = 4, **train: Any) -> dict[str, Any]:
    """A raw (unresolved) config: dim-16 model, one synthetic training source with small pairs
    and a tiny synthetic validation set; one torch thread, no progress bar, no TensorBoard."""
    return {
        "name": "tiny",
        "seed": 3,
        "model": {"dim": 16, "num_res_blocks": 1, "num_nac_blocks": 2, "mute_noise": True},
        "loss": {"blocks": "all", "noise": False},
        "data": {
            "train": {
                "sources": {
                    "syn": {"type": "synthetic", "num_pairs": 32, "seed": 11, "config": {"num_matches": [60, 120]}}
                },
                "max_matches": 100,
                "clean_inliers": True,
            },
            "val": {
                "sources": {
                    "synval": {"type": "synthetic", "num_pairs": 8, "seed": 12, "config": {"num_matches": [60, 120]}}
                },
                "batch_size": 4,
            },
        },
        "train": {
            "steps": steps,
            "batch_size": batch_size,
            "lr": 1e-3,
            "val_every": 0,
            "checkpoint_every": 5,
            "log_every": 5,
            "threads": 1,
            "progress": False,
            "tensorboard": False,
            "device": "cpu",
            **train,
        },
    }


@pytest.fixture
def tiny_config():
    """``tiny_config(**train_overrides) -> raw config dict``."""
    return tiny_raw


def write_config(path: Path, raw: dict[str, Any]) -> Path:
    path.write_text(yaml.safe_dump(raw, sort_keys=False))
    return path


def subprocess_env() -> dict[str, str]:
    """Environment for child trainers: the repo importable, one thread, the tests' cache."""
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env["OMP_NUM_THREADS"] = "1"
    env.setdefault("NACNET_CACHE", os.path.join(os.path.expanduser("~"), ".cache", "nacnet-tests"))
    return env


PYTHON = sys.executable


@pytest.fixture
def write_yaml():
    """``write_yaml(path, raw) -> path``."""
    return write_config


@pytest.fixture
def child_env() -> dict[str, str]:
    return subprocess_env()


@pytest.fixture
def python() -> str:
    return PYTHON
