import numpy as np
import pytest
import torch

from nacnet import NACNet
from nacnet.pretrained import list_pretrained, load_pretrained, read_weights, save_weights


def test_roundtrip_keeps_config_weights_and_meta(tmp_path):
    m = NACNet(dim=8, num_res_blocks=1, num_nac_blocks=2, mute_noise=True)
    p = save_weights(m, tmp_path / "w.pt", {"version": torch.__version__, "f": np.float32(2.5), "l": (1, "a")})
    m2 = load_pretrained(p, device="cpu")
    assert m2.conf == m.conf and m2.mute_noise  # a stage-1 model stays muted
    for (k, a), (_, b) in zip(m.state_dict().items(), m2.state_dict().items()):
        assert torch.equal(a, b), k
    assert m2.meta == {"version": str(torch.__version__), "f": 2.5, "l": [1, "a"]}
    assert not m2.training
    assert not list(tmp_path.glob("*.tmp"))


def test_meta_must_be_plain(tmp_path):
    with pytest.raises(ValueError, match="plain data"):
        save_weights(NACNet(dim=8, num_res_blocks=0), tmp_path / "w.pt", {"x": torch.zeros(1)})
    assert not (tmp_path / "w.pt").exists()


def test_shipped_weights_are_listed_and_load():
    names = list_pretrained()
    assert names, "the package ships default weights"
    obj = read_weights(names[0])
    assert obj["format"] == "nacnet-weights"
    model = load_pretrained(names[0], device="cpu")
    out = model({"x": torch.rand(1, 50, 4) - 0.5})
    assert torch.isfinite(out["E"]).all()


def test_average_weights_is_the_float64_mean_of_the_snapshots(tmp_path):
    from nacnet.pretrained import average_weights

    conf = dict(dim=16, num_res_blocks=1, num_nac_blocks=2, side_info=["ratio", "mutual"])
    models, paths = [], []
    for seed in range(3):
        torch.manual_seed(seed)
        m = NACNet(**conf)
        models.append(m)
        paths.append(save_weights(m, tmp_path / f"s{seed}.pt", {"step": seed}))
    out = average_weights(paths, tmp_path / "avg.pt", {"note": "test"})
    obj = read_weights(out)
    assert obj["meta"]["averaged_from"] == [str(p) for p in paths] and obj["meta"]["note"] == "test"
    for k, v in obj["state_dict"].items():
        ref = np.mean([m.state_dict()[k].double().numpy() for m in models], axis=0)
        np.testing.assert_allclose(v.double().numpy(), ref, rtol=1e-6, atol=1e-7)
    avg = load_pretrained(out, device="cpu")  # loads as a model
    assert avg.conf["dim"] == 16


def test_average_weights_refuses_mixed_architectures_and_single_files(tmp_path):
    from nacnet.pretrained import average_weights

    a = save_weights(NACNet(dim=16, num_res_blocks=1, num_nac_blocks=1), tmp_path / "a.pt")
    b = save_weights(NACNet(dim=8, num_res_blocks=1, num_nac_blocks=1), tmp_path / "b.pt")
    with pytest.raises(ValueError, match="model_conf"):
        average_weights([a, b], tmp_path / "o.pt")
    with pytest.raises(ValueError, match="at least 2"):
        average_weights([a], tmp_path / "o.pt")
    assert not (tmp_path / "o.pt").exists()
