"""Direct test of ``nacnet.data.photos.select_candidates`` (issue 27): five hand-placed cameras
over one point cloud, where each pair's fate (kept, or dropped by rotation, baseline or
co-visibility, in that order) and its figures follow from the construction by hand."""

from __future__ import annotations

import numpy as np
import pytest

from nacnet.data.photos import PairSelection, _View, select_candidates


def _rot(axis: str, deg: float) -> np.ndarray:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    if axis == "y":
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])  # z: about the optical axis


def _views() -> tuple[dict[int, _View], np.ndarray]:
    rng = np.random.default_rng(0)
    P = 200
    X = np.column_stack([rng.uniform(-1, 1, P), rng.uniform(-1, 1, P), rng.uniform(4, 6, P)])
    K = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])  # x/z within +-0.64 is inside
    spec = {  # name: (R world->camera, centre)
        "a": (np.eye(3), np.zeros(3)),
        "b": (np.eye(3), np.array([0.5, 0, 0])),  # baseline 0.5 / depth ~5; every point inside
        "c": (_rot("y", 45.0), np.array([0.25, 0, 0])),  # 45 deg from everyone
        "d": (_rot("z", 5.0), np.zeros(3)),  # a's centre: no baseline to a
        "e": (np.eye(3), np.array([20.0, 0, 0])),  # far to the side: sees none of the others' points
    }
    views = {}
    for k, (name, (R, C)) in enumerate(spec.items()):
        views[10 + k] = _View(name=name, K=K, size=(640, 480), R=R, t=-R @ C, points=X, point_ids=set(range(P)))
    return views, X


def test_each_pair_is_kept_or_dropped_by_the_first_failing_rule():
    views, X = _views()
    pairs, log = select_candidates(views, PairSelection())
    # 10 pairs: rotation drops ac, bc, cd, ce (>= 40 deg); baseline drops ad (same centre);
    # co-visibility drops ae, be, de (e sees nothing the others see); ab and bd are kept
    assert log == {"candidates": 10, "rot": 4, "baseline": 1, "covis": 3}
    names = {(views[p["i"]].name, views[p["j"]].name): p for p in pairs}
    assert sorted(names) == [("a", "b"), ("b", "d")]
    ab, bd = names[("a", "b")], names[("b", "d")]
    depth = float(np.median(X[:, 2]))  # a, b and d see the points at the same depths (no x-y motion in z)
    assert ab["rot_deg"] == pytest.approx(0.0, abs=1e-9) and bd["rot_deg"] == pytest.approx(5.0, abs=1e-9)
    assert ab["baseline_over_depth"] == pytest.approx(0.5 / depth, rel=1e-12)
    assert bd["baseline_over_depth"] == pytest.approx(0.5 / depth, rel=1e-12)
    assert ab["covisibility"] == bd["covisibility"] == 1.0
    assert ab["shared_points"] == bd["shared_points"] == len(X)


def test_thresholds_move_pairs_between_rules():
    views, _ = _views()
    # rotations up to 50 deg: c's pairs go on to the next rules (ac, bc, ce kept or dropped there)
    pairs, log = select_candidates(views, PairSelection(max_rotation_deg=50.0))
    assert log["rot"] == 0 and log["candidates"] == 10
    # a baseline above 0.5 / depth drops ab and bd too
    pairs, log = select_candidates(views, PairSelection(min_baseline=0.2))
    assert pairs == [] and log["baseline"] == 3 and log["rot"] == 4


def test_max_pairs_per_image_keeps_the_most_covisible_then_by_name():
    views, _ = _views()
    pairs, _ = select_candidates(views, PairSelection(max_pairs_per_image=1))
    # ab and bd share b and tie on co-visibility (1.0): the name order keeps ab
    assert [(views[p["i"]].name, views[p["j"]].name) for p in pairs] == [("a", "b")]
