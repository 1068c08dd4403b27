"""Training faults: non-finite losses / batches skip the step; failed checkpoint writes keep the
previous checkpoint; in-process resume and stage-2 initialisation."""

from __future__ import annotations

import errno
import json

import numpy as np
import pytest
import torch

import nacnet
from nacnet.config import resolve_config
from nacnet.data.mix import MixSchedule
from nacnet.data.synthetic import SyntheticPairs
from nacnet.losses import NACNetLoss
from nacnet.models.nacnet import NACNet
from nacnet.training import checkpoint as ckpt
from nacnet.training import train
from nacnet.training.trainer import seed_everything


def _final_state(path):
    return torch.load(path, weights_only=True)["state_dict"]


def _init_state(conf):
    seed_everything(conf["seed"])  # the trainer builds its model right after seeding
    return NACNet(**conf["model"]).state_dict()


def test_nan_loss_skips_the_step_and_training_goes_on(tmp_path, tiny_config, monkeypatch):
    conf = resolve_config(tiny_config(steps=12))
    forward = NACNetLoss.forward
    calls = {"n": 0}
    bad = {2, 3, 7}  # 0-based step indices whose loss is made NaN / inf

    def patched(self, pred, batch):
        out = forward(self, pred, batch)
        i = calls["n"]
        calls["n"] += 1
        if i in bad:
            out["total"] = out["total"] * (float("nan") if i != 7 else float("inf"))
        return out

    monkeypatch.setattr(NACNetLoss, "forward", patched)
    summary = train(conf, out_dir=tmp_path / "run")
    assert summary["steps"] == 12 and summary["num_skipped"] == 3 and summary["skipped_steps"] == [2, 3, 7]
    final = _final_state(tmp_path / "run" / "weights.pt")
    assert all(torch.isfinite(v).all() for v in final.values())
    init = _init_state(conf)
    assert any(not torch.equal(final[k], init[k]) for k in init)  # the other steps trained
    rows = [json.loads(r) for r in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows if r["type"] == "skipped"] == [2, 3, 7]
    assert "optimizer step skipped" in (tmp_path / "run" / "train.log").read_text()
    assert ckpt.load_checkpoint(tmp_path / "run" / "last.pt")["num_skipped"] == 3


def test_all_steps_non_finite_leaves_the_weights_untouched(tmp_path, tiny_config, monkeypatch):
    conf = resolve_config(tiny_config(steps=4))
    forward = NACNetLoss.forward

    def patched(self, pred, batch):
        out = forward(self, pred, batch)
        out["total"] = out["total"] * float("nan")
        return out

    monkeypatch.setattr(NACNetLoss, "forward", patched)
    summary = train(conf, out_dir=tmp_path / "run")
    assert summary["num_skipped"] == 4
    final, init = ckpt.load_checkpoint(tmp_path / "run" / "last.pt")["model"], _init_state(conf)
    assert all(torch.equal(final[k], init[k]) for k in init)


def test_nan_batch_skips_the_step(tmp_path, tiny_config, monkeypatch):
    raw = tiny_config(steps=10, batch_size=4)
    conf = resolve_config(raw)
    getitem = SyntheticPairs.__getitem__
    poisoned = {5, 17}  # training items with NaN coordinates

    def patched(self, i):
        s = getitem(self, i)
        if self.seed == 11 and int(i) in poisoned:
            s["x"] = s["x"].clone()
            s["x"][:3] = float("nan")
            s["x_clean"] = s["x_clean"].clone()
            s["x_clean"][:3] = float("nan")
        return s

    monkeypatch.setattr(SyntheticPairs, "__getitem__", patched)
    summary = train(conf, out_dir=tmp_path / "run")
    # which steps hold a poisoned item follows from the schedule (one source: item = locate(k)[1])
    sched = MixSchedule([32], [1.0], seed=conf["seed"])
    expected = [b for b in range(10) if any(sched.locate(k)[1] in poisoned for k in range(4 * b, 4 * b + 4))]
    assert expected, "the schedule should reach a poisoned item in 10 steps"
    assert summary["skipped_steps"] == expected and summary["num_skipped"] == len(expected)
    final = _final_state(tmp_path / "run" / "weights.pt")
    assert all(torch.isfinite(v).all() for v in final.values())


def test_disk_full_during_checkpoint_keeps_the_previous_one(tmp_path, tiny_config, monkeypatch):
    conf = resolve_config(tiny_config(steps=12, checkpoint_every=5))
    conf["data"]["val"]["sources"] = {}
    write = ckpt._write
    state = {"writes": 0}

    def disk_full_after_first(obj, f):
        state["writes"] += 1
        if state["writes"] == 1:
            return write(obj, f)
        f.write(b"\x00" * 4096)  # part of the file made it to disk, then the disk is full
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(ckpt, "_write", disk_full_after_first)
    out = tmp_path / "run"
    with pytest.raises(OSError, match="No space left"):
        train(conf, out_dir=out)  # the periodic write at step 10 fails (logged), the final one raises
    assert state["writes"] == 3
    log = (out / "train.log").read_text()
    assert "step 10: writing" in log and "previous checkpoint is intact" in log
    good = ckpt.load_checkpoint(out / "last.pt")
    assert good["step"] == 5
    assert not list(out.glob(".*.tmp"))
    model = nacnet.load_pretrained(out / "last.pt", device="cpu")  # users can load it
    assert isinstance(model, NACNet)


def test_resume_in_process_matches_uninterrupted(tmp_path, tiny_config):
    conf = resolve_config(tiny_config(steps=12, checkpoint_every=4))
    train(conf, out_dir=tmp_path / "full")
    short = resolve_config(tiny_config(steps=8, checkpoint_every=4))
    train(short, out_dir=tmp_path / "part")
    with pytest.raises(ValueError, match="--resume"):
        train(conf, out_dir=tmp_path / "part")  # a run is there: no silent restart
    changed = resolve_config(tiny_config(steps=12, checkpoint_every=4, lr=0.5))
    with pytest.raises(ValueError, match="train.lr"):
        train(changed, out_dir=tmp_path / "part", resume=True)
    summary = train(conf, out_dir=tmp_path / "part", resume=True)
    assert summary["start_step"] == 8 and summary["steps"] == 12
    a, b = _final_state(tmp_path / "full" / "weights.pt"), _final_state(tmp_path / "part" / "weights.pt")
    assert all(torch.equal(a[k], b[k]) for k in a)
    # optimizer state too
    la, lb = ckpt.load_checkpoint(tmp_path / "full" / "last.pt"), ckpt.load_checkpoint(tmp_path / "part" / "last.pt")
    for sa, sb in zip(la["optimizer"]["state"].values(), lb["optimizer"]["state"].values()):
        assert torch.equal(sa["exp_avg"], sb["exp_avg"]) and torch.equal(sa["exp_avg_sq"], sb["exp_avg_sq"])


def test_stage2_starts_from_stage1_weights_with_a_fresh_optimizer(tmp_path, tiny_config):
    s1 = resolve_config(tiny_config(steps=6))
    train(s1, out_dir=tmp_path / "s1")
    raw = tiny_config(steps=1, init_from=str(tmp_path / "s1" / "last.pt"), lr=1e-3)
    raw["model"]["mute_noise"] = False
    raw["loss"] = {"blocks": "last", "noise": True}
    raw["data"]["train"]["clean_inliers"] = False
    s2 = resolve_config(raw)
    train(s2, out_dir=tmp_path / "s2")
    w1 = ckpt.load_checkpoint(tmp_path / "s1" / "last.pt")["model"]
    last2 = ckpt.load_checkpoint(tmp_path / "s2" / "last.pt")
    w2 = last2["model"]
    # one Adam step from a fresh optimizer moves every parameter by at most lr (m / sqrt(v) = +-1)
    moved = max(float((w2[k] - w1[k]).abs().max()) for k in w1)
    assert 0 < moved <= 1e-3 * (1 + 1e-3)
    assert all(int(st["step"]) == 1 for st in last2["optimizer"]["state"].values())
    assert last2["model_conf"]["mute_noise"] is False
    # a stage-1 model of another size cannot initialise this one
    bad = dict(raw, model={**raw["model"], "dim": 24})
    with pytest.raises(ValueError, match="dim"):
        train(resolve_config(bad), out_dir=tmp_path / "s2b")


def test_checkpoints_and_weights_load_with_load_pretrained(tmp_path, tiny_config):
    conf = resolve_config(tiny_config(steps=5, val_every=5))
    train(conf, out_dir=tmp_path / "run")
    x = torch.from_numpy(np.random.default_rng(0).normal(size=(1, 50, 4)).astype(np.float32))
    outs = []
    for name in ("last.pt", "best.pt", "weights.pt"):
        m = nacnet.load_pretrained(tmp_path / "run" / name, device="cpu")
        out = m({"x": x})
        outs.append(torch.cat([out["logits"].flatten(), out["E"].flatten(), out["x_denoised"].flatten()]))
    # weights.pt of a stage-1 (muted) model: same outputs without the mute flag (noise heads zeroed)
    assert m.conf["mute_noise"] is False
    assert torch.equal(outs[0], outs[1]) and torch.equal(outs[0], outs[2])
    assert (tmp_path / "run" / "config.yaml").is_file() and (tmp_path / "run" / "summary.json").is_file()


def test_resume_a_run_from_before_a_config_key_existed(tmp_path, tiny_config):
    """A run started by an older nacnet (its saved config lacks a key added since) resumes while
    the new key has its default; a non-default value is a config change and refused."""
    out = tmp_path / "run"
    train(resolve_config(tiny_config(steps=4, checkpoint_every=4)), out_dir=out)
    state = ckpt.load_checkpoint(out / "last.pt")
    del state["config"]["loss"]["weight_prob_mass"]  # as written before the key existed
    del state["config"]["model"]["side_info"]
    ckpt.atomic_save(state, out / "last.pt")
    raw = tiny_config(steps=6, checkpoint_every=4)
    raw["loss"]["weight_prob_mass"] = 1.0
    with pytest.raises(ValueError, match="weight_prob_mass"):
        train(resolve_config(raw), out_dir=out, resume=True)
    summary = train(resolve_config(tiny_config(steps=6, checkpoint_every=4)), out_dir=out, resume=True)
    assert summary["start_step"] == 4 and summary["steps"] == 6
