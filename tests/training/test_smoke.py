"""Short training smoke test: the loss goes down and the inlier classification on held-out
synthetic pairs beats the trivial all-inlier classifier."""

from __future__ import annotations

import json

import numpy as np

from nacnet.config import resolve_config
from nacnet.data.synthetic import SyntheticConfig, SyntheticPairs
from nacnet.training import train


def test_training_learns_on_synthetic_pairs(tmp_path, tiny_config):
    syn = {"num_matches": [60, 120], "inlier_ratio": [0.1, 0.6]}
    raw = tiny_config(steps=200, batch_size=8, lr=1e-3, log_every=10)
    raw["model"] = {"dim": 32, "num_res_blocks": 1, "num_nac_blocks": 2, "mute_noise": True}
    raw["loss"]["beta_in"] = 10.0  # balanced stage-1 classification loss (official code)
    raw["data"]["train"]["sources"]["syn"] = {"type": "synthetic", "num_pairs": 160, "seed": 11, "config": syn}
    raw["data"]["train"]["max_matches"] = 0
    raw["data"]["val"]["sources"]["synval"] = {"type": "synthetic", "num_pairs": 64, "seed": 12, "config": syn}
    summary = train(resolve_config(raw), out_dir=tmp_path / "run")

    rows = [json.loads(r) for r in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    losses = [r["loss"] for r in rows if r["type"] == "train"]
    first, last = float(np.mean(losses[:3])), float(np.mean(losses[-3:]))

    # the trivial classifier (every match an inlier) has per-pair F1 = 2r / (1 + r), r the GT
    # inlier ratio; computed here from the held-out pairs' labels
    val = SyntheticPairs(SyntheticConfig.from_dict(syn), num_pairs=64, seed=12)
    ratios = np.array([float(val[i]["labels"].float().mean()) for i in range(64)])
    trivial = float(np.mean(2 * ratios / (1 + ratios)))
    f1 = summary["final_val"]["f1"]
    print(
        f"smoke: loss {first:.2f} -> {last:.2f}; held-out inlier F1 {f1:.3f} "
        f"(precision {summary['final_val']['precision']:.3f}, recall {summary['final_val']['recall']:.3f}) "
        f"vs trivial all-inlier F1 {trivial:.3f}"
    )
    assert last < 0.85 * first
    assert f1 > trivial + 0.05
