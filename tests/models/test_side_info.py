"""Side-information channels (beyond the paper): the Lowe ratio and the mutual-NN flag as extra
inputs of every block's input set layer, and warm starts from a 4-channel model."""

import pytest
import torch

from nacnet import NACNet
from nacnet.pretrained import save_weights
from nacnet.training.trainer import _init_from

SMALL = dict(dim=32, num_res_blocks=1, num_nac_blocks=2)


def _data(B, N, seed=0):
    g = torch.Generator().manual_seed(seed)
    return {
        "x": torch.rand(B, N, 4, generator=g) - 0.5,
        "ratios": torch.rand(B, N, generator=g) * 0.9 + 0.1,
        "mutual": torch.rand(B, N, generator=g) < 0.5,
    }


def test_side_info_changes_the_input_width_only():
    plain = NACNet(**SMALL)
    side = NACNet(**SMALL, side_info=["ratio", "mutual"])
    # two more input columns in A and B of each block's input set layer, nothing else
    assert side.num_parameters() - plain.num_parameters() == SMALL["num_nac_blocks"] * 2 * 2 * SMALL["dim"]
    assert side.blocks[0].noise_head[-1].out_features == 4  # coordinates only are denoised


def test_side_info_is_read_and_used():
    torch.manual_seed(0)
    model = NACNet(**SMALL, side_info=["ratio", "mutual"]).eval()
    d = _data(2, 60)
    with torch.no_grad():
        a = model(d)["logits"]
        b = model({**d, "ratios": d["ratios"].flip(-1)})["logits"]
    assert not torch.allclose(a, b)
    with pytest.raises(ValueError, match="ratios"):
        model({"x": d["x"]})
    with pytest.raises(ValueError, match="shape"):
        model({**d, "mutual": d["mutual"][:, :10]})
    with pytest.raises(ValueError, match="non-finite"):
        model({**d, "ratios": torch.full((2, 60), float("nan"))})


@pytest.mark.parametrize("bad", [["ratio", "ratio"], ["descriptor"], "ratio"])
def test_bad_side_info_names(bad):
    with pytest.raises(ValueError, match="side_info"):
        NACNet(**SMALL, side_info=bad)


def test_side_info_padding_does_not_change_a_pair():
    torch.manual_seed(1)
    model = NACNet(**SMALL, side_info=["ratio", "mutual"]).eval()
    d0, d1 = _data(1, 40, seed=3), _data(1, 25, seed=4)
    batch = {
        "x": torch.full((2, 40, 4), 7.0),
        "ratios": torch.full((2, 40), 5.0),
        "mutual": torch.ones(2, 40, dtype=torch.bool),
        "mask": torch.zeros(2, 40, dtype=torch.bool),
    }
    for i, (d, n) in enumerate(((d0, 40), (d1, 25))):
        for k in ("x", "ratios", "mutual"):
            batch[k][i, :n] = d[k][0]
        batch["mask"][i, :n] = True
    with torch.no_grad():
        out = model(batch)
        single = model(d1)
    torch.testing.assert_close(out["confidence"][1, :25], single["confidence"][0], atol=2e-5, rtol=1e-4)


def test_warm_start_from_a_four_channel_model_is_the_same_function(tmp_path):
    torch.manual_seed(2)
    src = NACNet(**SMALL).eval()
    path = save_weights(src, tmp_path / "src.pt")
    dst = NACNet(**SMALL, side_info=["ratio", "mutual"]).eval()
    _init_from(dst, str(path))
    d = _data(2, 50, seed=5)
    with torch.no_grad():
        a, b = src({"x": d["x"]}), dst(d)
    for k in ("logits", "weight_logits", "x_denoised"):
        torch.testing.assert_close(a[k], b[k], atol=0, rtol=0)
    # the new columns start at zero, the old ones are the source's
    w = dst.blocks[0].input_layer.A.weight
    assert (w[:, 4:] == 0).all() and torch.equal(w[:, :4], src.blocks[0].input_layer.A.weight)
    # the other way round (dropping channels) is refused
    path2 = save_weights(dst, tmp_path / "side.pt")
    with pytest.raises(ValueError, match="side_info"):
        _init_from(NACNet(**SMALL, side_info=["mutual"]), str(path2))
