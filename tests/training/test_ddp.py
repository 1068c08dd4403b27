"""DDP with torchrun (gloo, CPU, 2 processes) matches one process with the same global batch."""

from __future__ import annotations

import json
import subprocess

import torch

from nacnet.config import load_config
from nacnet.training import checkpoint as ckpt
from nacnet.training import train


def test_two_process_ddp_matches_single_process(tmp_path, tiny_config, write_yaml, child_env, python):
    raw = tiny_config(steps=6, batch_size=8, checkpoint_every=3, val_every=3)
    cfg = write_yaml(tmp_path / "tiny.yaml", raw)
    out = tmp_path / "ddp"
    cmd = [
        python,
        "-m",
        "torch.distributed.run",
        "--standalone",
        "--nproc_per_node=2",
        "-m",
        "nacnet",
        "train",
        "--config",
        str(cfg),
        "--out",
        str(out),
    ]
    res = subprocess.run(cmd, env=child_env, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["world_size"] == 2 and summary["steps"] == 6
    last = ckpt.load_checkpoint(out / "last.pt")
    assert last["world_size"] == 2 and last["step"] == 6

    single = train(load_config(cfg), out_dir=tmp_path / "single")
    assert single["world_size"] == 1
    a = torch.load(out / "weights.pt", weights_only=True)["state_dict"]
    b = torch.load(tmp_path / "single" / "weights.pt", weights_only=True)["state_dict"]
    diffs = {k: float((a[k] - b[k]).abs().max()) for k in a}
    moved = max(float((ckpt.load_checkpoint(out / "last.pt")["model"][k]).abs().max()) for k in a)
    print(
        f"DDP (2 x 4 pairs) vs 1 x 8 pairs after 6 steps: max |dw| = {max(diffs.values()):.3g} (max |w| = {moved:.3g})"
    )
    assert all(torch.allclose(a[k], b[k], rtol=1e-4, atol=1e-5) for k in a)
    # rank 0 alone wrote the outputs and ran the validations
    rows = [json.loads(r) for r in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows if r["type"] == "val"] == [3, 6]


def test_nproc_flag_starts_ddp(tmp_path, tiny_config, write_yaml, child_env, python):
    # `nacnet train --nproc 2` is torchrun with 2 processes, one command
    cfg = write_yaml(tmp_path / "tiny.yaml", tiny_config(steps=2, batch_size=4, checkpoint_every=2, val_every=0))
    out = tmp_path / "nproc"
    res = subprocess.run(
        [python, "-m", "nacnet", "train", "--config", str(cfg), "--nproc", "2", "--out", str(out)],
        env=child_env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["world_size"] == 2 and summary["steps"] == 2


def test_nproc_flag_rejects_bad_values(tmp_path, child_env, python):
    for bad, msg in (("0", "--nproc must be at least 1"),):
        res = subprocess.run(
            [python, "-m", "nacnet", "train", "--config", "cpu-stage1", "--nproc", bad, "--out", str(tmp_path / "x")],
            env=child_env,
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert res.returncode == 2 and msg in res.stderr, res.stderr[-2000:]
    env = dict(child_env, RANK="0")
    res = subprocess.run(
        [python, "-m", "nacnet", "train", "--config", "cpu-stage1", "--nproc", "2", "--out", str(tmp_path / "y")],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert res.returncode == 2 and "already runs under torchrun" in res.stderr, res.stderr[-2000:]
