"""nacnet.api, the contract: documented keys and types, correctness on synthetic scenes with a
known pose, dtype conversion, batched == single, large N, and load_pretrained errors.

One home per case (issue 27): the hostile inputs of issue 6 (bad arrays, bad K, degenerate
scenes, noise) are the checklist of ``test_hostile_inputs.py``; the exact text of every failure
reason and warning is ``test_api_reasons.py``.

References are independent of the code under test: the synthetic ground truth (numpy), the
lineage's protocol module, and hand-built inputs. The "all-inlier" model is a random NACNet
whose outlier logit is forced very negative and whose noise head is muted: on noise-free
matches its weighted eight-point is exact for any positive weights, so the returned pose must
equal the ground truth.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import K_A, K_B, scene, tiny_model

from nacnet.api import (
    RESULT_KEYS,
    estimate_from_normalized,
    estimate_relative_pose,
    estimate_relative_pose_batch,
)
from nacnet.eval.protocol import pose_from_prediction
from nacnet.geometry import pose_errors
from nacnet.pretrained import FORMAT, load_pretrained, save_weights

REPO = Path(__file__).resolve().parents[1]


def errors(res, R, t) -> tuple[float, float]:
    eR, et = pose_errors(torch.tensor(res["R"]), torch.tensor(res["t"]), torch.tensor(R), torch.tensor(t))
    return float(eR), float(et)


# ----------------------------------------------------------------------------------------------
# keys, types, correctness


def test_keys_types_and_pose(oracle):
    k0, k1, R, t = scene(300)
    res = estimate_relative_pose(k0, k1, K_A, K_B, model=oracle)
    assert set(res) == set(RESULT_KEYS)
    n = len(k0)
    assert res["success"] is True and res["reason"] == "" and res["warning"] == ""
    for k in ("E", "R"):
        assert isinstance(res[k], np.ndarray) and res[k].shape == (3, 3) and res[k].dtype == np.float64
    assert res["t"].shape == (3,) and res["t"].dtype == np.float64
    assert res["inliers"].shape == (n,) and res["inliers"].dtype == bool
    for k in ("scores", "confidence"):
        assert res[k].shape == (n,) and res[k].dtype == np.float32
    for k in ("kpts0_denoised", "kpts1_denoised"):
        assert res[k].shape == (n, 2) and res[k].dtype == np.float32
    for k in ("num_matches", "num_inliers", "num_cheirality"):
        assert isinstance(res[k], int)
    assert res["num_matches"] == n and res["num_inliers"] == n == int(res["inliers"].sum())
    assert ((res["scores"] >= 0) & (res["scores"] <= 1)).all()
    assert np.isclose(res["confidence"].sum(), 1.0, atol=1e-5)
    # convention X1 = R X0 + t, |t| = 1; E = [t]x R (unit norm)
    eR, et = errors(res, R, t)
    assert eR < 1e-3 and et < 1e-3
    assert np.isclose(np.linalg.norm(res["t"]), 1.0)
    tx = np.array([[0, -res["t"][2], res["t"][1]], [res["t"][2], 0, -res["t"][0]], [-res["t"][1], res["t"][0], 0]])
    E = tx @ res["R"]
    assert np.allclose(res["E"], E / np.linalg.norm(E), atol=1e-9)
    # epipolar constraint on normalized points, and the muted noise head: denoised == input (pixels)
    h0 = np.linalg.solve(K_A, np.column_stack([k0, np.ones(n)]).T).T
    h1 = np.linalg.solve(K_B, np.column_stack([k1, np.ones(n)]).T).T
    assert np.abs(np.einsum("ij,jk,ik->i", h1, res["E"], h0)).max() < 1e-5
    assert np.abs(res["kpts0_denoised"] - k0).max() < 1e-3 and np.abs(res["kpts1_denoised"] - k1).max() < 1e-3


def test_denoised_pixels_follow_the_network(model):
    """Denoised pixels are K applied to the network's x_denoised (independent: K by hand)."""
    k0, k1, _, _ = scene(120, seed=3, noise_px=1.0)
    res = estimate_relative_pose(k0, k1, K_A, K_B, model=model)
    h0 = np.linalg.solve(K_A, np.column_stack([k0, np.ones(len(k0))]).T).T[:, :2]
    h1 = np.linalg.solve(K_B, np.column_stack([k1, np.ones(len(k1))]).T).T[:, :2]
    x = torch.tensor(np.concatenate([h0, h1], 1), dtype=torch.float32)[None]
    with torch.no_grad():
        xd = model({"x": x})["x_denoised"][0].double().numpy()
    exp0 = xd[:, :2] * [K_A[0, 0], K_A[1, 1]] + [K_A[0, 2], K_A[1, 2]]
    exp1 = xd[:, 2:] * [K_B[0, 0], K_B[1, 1]] + [K_B[0, 2], K_B[1, 2]]
    assert np.abs(res["kpts0_denoised"] - exp0).max() < 1e-3
    assert np.abs(res["kpts1_denoised"] - exp1).max() < 1e-3
    with torch.no_grad():
        p_in = 1.0 - model({"x": x})["prob_outlier"][0].numpy()
    assert np.allclose(res["scores"], p_in, atol=1e-6)
    assert np.array_equal(res["inliers"], p_in > 0.5)


def test_core_without_checks_is_the_protocol(model):
    """checks=False: exactly the lineage's protocol (model forward + pose_from_prediction)."""
    k0, k1, _, _ = scene(150, seed=4, noise_px=0.5)
    h0 = np.linalg.solve(K_A, np.column_stack([k0, np.ones(len(k0))]).T).T[:, :2]
    h1 = np.linalg.solve(K_B, np.column_stack([k1, np.ones(len(k1))]).T).T[:, :2]
    x = torch.tensor(np.concatenate([h0, h1], 1))[None]
    core = estimate_from_normalized(x, model, checks=False, refine=False)  # the paper's raw output
    with torch.no_grad():
        pred = model({"x": x.float()})
    ref = pose_from_prediction(pred["E"].double(), x, pred["prob_outlier"] < 0.5)
    assert bool(core["success"][0]) == bool(ref["success"][0])
    assert torch.equal(core["inliers"], pred["prob_outlier"] < 0.5)
    if bool(ref["success"][0]):
        assert torch.allclose(core["R"], ref["R"], atol=1e-6)


def test_torch_and_list_inputs_match_numpy(model):
    k0, k1, _, _ = scene(100, seed=5, noise_px=0.5)
    ref = estimate_relative_pose(k0, k1, K_A, K_B, model=model)
    for a, b, KA, KB in (
        (
            torch.tensor(k0, dtype=torch.float32),
            torch.tensor(k1, dtype=torch.float32),
            torch.tensor(K_A),
            torch.tensor(K_B),
        ),
        (k0.tolist(), k1.tolist(), K_A.tolist(), K_B.tolist()),
    ):
        got = estimate_relative_pose(a, b, KA, KB, model=model)
        assert np.allclose(got["scores"], ref["scores"], atol=1e-4)
        assert got["success"] == ref["success"]


# float16 keypoints on the scene below (seed 6), measured with the default refined pose (refined on
# the 10 % most confident matches, nacnet.refine): rotation 0.0305, translation 0.167 deg (the
# paper's linear pose: 0.011 / 0.104; float16 rounding, 0.1-0.25 px at these coordinates).
# Bound: 1.5x the measurement.
FLOAT16_MEASURED_DEG = (0.0305, 0.167)
FACTOR = 1.5


def _same_result(got: dict, ref: dict) -> None:
    """Equal to the float64 reference of the same values (the conversion keeps the values)."""
    assert got["success"] == ref["success"] and got["reason"] == ref["reason"]
    assert got["num_inliers"] == ref["num_inliers"]
    assert np.allclose(got["scores"], ref["scores"], atol=1e-6)
    assert np.allclose(got["kpts0_denoised"], ref["kpts0_denoised"], atol=1e-4)
    if ref["success"]:
        assert np.allclose(got["R"], ref["R"], atol=1e-9) and np.allclose(got["t"], ref["t"], atol=1e-9)


def test_int_and_float16_are_converted(oracle):
    """Integer keypoints are pixel centres (value kept, converted to float64); float16 and
    bfloat16 are widened; the pose of float16 keypoints is within float16 rounding."""
    k0, k1, R, t = scene(200, seed=6)
    a, b = np.round(k0), np.round(k1)
    r_ref = estimate_relative_pose(a, b, K_A, K_B, model=oracle)
    assert r_ref["success"]
    _same_result(estimate_relative_pose(a.astype(np.int32), b.astype(np.int64), K_A, K_B, model=oracle), r_ref)
    # unsigned, 8-bit (values that fit), extended precision: the same values, the same result
    small0, small1 = np.clip(a, 0, 120), np.clip(b, 0, 120)
    ref_small = estimate_relative_pose(small0, small1, K_A, K_B, model=oracle)
    for dt in (np.uint16, np.uint8, np.int8, np.longdouble):
        _same_result(estimate_relative_pose(small0.astype(dt), small1.astype(dt), K_A, K_B, model=oracle), ref_small)
    h0, h1 = k0.astype(np.float16), k1.astype(np.float16)
    r16 = estimate_relative_pose(h0, h1, K_A, K_B, model=oracle)
    _same_result(r16, estimate_relative_pose(h0.astype(np.float64), h1.astype(np.float64), K_A, K_B, model=oracle))
    _same_result(estimate_relative_pose(torch.tensor(h0), torch.tensor(h1), K_A, K_B, model=oracle), r16)
    bf = (torch.tensor(k0).bfloat16(), torch.tensor(k1).bfloat16())
    _same_result(
        estimate_relative_pose(*bf, K_A, K_B, model=oracle),
        estimate_relative_pose(bf[0].double(), bf[1].double(), K_A, K_B, model=oracle),
    )
    eR, et = errors(r16, R, t)
    assert eR < FACTOR * FLOAT16_MEASURED_DEG[0] and et < FACTOR * FLOAT16_MEASURED_DEG[1], (eR, et)


# ----------------------------------------------------------------------------------------------
# batched == single


@pytest.mark.parametrize("chunk", [None, 150])
def test_batch_list_equals_single(model, oracle, monkeypatch, chunk):
    if chunk is not None:  # CPU chunking over pairs (each chunk trimmed to its own last column)
        import nacnet.api as api

        monkeypatch.setattr(api, "CPU_CHUNK_MATCHES", chunk)
    pairs = [scene(n, seed=s, noise_px=0.5) for n, s in ((80, 10), (200, 11), (150, 12))]
    pairs.append((pairs[0][0][:5], pairs[0][1][:5], None, None))  # too few matches in the batch
    singles = [estimate_relative_pose(k0, k1, K_A, K_B, model=model) for k0, k1, _, _ in pairs]
    batch = estimate_relative_pose_batch([p[0] for p in pairs], [p[1] for p in pairs], K_A, K_B, model=model)
    assert len(batch) == len(pairs)
    for s, b in zip(singles, batch):
        assert set(b) == set(RESULT_KEYS)
        assert b["scores"].shape == s["scores"].shape
        assert np.allclose(b["scores"], s["scores"], atol=1e-5)
        assert np.allclose(b["kpts0_denoised"], s["kpts0_denoised"], atol=1e-3)
        assert b["success"] == s["success"] and b["num_inliers"] == s["num_inliers"]
        if s["success"]:
            assert np.allclose(b["R"], s["R"], atol=1e-5)
    assert not batch[-1]["success"] and "only 5 match" in batch[-1]["reason"]


def test_batch_padded_with_mask_and_per_pair_K(oracle):
    pairs = [scene(n, seed=s) for n, s in ((60, 20), (90, 21))]
    N = 90
    k0 = np.zeros((2, N, 2))
    k1 = np.zeros((2, N, 2))
    mask = np.zeros((2, N), bool)
    for i, (a, b, _, _) in enumerate(pairs):
        k0[i, : len(a)], k1[i, : len(b)], mask[i, : len(a)] = a, b, True
    k0[0, 60:] = np.nan  # padding may hold anything
    Ks = np.stack([K_A, K_A])
    res = estimate_relative_pose_batch(
        torch.tensor(k0), torch.tensor(k1), Ks, [K_B, K_B], model=oracle, mask=torch.tensor(mask)
    )
    for r, (_, _, R, t) in zip(res, pairs):
        assert r["success"] and max(errors(r, R, t)) < 1e-3
        assert r["inliers"].shape == (N,)
    assert not res[0]["inliers"][60:].any() and (res[0]["scores"][60:] == 0).all()
    assert res[0]["num_matches"] == 60


def test_batch_errors(model):
    k0, k1, _, _ = scene(50)
    with pytest.raises(ValueError, match="pair 1"):
        estimate_relative_pose_batch([k0, k0[:, :1]], [k1, k1], K_A, K_A, model=model)
    with pytest.raises(ValueError, match="list of 2"):
        estimate_relative_pose_batch([k0, k0], [k1], K_A, K_A, model=model)
    with pytest.raises(ValueError, match="3 matrices for 2 pairs"):
        estimate_relative_pose_batch([k0, k0], [k1, k1], [K_A] * 3, K_A, model=model)
    with pytest.raises(ValueError, match="NaN or inf at real matches"):
        bad = np.stack([k0, k0]).copy()
        bad[1, 3, 0] = np.inf
        estimate_relative_pose_batch(bad, np.stack([k1, k1]), K_A, K_A, model=model)
    assert estimate_relative_pose_batch([], [], K_A, K_A, model=model) == []


def test_cuda(cuda_device):
    m = tiny_model(all_inlier=True).to(cuda_device)
    k0, k1, R, t = scene(200)
    res = estimate_relative_pose(torch.tensor(k0, device=cuda_device), k1, K_A, K_B, model=m)
    assert res["success"] and max(errors(res, R, t)) < 1e-3


# ----------------------------------------------------------------------------------------------
# large N


def _sampson_np(E: np.ndarray, k0: np.ndarray, k1: np.ndarray) -> np.ndarray:
    h0 = np.linalg.solve(K_A, np.column_stack([k0, np.ones(len(k0))]).T).T
    h1 = np.linalg.solve(K_B, np.column_stack([k1, np.ones(len(k1))]).T).T
    l1, l0 = h0 @ E.T, h1 @ E
    r = np.einsum("ij,ij->i", h1, l1)
    return np.abs(r) / np.sqrt(l1[:, 0] ** 2 + l1[:, 1] ** 2 + l0[:, 0] ** 2 + l0[:, 1] ** 2)


def test_subsampling_clean_scene(oracle):
    k0, k1, R, t = scene(3000, seed=15)
    with pytest.warns(UserWarning, match="max_matches=500"):
        res = estimate_relative_pose(k0, k1, K_A, K_B, model=oracle, max_matches=500, seed=3)
    assert res["success"] and max(errors(res, R, t)) < 1e-3
    assert res["inliers"].shape == (3000,) and (res["confidence"] > 0).sum() == 500
    assert "random subset of 500 of the 3000" in res["warning"]
    assert res["inliers"].all() and res["num_inliers"] == 3000  # non-sampled: Sampson distance ~ 0
    assert np.abs(res["kpts0_denoised"] - k0).max() < 1e-2


def test_subsampling_scores_and_determinism(oracle):
    k0, k1, _, _ = scene(3000, seed=16, noise_px=1.0)
    rng = np.random.default_rng(16)
    a = np.concatenate([k0, rng.uniform(0, 640, (1000, 2))])
    b = np.concatenate([k1, rng.uniform(0, 480, (1000, 2))])
    with pytest.warns(UserWarning, match="max_matches=500"):
        res = estimate_relative_pose(a, b, K_A, K_B, model=oracle, max_matches=500, seed=3)
    sampled = res["confidence"] > 0
    assert sampled.sum() == 500
    # non-sampled matches: score = 1 / (1 + d^2 / tau^2), d = Sampson distance to the network's E (numpy)
    tau = oracle.conf["noise_scale"]
    d = _sampson_np(res["E_raw"], a, b)
    exp = 1.0 / (1.0 + (d / tau) ** 2)
    assert np.allclose(res["scores"][~sampled], exp[~sampled], atol=1e-5)
    assert np.array_equal(res["inliers"][~sampled], d[~sampled] < tau)
    assert (res["scores"][sampled] > 0.99).all()  # the oracle's own scores where it ran
    with pytest.warns(UserWarning):
        again = estimate_relative_pose(a, b, K_A, K_B, model=oracle, max_matches=500, seed=3)
        other = estimate_relative_pose(a, b, K_A, K_B, model=oracle, max_matches=500, seed=4)
        batch = estimate_relative_pose_batch(
            [a[:100], a], [b[:100], b], K_A, K_B, model=oracle, max_matches=500, seed=3
        )
    assert np.array_equal(again["confidence"] > 0, sampled)
    assert not np.array_equal(other["confidence"] > 0, sampled)
    assert np.array_equal(batch[1]["confidence"] > 0, sampled)  # a pair's subset ignores its batch
    assert np.allclose(batch[1]["scores"], res["scores"], atol=1e-5)


# ----------------------------------------------------------------------------------------------
# model=None and load_pretrained


def test_model_none_without_shipped_weights(monkeypatch, tmp_path):
    import nacnet.inference.models as api  # the model cache (was nacnet.api._MODEL_CACHE)
    import nacnet.pretrained as pretrained

    monkeypatch.setattr(pretrained, "WEIGHTS_DIR", tmp_path)
    monkeypatch.setattr(api, "_MODEL_CACHE", {})
    k0, k1, _, _ = scene(20)
    with pytest.raises(
        FileNotFoundError, match=f"shipped weights '{pretrained.DEFAULT_WEIGHTS}'.*not installed.*load_pretrained"
    ):
        estimate_relative_pose(k0, k1, K_A, K_B)


def test_model_none_loads_shipped_weights_once(monkeypatch, tmp_path):
    import nacnet.inference.models as api  # the model cache (was nacnet.api._MODEL_CACHE)
    import nacnet.pretrained as pretrained

    save_weights(tiny_model(all_inlier=False), tmp_path / f"{pretrained.DEFAULT_WEIGHTS}.pt")
    monkeypatch.setattr(pretrained, "WEIGHTS_DIR", tmp_path)
    monkeypatch.setattr(api, "_MODEL_CACHE", {})
    k0, k1, _, _ = scene(50)
    r = estimate_relative_pose(k0, k1, K_A, K_B, device="cpu")
    assert set(r) == set(RESULT_KEYS)
    assert list(api._MODEL_CACHE) == ["cpu"]
    first = api._MODEL_CACHE["cpu"]
    estimate_relative_pose(k0, k1, K_A, K_B, device="cpu")
    assert api._MODEL_CACHE["cpu"] is first


def test_load_pretrained_roundtrip(tmp_path):
    m = tiny_model(seed=1)
    p = save_weights(m, tmp_path / "w-v1.pt", meta={"note": "test"})
    m2 = load_pretrained(p, "cpu")
    assert m2.conf["dim"] == 16 and not m2.training and m2.meta == {"note": "test"}
    for a, b in zip(m.state_dict().values(), m2.state_dict().values()):
        assert torch.equal(a, b)


def test_load_pretrained_corrupt_and_truncated(tmp_path):
    p = save_weights(tiny_model(), tmp_path / "w.pt")
    data = p.read_bytes()
    trunc = tmp_path / "trunc.pt"
    trunc.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="not a readable nacnet weights file"):
        load_pretrained(trunc)
    junk = tmp_path / "junk.pt"
    junk.write_bytes(np.random.default_rng(0).bytes(1000))
    with pytest.raises(ValueError, match="not a readable nacnet weights file"):
        load_pretrained(junk)
    empty = tmp_path / "empty.pt"
    empty.write_bytes(b"")
    with pytest.raises(ValueError, match="not a readable"):
        load_pretrained(empty)
    with pytest.raises(FileNotFoundError, match="not found"):
        load_pretrained(tmp_path / "missing.pt")
    with pytest.raises(FileNotFoundError, match="no shipped weights named 'nope'"):
        load_pretrained("nope")
    with pytest.raises(IsADirectoryError):
        load_pretrained(str(tmp_path) + "/")


def test_load_pretrained_wrong_config(tmp_path):
    m = tiny_model()
    good = {
        "format": FORMAT,
        "format_version": 1,
        "model_conf": {"dim": 16, "num_res_blocks": 1, "num_nac_blocks": 2},
        "state_dict": m.state_dict(),
        "meta": {},
    }
    cases = {
        "unknown_key": ({**good, "model_conf": {**good["model_conf"], "width": 3}}, "invalid model_conf"),
        "missing_layers": ({**good, "model_conf": {**good["model_conf"], "num_nac_blocks": 3}}, "do not fit"),
        "not_ours": ({"weights": 1}, "not a nacnet weights file"),
        "newer": ({**good, "format_version": 99}, "newer than this nacnet supports"),
        "no_state": ({**good, "state_dict": None}, "no state_dict"),
    }
    for name, (obj, match) in cases.items():
        p = tmp_path / f"{name}.pt"
        torch.save(obj, p)
        with pytest.raises(ValueError, match=match):
            load_pretrained(p)


def test_load_pretrained_config_shape_mismatch(tmp_path):
    m = tiny_model()
    obj = {
        "format": FORMAT,
        "format_version": 1,
        "model_conf": {"dim": 32, "num_res_blocks": 1, "num_nac_blocks": 2},
        "state_dict": m.state_dict(),
        "meta": {},
    }
    p = tmp_path / "mismatch.pt"
    torch.save(obj, p)
    with pytest.raises(ValueError, match="do not fit"):
        load_pretrained(p)


def test_no_warning_for_normal_sizes(model):
    k0, k1, _, _ = scene(100)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        estimate_relative_pose(k0, k1, K_A, K_B, model=model)


def test_speed_section_merge_keeps_notes():
    """A rerun replaces only the generated block of '## Speed'; notes after it survive."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("inference_speed", REPO / "benchmarks" / "inference_speed.py")
    speed = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(speed)
    first = speed.merge_section("# r\n\n## A\n\nx\n", "table one")
    assert first == "# r\n\n## A\n\nx\n\n## Speed\n\n<!-- speed:begin -->\ntable one\n<!-- speed:end -->\n\n"
    noted = first.replace("<!-- speed:end -->\n", "<!-- speed:end -->\n\nmy notes\n")
    second = speed.merge_section(noted, "table two")
    assert "table one" not in second and "table two" in second and "my notes" in second
    assert second.count("## Speed") == 1
