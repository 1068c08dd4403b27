"""nacnet.inference (issue 23): the options object resolves its defaults once, and the
degeneracy checks are a table evaluated in order (hand-built pairs, one failing row each)."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from nacnet.inference import CHECKS, InferenceOptions, PairStats, failure_reason
from nacnet.quality import QUALITY_MIN

GOOD = {"spread0": 0.1, "spread1": 0.2, "sampson": 1e-4, "rotation": 1.0, "homography": 1.0, "rank_ratio": 1e-3}


def pair(**kw) -> PairStats:
    base = dict(n=100, n_in=60, n_good=55, finite=True, protocol_ok=True, min_inliers=5, focal=1000.0, stats=GOOD)
    base.update(kw)
    return PairStats(**base)


def test_resolve_once_and_frozen(monkeypatch):
    monkeypatch.setenv("NACNET_THREADS", "3")
    opts = InferenceOptions.resolve(device="cpu", precision="AUTO")
    monkeypatch.setenv("NACNET_THREADS", "5")  # read once: the resolved options keep 3
    assert opts.threads == 3 and opts.device == torch.device("cpu") and opts.min_quality == QUALITY_MIN
    assert InferenceOptions.resolve(threads=0).threads == 0
    with pytest.raises(dataclasses.FrozenInstanceError):
        opts.seed = 1  # type: ignore[misc]
    assert opts.replace(seed=4).seed == 4 and opts.seed == 0


@pytest.mark.parametrize(
    "kw, match",
    [
        ({"max_matches": 7}, "max_matches"),
        ({"seed": -1}, "seed"),
        ({"min_inliers": 0}, "min_inliers"),
        ({"refine": "yes"}, "refine"),
        ({"min_quality": 1.5}, "min_quality"),
        ({"precision": "fp16"}, "precision"),
        ({"device": "nope"}, "device"),
        ({"threads": -1}, "threads"),
    ],
)
def test_resolve_rejects(kw, match):
    with pytest.raises(ValueError, match=match):
        InferenceOptions.resolve(**kw)


def test_checks_table_order_and_first_failure():
    assert [c.name for c in CHECKS] == [
        "too_few_matches",
        "non_finite_E",
        "few_inliers",
        "collinear",
        "inconsistent",
        "pure_rotation",
        "planar",
        "rank",
        "cheirality",
        "no_cheirality",
    ]
    assert failure_reason(pair()) == ""
    assert failure_reason(pair(n=7)).startswith("only 7 match(es)")
    # several rows fail: the first in table order gives the reason
    assert failure_reason(pair(finite=False, n_in=2)) == "the solver returned a non-finite E"
    flat = dict(GOOD, spread1=1e-4, sampson=1.0)
    assert failure_reason(pair(stats=flat)) == (
        "degenerate: the 60 inliers are collinear or coincide in view 1 (spread across their best-fit "
        "line 1.00e-04 normalized (0.10 px))"
    )
    assert failure_reason(pair(stats=dict(GOOD, sampson=float("nan")))).startswith("E does not fit")
    assert failure_reason(pair(stats=dict(GOOD, rotation=3e-4))).startswith("degenerate: pure rotation")
    assert failure_reason(pair(stats=dict(GOOD, homography=3e-4))).startswith("degenerate: planar scene")
    assert failure_reason(pair(stats=dict(GOOD, rank_ratio=0.0))).startswith("degenerate: the inliers give fewer")
    assert failure_reason(pair(n_good=4)) == "only 4 inlier(s) in front of both cameras; need at least 5"
    # checks=False (stats None): the degeneracy rows are skipped, the protocol rows stay
    assert failure_reason(pair(stats=None, n_good=4)) == ""
    assert failure_reason(pair(stats=None, protocol_ok=False)) == "no inlier in front of both cameras (cheirality test)"
