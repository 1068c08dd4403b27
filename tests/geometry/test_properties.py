"""Property-based tests (hypothesis) of the geometry functions."""

import numpy as np
import torch
from helpers import scene_np
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from nacnet.geometry import (
    epipolar_residual,
    essential_from_pose,
    optimal_triangulation,
    pose_errors,
    pose_from_essential,
    sampson_distance,
    symmetric_epipolar_distance,
    weighted_eight_point,
)

SETTINGS = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
coords = st.floats(-2.0, 2.0, allow_nan=False, allow_infinity=False, width=64)
matches = st.integers(1, 40).flatmap(lambda n: arrays(np.float64, (n, 4), elements=coords))
weights_el = st.floats(0.0, 10.0, allow_nan=False, width=64)


def _E_from(aa, t):
    R = torch.linalg.matrix_exp(torch.tensor([[0, -aa[2], aa[1]], [aa[2], 0, -aa[0]], [-aa[1], aa[0], 0]]))
    return essential_from_pose(R, torch.tensor(t))


rot = arrays(np.float64, 3, elements=st.floats(-1.5, 1.5, width=64))
trans = arrays(np.float64, 3, elements=st.floats(-1, 1, width=64)).filter(lambda t: np.linalg.norm(t) > 1e-3)


@SETTINGS
@given(x=matches, data=st.data())
def test_eight_point_finite_and_unit(x, data):
    w = data.draw(arrays(np.float64, len(x), elements=weights_el))
    E = weighted_eight_point(torch.tensor(x), torch.tensor(w))
    assert torch.isfinite(E).all()
    assert abs(torch.linalg.matrix_norm(E).item() - 1) < 1e-9


@SETTINGS
@given(
    seed=st.integers(0, 2**32 - 1),
    n=st.integers(9, 40),
    noise=st.floats(0.0, 0.01),
    data=st.data(),
    scale=st.floats(1e-3, 1e3),
)
def test_eight_point_invariant_to_permutation_and_weight_scale(seed, n, noise, data, scale):
    """Matches of a random scene (general position, so the smallest eigenvalue of the eight-point
    system is simple and E is unique up to sign: before, arbitrary arrays were drawn and the
    assertion sat inside an ``if`` that 50 of 54 draws skipped)."""
    x = scene_np(np.random.default_rng(seed), n=n, noise=noise)[0]
    w = data.draw(arrays(np.float64, len(x), elements=st.floats(0.1, 1.0, width=64)))
    perm = np.random.default_rng(0).permutation(len(x))
    E1 = weighted_eight_point(torch.tensor(x), torch.tensor(w))
    E2 = weighted_eight_point(torch.tensor(x[perm]), torch.tensor(scale * w[perm]))
    rows = np.column_stack(
        [
            x[:, 2] * x[:, 0],
            x[:, 2] * x[:, 1],
            x[:, 2],
            x[:, 3] * x[:, 0],
            x[:, 3] * x[:, 1],
            x[:, 3],
            x[:, 0],
            x[:, 1],
            np.ones(len(x)),
        ]
    )
    ev = np.linalg.eigvalsh((rows * (w / w.sum())[:, None]).T @ rows)
    assume(ev[1] - ev[0] > 1e-6 * max(ev[-1], 1e-12))  # a simple smallest eigenvalue (else E is not unique)
    d = min((E1 - E2).abs().max().item(), (E1 + E2).abs().max().item())  # up to sign
    assert d < 1e-6


@SETTINGS
@given(x=matches, aa=rot, t=trans)
def test_otm_finite_and_on_the_epipolar_geometry(x, aa, t):
    E = _E_from(aa, t)
    out = optimal_triangulation(E, torch.tensor(x))
    assert torch.isfinite(out).all()
    assert epipolar_residual(E, out).abs().max() < 1e-8
    # never farther from the input than the input's own correction to any point on the geometry:
    # the cost is at most that of the Sampson-corrected guess (first order), loosely bounded here
    assert ((out - torch.tensor(x)) ** 2).sum(-1).max() < 50


@SETTINGS
@given(x=matches, aa=rot, t=trans)
def test_distances_finite_nonnegative(x, aa, t):
    E = _E_from(aa, t)
    for f in (symmetric_epipolar_distance, sampson_distance):
        d = f(E, torch.tensor(x))
        assert torch.isfinite(d).all() and (d >= 0).all()


@SETTINGS
@given(x=matches, aa=rot, t=trans)
def test_pose_finite_and_errors_in_range(x, aa, t):
    E = _E_from(aa, t)
    R, tt, good, n = pose_from_essential(E[None], torch.tensor(x)[None])
    assert torch.isfinite(R).all() and torch.isfinite(tt).all()
    np.testing.assert_allclose((R[0] @ R[0].T).numpy(), np.eye(3), atol=1e-9)
    eR, et = pose_errors(R, tt, R, tt)
    assert eR.item() < 1e-5 and et.item() < 1e-5
    # the pose is a decomposition of E: [t]x R = +-E (each of the four candidates is)
    Rn, tn = R[0].numpy(), tt[0].numpy()
    tx = np.array([[0, -tn[2], tn[1]], [tn[2], 0, -tn[0]], [-tn[1], tn[0], 0]])
    Er, En = tx @ Rn, E.numpy() / np.linalg.norm(E.numpy())
    Er /= np.linalg.norm(Er)
    assert min(np.abs(Er - En).max(), np.abs(Er + En).max()) < 1e-8
    # the errors against (I, t) equal the rotation angle from R's eigenvalues e^{+-i theta} (numpy;
    # accurate near 0, unlike OpenCV's Rodrigues, which returns 0 below sin = 1e-5) and numpy's
    # folded angle between the translations
    eR, et = pose_errors(R, tt, torch.eye(3, dtype=torch.float64)[None], torch.tensor(t)[None])
    ref_R = np.degrees(np.abs(np.angle(np.linalg.eigvals(Rn))).max())
    ref_t = np.degrees(np.arctan2(np.linalg.norm(np.cross(tn, t)), abs(tn @ t)))
    assert abs(eR.item() - ref_R) < 1e-6 and abs(et.item() - ref_t) < 1e-6, (eR.item(), ref_R, et.item(), ref_t)
