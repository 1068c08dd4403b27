"""Side-information models (``NACNet(side_info=["ratio", "mutual"])``) through the user-facing
paths: the API (validation, the missing-argument error, batch vs single, padding, subsampling),
weights files, ``nacnet estimate`` and ``nacnet demo``.

References: the model's own forward on normalized matches computed here with numpy
(``K^-1 [u, v, 1]``) and the side information passed by hand; the network is a set function,
so permuting the matches together with their ratios / flags must permute its outputs.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from helpers import scene_np, tiny_model

from nacnet import NACNet, load_pretrained, match_images
from nacnet.api import estimate_relative_pose, estimate_relative_pose_batch
from nacnet.cli import main
from nacnet.commands.demo import DEMO_DIR
from nacnet.pretrained import read_weights, save_weights

SIDE = ["ratio", "mutual"]
K = np.array([[800.0, 0.0, 320.0], [0.0, 780.0, 240.0], [0.0, 0.0, 1.0]])


def side_model(seed: int = 0, side_info=SIDE) -> NACNet:
    torch.manual_seed(seed)
    return NACNet(dim=16, num_res_blocks=1, num_nac_blocks=2, side_info=list(side_info)).eval()


@pytest.fixture(scope="module")
def smodel() -> NACNet:
    return side_model()


def pair(n: int = 120, seed: int = 0):
    """Pixel matches of a noisy synthetic scene, with random Lowe ratios and mutual flags."""
    rng = np.random.default_rng(seed)
    x, _, _, _ = scene_np(rng, n, noise=1e-3)
    k0 = x[:, :2] * [K[0, 0], K[1, 1]] + K[:2, 2]
    k1 = x[:, 2:] * [K[0, 0], K[1, 1]] + K[:2, 2]
    return k0, k1, rng.uniform(0.05, 1.0, n), rng.uniform(size=n) < 0.5


def reference_scores(model: NACNet, k0, k1, ratios, mutual) -> np.ndarray:
    """Inlier probabilities of the model's own forward on numpy-normalized matches."""
    Ki = np.linalg.inv(K)
    h0 = np.c_[k0, np.ones(len(k0))] @ Ki.T
    h1 = np.c_[k1, np.ones(len(k1))] @ Ki.T
    x = torch.tensor(np.c_[h0[:, :2], h1[:, :2]], dtype=torch.float32)[None]
    with torch.inference_mode():
        out = model(
            {"x": x, "ratios": torch.tensor(ratios, dtype=torch.float32)[None], "mutual": torch.tensor(mutual)[None]}
        )
    return 1.0 - out["prob_outlier"][0].numpy()


def test_api_passes_side_info_to_the_model(smodel):
    k0, k1, r, mu = pair()
    res = estimate_relative_pose(k0, k1, K, K, model=smodel, ratios=r, mutual=mu)
    np.testing.assert_allclose(res["scores"], reference_scores(smodel, k0, k1, r, mu), atol=1e-6)
    # the ratios are read: other ratios give other outputs
    other = estimate_relative_pose(k0, k1, K, K, model=smodel, ratios=np.sqrt(r), mutual=mu)
    assert np.abs(other["scores"] - res["scores"]).max() > 1e-3
    flipped = estimate_relative_pose(k0, k1, K, K, model=smodel, ratios=r, mutual=~mu)
    assert np.abs(flipped["scores"] - res["scores"]).max() > 1e-3
    # each ratio stays with its match: a permutation of the matches permutes the outputs
    p = np.random.default_rng(1).permutation(len(k0))
    perm = estimate_relative_pose(k0[p], k1[p], K, K, model=smodel, ratios=r[p], mutual=mu[p])
    np.testing.assert_allclose(perm["scores"], res["scores"][p], atol=1e-5)
    # torch tensors, lists and 0 / 1 flags are the same input
    same = estimate_relative_pose(
        k0, k1, K, K, model=smodel, ratios=torch.tensor(r).float(), mutual=mu.astype(np.int64).tolist()
    )
    np.testing.assert_allclose(same["scores"], res["scores"], atol=1e-6)


def test_missing_side_info_is_a_clear_error(smodel):
    k0, k1, r, mu = pair(30)
    with pytest.raises(ValueError, match=r"ratios= .*mutual= .*nacnet.match_images .*m\['ratios'\], m\['mutual'\]"):
        estimate_relative_pose(k0, k1, K, K, model=smodel)
    with pytest.raises(ValueError, match=r"needs mutual= .*match_images"):
        estimate_relative_pose(k0, k1, K, K, model=smodel, ratios=r)
    with pytest.raises(ValueError, match=r"needs ratios= .*match_images"):
        estimate_relative_pose_batch([k0], [k1], K, K, model=smodel, mutual=[mu])
    # also with too few matches to run the network: the call is wrong whatever N is
    with pytest.raises(ValueError, match="match_images"):
        estimate_relative_pose(k0[:3], k1[:3], K, K, model=smodel)
    # a model that reads only the flags needs only them
    only_mutual = side_model(side_info=["mutual"])
    assert estimate_relative_pose(k0, k1, K, K, model=only_mutual, mutual=mu)["num_matches"] == 30
    with pytest.raises(ValueError, match=r"needs mutual="):
        estimate_relative_pose(k0, k1, K, K, model=only_mutual, ratios=r)


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(ratios="r5"), r"ratios: expected \(30,\) Lowe ratios"),
        (dict(mutual="m5"), r"mutual: expected \(30,\) bool"),
        (dict(ratios="r2d"), r"ratios: expected \(30,\)"),
        (dict(ratios="nan"), "NaN or inf"),
        (dict(ratios="above"), r"above 1 .*d2 / d1"),
        (dict(ratios="negative"), "negative"),
        (dict(ratios="bool"), "expected real numbers"),
        (dict(mutual="two"), r"bool flags .*got 2"),
        (dict(mutual="text"), "bool flags"),
    ],
)
def test_bad_side_info(smodel, kw, match):
    k0, k1, r, mu = pair(30)
    bad = {
        "r5": r[:5],
        "m5": mu[:5],
        "r2d": r[:, None],
        "nan": np.where(np.arange(30) == 7, np.nan, r),
        "above": r + 1.0,
        "negative": -r,
        "bool": r > 0.5,
        "two": mu * 2,
        "text": np.array(["yes"] * 30),
    }
    args = {"ratios": r, "mutual": mu}
    args.update({k: bad[v] for k, v in kw.items()})
    with pytest.raises(ValueError, match=match):
        estimate_relative_pose(k0, k1, K, K, model=smodel, **args)
    # given side information is validated for a 4-channel model too (a wrong length is a bug)
    with pytest.raises(ValueError, match=match):
        estimate_relative_pose(k0, k1, K, K, model=tiny_model(), **args)


def test_ratio_bounds_policy(smodel):
    """0 (a duplicated descriptor) and 1 are valid; 1 + 1e-7 (rounding) is taken as 1."""
    k0, k1, r, mu = pair(40)
    r_edge = r.copy()
    r_edge[:3] = [0.0, 1.0, 1.0 + 1e-7]
    res = estimate_relative_pose(k0, k1, K, K, model=smodel, ratios=r_edge, mutual=mu)
    ref = r_edge.copy()
    ref[2] = 1.0
    np.testing.assert_allclose(res["scores"], reference_scores(smodel, k0, k1, ref, mu), atol=1e-6)
    with pytest.raises(ValueError, match="above 1"):
        estimate_relative_pose(k0, k1, K, K, model=smodel, ratios=np.where(np.arange(40) == 0, 1.001, r), mutual=mu)


def test_four_channel_model_ignores_side_info():
    model = tiny_model()
    k0, k1, r, mu = pair(80)
    a = estimate_relative_pose(k0, k1, K, K, model=model)
    b = estimate_relative_pose(k0, k1, K, K, model=model, ratios=r, mutual=mu)
    for key in ("scores", "confidence", "inliers", "kpts0_denoised"):
        assert np.array_equal(a[key], b[key]), key
    c = estimate_relative_pose_batch([k0], [k1], K, K, model=model, ratios=[r], mutual=[mu])[0]
    np.testing.assert_allclose(c["scores"], a["scores"], atol=1e-6)


def test_batch_agrees_with_single_calls(smodel):
    pairs = [pair(n, seed=s) for s, n in ((0, 120), (1, 45), (2, 5), (3, 77))]  # pair 2: too few to run
    singles = [estimate_relative_pose(k0, k1, K, K, model=smodel, ratios=r, mutual=mu) for k0, k1, r, mu in pairs]
    listed = estimate_relative_pose_batch(
        [p[0] for p in pairs],
        [p[1] for p in pairs],
        K,
        K,
        model=smodel,
        ratios=[p[2] for p in pairs],
        mutual=[p[3] for p in pairs],
    )
    # padded input: garbage (NaN ratios, True flags) at the padding must not matter
    B, N = len(pairs), 120
    P0, P1 = np.zeros((B, N, 2)), np.zeros((B, N, 2))
    R_, M_ = np.full((B, N), np.nan), np.ones((B, N), bool)
    mask = np.zeros((B, N), bool)
    for i, (k0, k1, r, mu) in enumerate(pairs):
        n = len(k0)
        P0[i, :n], P1[i, :n], R_[i, :n], M_[i, :n], mask[i, :n] = k0, k1, r, mu, True
    padded = estimate_relative_pose_batch(P0, P1, K, K, model=smodel, mask=mask, ratios=R_, mutual=M_)
    for i, (s, a, b) in enumerate(zip(singles, listed, padded)):
        n = len(pairs[i][0])
        assert a["success"] == s["success"] == b["success"] and a["reason"] == s["reason"]
        np.testing.assert_allclose(a["scores"], s["scores"], atol=1e-5)
        np.testing.assert_allclose(b["scores"][:n], s["scores"], atol=1e-5)
        assert not b["inliers"][n:].any()
    with pytest.raises(ValueError, match=r"pair 1: ratios: expected \(45,\)"):
        estimate_relative_pose_batch(
            [p[0] for p in pairs],
            [p[1] for p in pairs],
            K,
            K,
            model=smodel,
            ratios=[p[2][:10] if i == 1 else p[2] for i, p in enumerate(pairs)],
            mutual=[p[3] for p in pairs],
        )
    with pytest.raises(ValueError, match="a list of 4"):
        estimate_relative_pose_batch(
            [p[0] for p in pairs],
            [p[1] for p in pairs],
            K,
            K,
            model=smodel,
            ratios=[p[2] for p in pairs[:2]],
            mutual=[p[3] for p in pairs],
        )
    with pytest.raises(ValueError, match=r"pair 1, match 3"):
        R_bad = R_.copy()
        R_bad[1, 3] = 2.0
        estimate_relative_pose_batch(P0, P1, K, K, model=smodel, mask=mask, ratios=R_bad, mutual=M_)
    with pytest.raises(ValueError, match=r"ratios: expected \(B, N\)"):
        estimate_relative_pose_batch(P0, P1, K, K, model=smodel, mask=mask, ratios=R_[:, :10], mutual=M_)


def test_subsampled_pair_takes_the_side_info_of_its_subset(smodel):
    """Above max_matches the network runs on a seeded subset: its matches keep their own ratios
    (a permutation of the input permutes the subset's network outputs with it)."""
    k0, k1, r, mu = pair(150)
    with pytest.warns(UserWarning, match="max_matches"):
        res = estimate_relative_pose(k0, k1, K, K, model=smodel, ratios=r, mutual=mu, max_matches=60)
    seen = res["confidence"] > 0
    assert seen.sum() == 60
    # the network's outputs on the subset alone, from the model's own forward
    ref = reference_scores(smodel, k0[seen], k1[seen], r[seen], mu[seen])
    np.testing.assert_allclose(res["scores"][seen], ref, atol=1e-5)


def test_side_info_weights_file_round_trip(smodel, tmp_path):
    path = save_weights(smodel, tmp_path / "side.pt")
    assert read_weights(path)["model_conf"]["side_info"] == SIDE
    loaded = load_pretrained(path, "cpu").set_precision("fp32")  # (bf16 by default on AMX CPUs)
    assert loaded.conf["side_info"] == SIDE
    assert all(torch.equal(v, loaded.state_dict()[k]) for k, v in smodel.state_dict().items())
    k0, k1, r, mu = pair(60)
    a = estimate_relative_pose(k0, k1, K, K, model=smodel, ratios=r, mutual=mu)
    b = estimate_relative_pose(k0, k1, K, K, model=loaded, ratios=r, mutual=mu)
    assert np.array_equal(a["scores"], b["scores"])
    # a 4-channel file has no side_info key (as files written before side information existed) ...
    four = tiny_model()
    p4 = save_weights(four, tmp_path / "four.pt")
    assert "side_info" not in read_weights(p4)["model_conf"]
    # ... and such a file loads as a 4-channel model
    obj = torch.load(p4, weights_only=True)
    assert load_pretrained(p4, "cpu").conf["side_info"] == []
    # the side-information file's weights do not fit a 4-channel config: a clear error
    bad = read_weights(path)
    bad["model_conf"].pop("side_info")
    torch.save(bad, tmp_path / "mismatch.pt")
    with pytest.raises(ValueError, match="wrong shapes"):
        load_pretrained(tmp_path / "mismatch.pt", "cpu")
    assert obj["model_conf"] == {k: v for k, v in four.conf.items() if k != "side_info"}


DEMO0 = DEMO_DIR / "castle_0003.jpg"
DEMO1 = DEMO_DIR / "castle_0006.jpg"
DEMO_K = "919.8266667 921.8365625 506.5633333 335.4339502"


def test_cli_estimate_and_demo_with_a_side_info_model(smodel, tmp_path, capsys):
    w = save_weights(smodel, tmp_path / "side.pt")
    js = tmp_path / "r.json"
    rc = main(["estimate", str(DEMO0), str(DEMO1), "--weights", str(w), "--K0", DEMO_K, "--json", str(js)])
    out = capsys.readouterr()
    assert rc in (0, 1), out.err
    res = json.loads(js.read_text())
    # the CLI passed the matcher's ratios / flags: its scores are the API's with them
    m = match_images(DEMO0, DEMO1)
    Kd = np.array([[919.8266667, 0, 506.5633333], [0, 921.8365625, 335.4339502], [0, 0, 1]])
    loaded = load_pretrained(w)  # as the CLI loads it (device and precision defaults)
    ref = estimate_relative_pose(m["kpts0"], m["kpts1"], Kd, Kd, model=loaded, ratios=m["ratios"], mutual=m["mutual"])
    assert res["num_matches"] == len(m["kpts0"]) == ref["num_matches"]
    np.testing.assert_allclose(res["matches"]["scores"], ref["scores"], atol=2e-6)
    assert res["matches"]["inliers"] == ref["inliers"].tolist()
    rc = main(["demo", "--weights", str(w), "--out", str(tmp_path / "demo")])
    out = capsys.readouterr()
    assert rc == 0, out.err
    summary = json.loads((tmp_path / "demo" / "demo.json").read_text())
    assert summary["nacnet"]["num_inliers"] == ref["num_inliers"]
