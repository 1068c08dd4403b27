"""A side-information model trains on samples that carry Lowe ratios / mutual flags (synthetic
ones here), warm-started from a 4-channel run, and validated-step snapshots load as weights."""

import torch

from nacnet.config import resolve_config
from nacnet.pretrained import load_pretrained
from nacnet.training.trainer import train


def test_side_info_run_from_a_four_channel_run_with_snapshots(tmp_path, tiny_config):
    base = train(resolve_config(tiny_config(steps=6)), tmp_path / "plain")
    raw = tiny_config(steps=8, val_every=4, snapshots=True, init_from=base["weights"])
    raw["model"]["side_info"] = ["ratio", "mutual"]
    out = train(resolve_config(raw), tmp_path / "side")
    assert out["num_skipped"] == 0
    snaps = sorted((tmp_path / "side" / "snapshots").glob("step-*.pt"))
    assert [p.name for p in snaps] == ["step-0000004.pt", "step-0000008.pt"]
    m = load_pretrained(snaps[-1], device="cpu")
    assert m.conf["side_info"] == ["ratio", "mutual"] and m.meta["step"] == 8
    # the input layers learned to read the new channels (they started at zero)
    assert m.blocks[0].input_layer.A.weight[:, 4:].abs().max() > 0
    final = load_pretrained(out["weights"], device="cpu")
    for k, v in final.state_dict().items():
        torch.testing.assert_close(v, m.state_dict()[k], rtol=0, atol=0)
