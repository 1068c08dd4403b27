"""nacnet.quality (issue 26): the per-pair quality score and the success flag that uses it.

References are independent of the code under test: a per-match Python loop of the Sampson
distance (closed form, numpy float64) for the support, the synthetic ground truth, and a known
wrong essential matrix built by hand.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from helpers import K_A, K_B, pixel_scene, rotation_np, scene, tiny_model

from nacnet.api import estimate_relative_pose
from nacnet.quality import QUALITY_MIN, quality_features, quality_score
from nacnet.refine import SUPPORT_PX, support_counts

FOCAL = 0.25 * (800 + 780 + 950 + 950)


def pair(seed: int, n: int = 1000, noise_px: float = 0.5, outliers: float = 0.3):
    rng = np.random.default_rng(seed)
    k0, k1, R, t = pixel_scene(rng, n, noise_px)
    out = rng.random(n) < outliers
    k1[out] = rng.uniform([0, 0], [640, 480], size=(int(out.sum()), 2))
    # side information of a SIFT matcher: good matches pass the ratio test, outliers mostly not
    ratios = np.where(out, rng.uniform(0.8, 1.0, n), rng.uniform(0.3, 0.75, n))
    mutual = ~out | (rng.random(n) < 0.2)
    return k0, k1, R, t, ratios, mutual


def skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])


def brute_support(k0, k1, E, threshold_px: float = SUPPORT_PX, focal: float = FOCAL) -> int:
    """Matches within threshold_px (/ focal) Sampson distance of E: one match at a time."""
    n = 0
    for a, b in zip(k0, k1):
        x0 = np.linalg.solve(K_A, [a[0], a[1], 1.0])
        x1 = np.linalg.solve(K_B, [b[0], b[1], 1.0])
        Ex0, Etx1 = E @ x0, E.T @ x1
        d2 = (x1 @ E @ x0) ** 2 / (Ex0[0] ** 2 + Ex0[1] ** 2 + Etx1[0] ** 2 + Etx1[1] ** 2)
        n += d2 <= (threshold_px / focal) ** 2
    return int(n)


@pytest.fixture(scope="module")
def shipped():
    from nacnet.api import get_default_model

    try:
        return get_default_model("cpu")
    except FileNotFoundError:
        pytest.skip("no shipped weights in this build")


def test_support_equals_a_brute_force_sampson_count(shipped):
    k0, k1, R, t, r, mu = pair(0)
    res = estimate_relative_pose(k0, k1, K_A, K_B, model=shipped, ratios=r, mutual=mu, min_quality=0)
    assert res["success"]
    assert res["support"] == brute_support(k0, k1, res["E"])
    # and the low-level count, at another threshold, for the true E
    E = skew(t) @ R
    x = np.column_stack([(k0 - K_A[:2, 2]) / K_A[[0, 1], [0, 1]], (k1 - K_B[:2, 2]) / K_B[[0, 1], [0, 1]]])
    got = support_counts(
        torch.from_numpy(E)[None],
        torch.from_numpy(x)[None],
        torch.ones(1, len(x), dtype=torch.bool),
        torch.tensor([3.0 / FOCAL], dtype=torch.float64),
    )
    assert int(got[0]) == brute_support(k0, k1, E, 3.0)


def test_clean_pairs_are_trusted_and_their_pose_is_right(shipped):
    for seed in (1, 2):
        k0, k1, R, t, r, mu = pair(seed, outliers=0.0, noise_px=0.5)
        res = estimate_relative_pose(k0, k1, K_A, K_B, model=shipped, ratios=r, mutual=mu)
        assert res["success"], res["reason"]
        assert res["quality"] >= QUALITY_MIN
        from test_refine import err

        assert err(res["R"], res["t"], R, t) < 2.0


def test_pure_noise_is_not_a_success(shipped):
    rng = np.random.default_rng(3)
    n = 2000
    for refine in (True, False):
        k0 = rng.uniform([0, 0], [640, 480], (n, 2))
        k1 = rng.uniform([0, 0], [640, 480], (n, 2))
        res = estimate_relative_pose(
            k0, k1, K_A, K_B, model=shipped, ratios=rng.uniform(0.5, 1.0, n), mutual=rng.random(n) < 0.3, refine=refine
        )
        assert not res["success"] and res["R"] is None
        assert res["quality"] < QUALITY_MIN


def test_a_known_wrong_E_gets_a_low_score(shipped):
    """The same network outputs scored with the true pose and with a pose 30 deg off."""
    from nacnet.api import _forward_chunked

    k0, k1, R, t, r, mu = pair(4, outliers=0.3)
    x = np.column_stack([(k0 - K_A[:2, 2]) / K_A[[0, 1], [0, 1]], (k1 - K_B[:2, 2]) / K_B[[0, 1], [0, 1]]])
    xt = torch.from_numpy(x)[None]
    m = torch.ones(1, len(x), dtype=torch.bool)
    with torch.inference_mode():
        pred = _forward_chunked(
            shipped, xt.float(), m, {"ratios": torch.from_numpy(r).float()[None], "mutual": torch.from_numpy(mu)[None]}
        )
    inl = pred["prob_outlier"] < 0.5
    n_in = inl.sum(1)
    Rw = rotation_np(np.random.default_rng(5), 30.0) @ R
    tw = np.cross(t, [0.0, 0.0, 1.0])
    tw /= np.linalg.norm(tw)

    def q(Rp, tp):
        Rt, tt = torch.from_numpy(Rp)[None], torch.from_numpy(tp)[None]
        E = torch.from_numpy(skew(tp) @ Rp)[None]
        f = quality_features(
            xt,
            m,
            m,
            n_in,
            n_in,
            1.0 - pred["prob_outlier"].double(),
            pred["confidence"].double(),
            E,
            pred["E"].double(),
            pred["E_prev"].double(),
            Rt,
            tt,
            Rt,
            tt,
            torch.tensor([FOCAL], dtype=torch.float64),
        )
        return float(quality_score(f, torch.tensor([True]))[0])

    good, bad = q(R, t), q(Rw, tw)
    assert good >= QUALITY_MIN
    assert bad < QUALITY_MIN and bad < good
    assert brute_support(k0, k1, skew(tw) @ Rw) < 0.1 * brute_support(k0, k1, skew(t) @ R)  # it is wrong


def test_quality_is_reported_for_every_result(oracle):
    """With a pose: ``support`` is the brute-force Sampson count of the returned E and ``quality``
    lies in [0, 1]; without one (a random tiny model fails this pair): quality 0, support 0, and
    with ``min_quality=0`` never the quality gate's reason."""
    k0, k1, _, _ = scene(200, seed=6)
    res = estimate_relative_pose(k0, k1, K_A, K_B, model=oracle, min_quality=0)
    assert res["success"] and 0.0 <= res["quality"] <= 1.0
    assert isinstance(res["support"], int) and res["support"] == brute_support(k0, k1, res["E"])
    k0, k1, _, _, _, _ = pair(6, n=200)
    res = estimate_relative_pose(k0, k1, K_A, K_B, model=tiny_model(), min_quality=0)
    assert not res["success"] and res["reason"] and not res["reason"].startswith("untrusted")
    assert res["quality"] == 0.0 and res["support"] == 0
