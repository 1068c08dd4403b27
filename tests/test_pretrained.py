"""Weights files: save / load round trip, averaging, and the shipped weights (issue 27: every
shipped name loads and solves; the default's accuracy on the bundled pair against its true GT)."""

import numpy as np
import pytest
import torch

from nacnet import NACNet
from nacnet.api import estimate_relative_pose
from nacnet.pretrained import (
    DEFAULT_WEIGHTS,
    list_pretrained,
    load_pretrained,
    read_weights,
    resolve_weights,
    save_weights,
)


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


# The shipped default on the bundled demo pair (nacnet/assets/demo, Strecha castle-P30, true GT):
# measured 0.100 deg rotation / 0.087 deg translation error with the default refinement (the
# paper's linear pose: 0.475 / 2.365; nacnet-cpu-v5, AMD EPYC, torch 2.16 CPU; `nacnet demo`
# prints both). The bound is 2x the measurement.
DEMO_MEASURED_DEG = (0.100, 0.087)
DEMO_FACTOR = 2.0
DEMO_BOUND_DEG = tuple(DEMO_FACTOR * v for v in DEMO_MEASURED_DEG)


def test_default_is_the_newest_shipped_name():
    names = list_pretrained()
    assert names == [f"nacnet-cpu-v{i}" for i in range(1, 6)], names
    assert DEFAULT_WEIGHTS == "nacnet-cpu-v5"
    assert resolve_weights(None) == resolve_weights(DEFAULT_WEIGHTS)


# Pose error (rotation, translation; deg) of each shipped name on the scene of the test below,
# measured (AMD EPYC, torch 2.16 CPU); the bound is 3x. A random-init model of the same size fails
# this scene ("only 0 predicted inlier(s)" / "E does not fit its own inliers", seeds 0-2).
SHIPPED_MEASURED_DEG = {
    "nacnet-cpu-v1": (2.61, 14.09),
    "nacnet-cpu-v2": (0.084, 0.746),
    "nacnet-cpu-v3": (0.050, 0.107),
    "nacnet-cpu-v4": (0.025, 0.094),
    "nacnet-cpu-v5": (0.012, 0.088),
}
SHIPPED_FACTOR = 3.0


@pytest.mark.parametrize("name", sorted(SHIPPED_MEASURED_DEG))
def test_every_shipped_name_loads_and_solves_a_synthetic_scene(name):
    """Each shipped file loads by name with its stored config and tensors, and finds the pose of a
    synthetic scene (numpy: 300 noise-free inliers, 200 uniform outliers with worse Lowe ratios
    and no mutual flag): scrambled weights or a config that does not fit them fail here."""
    from helpers import pose_errors_deg_np, scene_np

    obj = read_weights(name)
    assert obj["format"] == "nacnet-weights"
    model = load_pretrained(name, device="cpu")
    assert model.conf["dim"] == obj["model_conf"]["dim"] == 128 and not model.training
    sd = model.state_dict()
    assert set(sd) == set(obj["state_dict"]) and all(torch.equal(sd[k], obj["state_dict"][k]) for k in sd)
    x, R, t, _ = scene_np(np.random.default_rng(3), n=300, max_deg=20.0)
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    out = np.random.default_rng(9).uniform(0, 640, (200, 4))
    out[:, 1::2] *= 0.75
    k0 = np.vstack([x[:, :2] * 500 + K[:2, 2], out[:, :2]])
    k1 = np.vstack([x[:, 2:] * 500 + K[:2, 2], out[:, 2:]])
    ratios = np.r_[np.full(300, 0.5), np.full(200, 0.95)]
    mutual = np.r_[np.ones(300, bool), np.zeros(200, bool)]
    res = estimate_relative_pose(k0, k1, K, K, model=model, ratios=ratios, mutual=mutual)
    assert res["success"], res["reason"]
    eR, et = pose_errors_deg_np(res["R"], res["t"], R, t)
    bR, bt = (SHIPPED_FACTOR * v for v in SHIPPED_MEASURED_DEG[name])
    assert eR < bR and et < bt, (name, eR, et)


@pytest.fixture(scope="module")
def readme_result():
    """The README's "Python API" path with the default weights on the bundled pair."""
    from helpers import demo_ground_truth

    import nacnet

    gt = demo_ground_truth()
    model = nacnet.load_pretrained()
    m = nacnet.match_images(gt["img0"], gt["img1"])
    res = nacnet.estimate_relative_pose(
        m["kpts0"], m["kpts1"], gt["K0"], gt["K1"], model=model, ratios=m["ratios"], mutual=m["mutual"]
    )
    return res, gt, model


def test_readme_path_with_the_default_weights_on_the_demo_pair(readme_result):
    from helpers import pose_errors_deg_np

    res, gt, model = readme_result
    assert model.meta["name"] == DEFAULT_WEIGHTS
    assert res["success"] and res["reason"] == "", res["reason"]
    assert res["num_matches"] == 2000 and 0 < res["num_inliers"] < 2000
    assert np.isclose(np.linalg.norm(res["t"]), 1.0) and np.allclose(res["R"] @ res["R"].T, np.eye(3), atol=1e-9)
    eR, et = pose_errors_deg_np(res["R"], res["t"], gt["R"], gt["t"])
    print(f"default weights on the demo pair: rotation {eR:.3f} deg, translation {et:.3f} deg")
    assert eR < DEMO_BOUND_DEG[0] and et < DEMO_BOUND_DEG[1], (eR, et, DEMO_BOUND_DEG)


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
