"""``train.ema_decay``: the exponential moving average of the weights kept beside the model,
checked against the recursion recomputed in float64 from the raw weights of every step."""

from __future__ import annotations

import json

import pytest
import torch

from nacnet.config import resolve_config
from nacnet.pretrained import load_pretrained
from nacnet.training import checkpoint as ckpt
from nacnet.training import train


def _weights(path):
    return torch.load(path, weights_only=True)["state_dict"]


def test_ema_is_the_recursive_average_of_the_raw_weights(tmp_path, tiny_config):
    d, steps = 0.6, 6
    conf = resolve_config(tiny_config(steps=steps, val_every=1, snapshots=True, ema_decay=d))
    summary = train(conf, out_dir=tmp_path / "ema")
    run = tmp_path / "ema"
    # reference: e_1 = w_1, e_s = d e_(s-1) + (1 - d) w_s, in float64 from the raw snapshot of each step
    ref = None
    for s in range(1, steps + 1):
        w = {k: v.double() for k, v in _weights(run / "snapshots" / f"step-{s:07d}.pt").items()}
        ref = w if ref is None else {k: d * ref[k] + (1 - d) * w[k] for k in w}
        got = _weights(run / "snapshots" / "ema" / f"step-{s:07d}.pt")
        assert set(got) == set(ref)
        for k in ref:
            torch.testing.assert_close(got[k].double(), ref[k], rtol=1e-5, atol=1e-6)
    final = _weights(run / "ema.pt")
    for k in ref:
        torch.testing.assert_close(final[k].double(), ref[k], rtol=1e-5, atol=1e-6)
    assert summary["ema_weights"] == str(run / "ema.pt")
    # the average is a different model from the raw one, and it loads like any weights file
    raw = _weights(run / "weights.pt")
    assert any(not torch.equal(raw[k], final[k]) for k in raw)
    model = load_pretrained(run / "ema.pt")
    assert model.conf["dim"] == conf["model"]["dim"]
    # every validation scores both, under their own names
    vals = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    vals = [r for r in vals if r["type"] == "val"]
    assert len(vals) == steps and all("mAP@5" in r and "ema/mAP@5" in r for r in vals)
    # step 1: the average is the raw model itself, so both score the same
    assert vals[0]["ema/mAP@5"] == vals[0]["mAP@5"]


def test_ema_leaves_the_training_unchanged(tmp_path, tiny_config):
    train(resolve_config(tiny_config(steps=5)), out_dir=tmp_path / "plain")
    train(resolve_config(tiny_config(steps=5, ema_decay=0.9)), out_dir=tmp_path / "ema")
    a, b = _weights(tmp_path / "plain" / "weights.pt"), _weights(tmp_path / "ema" / "weights.pt")
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert not (tmp_path / "plain" / "ema.pt").exists() and (tmp_path / "ema" / "ema.pt").is_file()


def test_ema_resumes_exactly(tmp_path, tiny_config):
    conf = resolve_config(tiny_config(steps=10, checkpoint_every=3, ema_decay=0.8))
    train(conf, out_dir=tmp_path / "full")
    train(resolve_config(tiny_config(steps=7, checkpoint_every=3, ema_decay=0.8)), out_dir=tmp_path / "part")
    assert "ema" in ckpt.load_checkpoint(tmp_path / "part" / "last.pt")
    with pytest.raises(ValueError, match="train.ema_decay"):  # a different average is a different run
        train(
            resolve_config(tiny_config(steps=10, checkpoint_every=3, ema_decay=0.5)),
            out_dir=tmp_path / "part",
            resume=True,
        )
    summary = train(conf, out_dir=tmp_path / "part", resume=True)
    assert summary["start_step"] == 7
    a, b = _weights(tmp_path / "full" / "ema.pt"), _weights(tmp_path / "part" / "ema.pt")
    assert all(torch.equal(a[k], b[k]) for k in a)


@pytest.mark.parametrize("bad", [1.0, -0.1, 2, True, "0.9x"])
def test_bad_ema_decay_is_a_config_error(tiny_config, bad):
    with pytest.raises(ValueError, match="train.ema_decay"):
        resolve_config(tiny_config(ema_decay=bad))
