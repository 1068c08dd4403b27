"""benchmarks/scene_scaling.py: the campaign-2 configs (nested, equal shares, loadable) and the
report's trend (least squares against log10(scenes), checked against the closed form)."""

from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path

import numpy as np
import pytest

from nacnet.config import load_config

REPO = Path(__file__).resolve().parents[1]


def _module():
    spec = importlib.util.spec_from_file_location("scene_scaling", REPO / "benchmarks" / "scene_scaling.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_configs_are_nested_equal_share_and_load(tmp_path, monkeypatch):
    ss = _module()
    monkeypatch.setenv("NACNET_RUNS", str(tmp_path / "runs"))
    monkeypatch.setenv("NACNET_REGISTRY_SETS", str(tmp_path / "sets"))
    paths = ss.write_configs(tmp_path / "cfg", steps=40)
    assert [p.name for p in paths] == [
        "scenes-03-seed0.yaml",
        "scenes-03-seed1.yaml",
        "scenes-06-seed0.yaml",
        "scenes-12-seed0.yaml",
        "scenes-21-seed0.yaml",
        "scenes-21-seed1.yaml",
    ]
    previous: set[str] = set()
    for p in paths:
        conf = load_config(p)  # the trainer's own loader: schema, types, environment variables
        src = conf["data"]["train"]["sources"]
        real = {k: v for k, v in src.items() if k != "synthetic"}
        n = int(p.name[7:9])
        assert len(real) == n and all(v["sets"] == [k] for k, v in real.items())
        assert previous <= set(real), "subsets must be nested"
        previous = set(real)
        shares = [v["weight"] for v in real.values()]
        assert max(shares) == min(shares) == pytest.approx(0.8 / n, abs=1e-6)
        assert src["synthetic"]["weight"] + sum(shares) == pytest.approx(1.0, abs=1e-5)
        assert conf["train"]["steps"] == 40 and conf["train"]["lr_milestones"] == [32]
        assert conf["train"]["init_from"] == str(tmp_path / "runs" / "campaign2-stage1-synthetic" / "weights.pt")
        # validation scenes never train
        assert not set(real) & set(ss.VAL_GT + ss.VAL_PHOTOS)
    with pytest.raises(ValueError, match="number of scenes"):
        ss.scaling_config(0, 0)


def _val_record(step: int, m: float, prefix: str = "") -> dict:
    rec = {"type": "val", "step": step, "time_s": 10.0}
    for s, n in (("heldout", 127), ("photos", 306)):
        rec[f"{prefix}{s}/num_pairs"] = n
        for k in ("mAP@5", "AUC@5", "outlier_confidence", "effective_matches", "f1"):
            rec[f"{prefix}{s}/{k}"] = m
    return rec


def test_report_fits_the_log_trend_and_extrapolates(tmp_path):
    ss = _module()
    a, b = 20.0, 10.0  # mAP@5 (points) = a + b log10(scenes)
    runs = tmp_path / "runs"
    for n in ss.SUBSETS:
        for seed in ss.SEEDS[n]:
            d = runs / ss.run_name(n, seed)
            d.mkdir(parents=True)
            m = (a + b * math.log10(n)) / 100
            lines = [_val_record(500, 0.01), {"type": "train", "step": 990}]
            lines.append({**_val_record(1000, 0.0), **_val_record(1000, m, "ema/")})
            (d / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in lines))
    # classical: OpenCV RANSAC with errors 1 deg on 3 pairs, 20 deg on 1 (wide baseline left out)
    cl = tmp_path / "classical" / "ratio"
    cl.mkdir(parents=True)
    pairs = [{"err_R": 1.0, "err_t": 0.5}] * 3 + [{"err_R": 20.0, "err_t": 1.0}]
    res = {
        "sets": [
            {"path": "/x/kitti_seq2", "variants": [{"method": "opencv-ransac", "pairs": pairs}]},
            {"path": "/x/wide_baseline", "variants": [{"method": "opencv-ransac", "pairs": [pairs[-1]] * 9}]},
        ]
    }
    (cl / "results.json").write_text(json.dumps(res))
    text = ss.report(runs, None, tmp_path / "classical", tmp_path / "out")
    out = json.loads((tmp_path / "out" / "scene-scaling.json").read_text())
    fit = out["fit"]
    assert fit["metric"] == "ema/mAP@5"
    assert fit["slope_per_decade"] == pytest.approx(b) and fit["intercept"] == pytest.approx(a)
    # mAP@5 = fraction of pairs with max(err_R, err_t) < 5 deg: 3 of 4 (the wide-baseline set,
    # 9 failures, is not part of the 433 pairs)
    target = 100 * out["classical"]["opencv-ransac (ratio)"][0]
    assert target == pytest.approx(75.0)
    assert fit["scenes_to_reach_opencv_ransac"] == pytest.approx(10 ** ((target - a) / b))
    assert len(out["rows"]) == 6 and all(r["step"] == 1000 for r in out["rows"])
    assert (tmp_path / "out" / "scene-scaling.png").stat().st_size > 0
    assert "| 21 | 1 | 1000 |" in text
    np.testing.assert_allclose([r["ema/mAP@5"] for r in out["rows"][:2]], [(a + b * math.log10(3)) / 100] * 2)


def test_classical_line_parsing():
    ss = _module()
    label, vals = ss.parse_line("opencv-ransac (ratio)=86.1/66.6")
    assert label == "opencv-ransac (ratio)" and vals == pytest.approx((0.861, 0.666))
    for bad in ("poselib=92.4", "=1/2", "x=a/b", "x=120/3"):
        with pytest.raises(ValueError, match="LABEL=MAP/AUC"):
            ss.parse_line(bad)
