"""Atomic checkpoint writes: a failed or interrupted write never corrupts the previous file."""

from __future__ import annotations

import errno
import random

import numpy as np
import pytest
import torch

from nacnet.training import checkpoint as ckpt


def _obj(step):
    return {
        "format": ckpt.FORMAT,
        "format_version": 1,
        "model": {"w": torch.full((50, 50), float(step))},
        "model_conf": {"dim": 8},
        "step": step,
    }


def _failing_writer(exc):
    """A writer that puts half a checkpoint on disk, then fails (disk full, crash)."""

    def write(obj, f):
        f.write(b"PK\x03\x04 partial checkpoint bytes" * 100)
        f.flush()
        raise exc

    return write


@pytest.mark.parametrize("exc", [OSError(errno.ENOSPC, "No space left on device"), KeyboardInterrupt()])
def test_failed_write_keeps_previous_checkpoint(tmp_path, monkeypatch, exc):
    path = tmp_path / "last.pt"
    ckpt.atomic_save(_obj(1), path)
    before = path.read_bytes()
    monkeypatch.setattr(ckpt, "_write", _failing_writer(exc))
    with pytest.raises(type(exc)):
        ckpt.atomic_save(_obj(2), path)
    assert path.read_bytes() == before
    assert ckpt.load_checkpoint(path)["step"] == 1
    assert not list(tmp_path.glob(".*.tmp"))  # the partial temp file was removed


def test_killed_write_leaves_only_a_stale_temp_file(tmp_path):
    path = tmp_path / "last.pt"
    ckpt.atomic_save(_obj(3), path)
    # what a SIGKILL in the middle of a write leaves: a partial temp file beside the checkpoint
    stale = tmp_path / ".last.pt.12345.abcdef01.tmp"
    stale.write_bytes(b"partial")
    assert ckpt.load_checkpoint(path)["step"] == 3
    assert ckpt.remove_stale_temp(tmp_path) == 1
    assert not stale.exists() and path.exists()


def test_corrupt_or_foreign_files_are_clear_errors(tmp_path):
    path = tmp_path / "last.pt"
    ckpt.atomic_save(_obj(4), path)
    data = path.read_bytes()
    (tmp_path / "trunc.pt").write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="corrupt or truncated"):
        ckpt.load_checkpoint(tmp_path / "trunc.pt")
    torch.save({"something": 1}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="not a nacnet training checkpoint"):
        ckpt.load_checkpoint(tmp_path / "other.pt")
    with pytest.raises(FileNotFoundError):
        ckpt.load_checkpoint(tmp_path / "missing.pt")


def test_rng_state_round_trip(tmp_path):
    random.seed(1)
    np.random.seed(2)
    torch.manual_seed(3)
    state = ckpt.get_rng_state()
    ckpt.atomic_save({"rng": state}, tmp_path / "rng.pt")
    ref = (random.random(), np.random.rand(3).tolist(), torch.rand(3).tolist())
    loaded = torch.load(tmp_path / "rng.pt", weights_only=True)["rng"]  # plain data only
    ckpt.set_rng_state(loaded)
    assert (random.random(), np.random.rand(3).tolist(), torch.rand(3).tolist()) == ref
