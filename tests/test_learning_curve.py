"""benchmarks/learning_curve.py: which snapshots a call evaluates (--every, --steps, --ema)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _module():
    spec = importlib.util.spec_from_file_location("learning_curve", REPO / "benchmarks" / "learning_curve.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _run(tmp_path: Path, steps, sub="snapshots") -> Path:
    d = tmp_path / "run" / sub
    d.mkdir(parents=True)
    for s in steps:
        (d / f"step-{s:07d}.pt").write_bytes(b"")
    (d / "notes.txt").write_text("not a snapshot")
    return tmp_path / "run"


def test_every_keeps_the_last_and_steps_pick_exactly(tmp_path):
    lc = _module()
    run = _run(tmp_path, [500, 1000, 1500, 2000, 2500])
    assert [s for s, _ in lc._snapshots(run, 1)] == [500, 1000, 1500, 2000, 2500]
    assert [s for s, _ in lc._snapshots(run, 2)] == [500, 1500, 2500]
    assert [s for s, _ in lc._snapshots(run, 3)] == [500, 2000, 2500]
    picked = lc._snapshots(run, 1, steps=[2000, 1000, 2000])
    assert picked == [(1000, run / "snapshots" / "step-0001000.pt"), (2000, run / "snapshots" / "step-0002000.pt")]
    with pytest.raises(SystemExit, match=r"no snapshot of step\(s\) \[750\]"):
        lc._snapshots(run, 1, steps=[750, 1000])


def test_ema_snapshots_are_their_own_folder(tmp_path):
    lc = _module()
    run = _run(tmp_path, [500, 1000])
    (run / "snapshots" / "ema").mkdir()
    (run / "snapshots" / "ema" / "step-0001000.pt").write_bytes(b"")
    assert [s for s, _ in lc._snapshots(run, 1, sub="snapshots/ema")] == [1000]
    assert [s for s, _ in lc._snapshots(run, 1)] == [500, 1000]
