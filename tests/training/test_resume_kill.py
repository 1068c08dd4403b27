"""A training process killed with SIGKILL mid-run and resumed ends with the same weights as an
uninterrupted run."""

from __future__ import annotations

import os
import signal
import subprocess
import time

import torch

from nacnet.config import load_config
from nacnet.training import checkpoint as ckpt
from nacnet.training import train


def test_sigkill_and_resume_gives_the_same_weights(tmp_path, tiny_config, write_yaml, child_env, python):
    raw = tiny_config(steps=32, batch_size=4, checkpoint_every=8)
    # uncached synthetic pairs: each step generates its pairs, so a step takes long enough for
    # the kill to land mid-run
    raw["data"]["train"]["sources"]["syn"]["cache"] = False
    raw["data"]["val"]["sources"] = {}
    cfg = write_yaml(tmp_path / "tiny.yaml", raw)
    killed = tmp_path / "killed"

    proc = subprocess.Popen(
        [python, "-m", "nacnet", "train", "--config", str(cfg), "--out", str(killed)],
        env=child_env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    try:
        deadline = time.time() + 120
        while not (killed / "last.pt").exists():
            assert proc.poll() is None, f"trainer exited early: {proc.stderr.read().decode()[-2000:]}"
            assert time.time() < deadline, "no checkpoint appeared"
            time.sleep(0.01)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == -signal.SIGKILL
    assert not (killed / "summary.json").exists()  # it really died before the end
    step_at_kill = ckpt.load_checkpoint(killed / "last.pt")["step"]
    assert 0 < step_at_kill < 32

    conf = load_config(cfg)
    resumed = train(conf, out_dir=killed, resume=True)
    assert resumed["start_step"] == step_at_kill and resumed["steps"] == 32
    ref = train(conf, out_dir=tmp_path / "uninterrupted")
    assert ref["start_step"] == 0

    a = torch.load(killed / "weights.pt", weights_only=True)["state_dict"]
    b = torch.load(tmp_path / "uninterrupted" / "weights.pt", weights_only=True)["state_dict"]
    max_diff = max(float((a[k] - b[k]).abs().max()) for k in a)
    print(f"kill at step {step_at_kill}/32: max |w_resumed - w_uninterrupted| = {max_diff:.3g}")
    assert all(torch.allclose(a[k], b[k], rtol=1e-6, atol=1e-7) for k in a)
    assert not list(killed.glob(".*.tmp"))
