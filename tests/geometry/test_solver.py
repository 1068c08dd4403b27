import numpy as np
import pytest
import torch
from helpers import essential_np, scene_np

from nacnet.geometry import weighted_eight_point


def _sign_free_err(A, B):
    A, B = np.asarray(A), np.asarray(B)
    return min(np.abs(A - B).max(), np.abs(A + B).max())


def _batch(rng, B, N, noise=0.0):
    xs, Es = [], []
    for _ in range(B):
        x, R, t, _ = scene_np(rng, N, noise=noise)
        xs.append(x)
        Es.append(essential_np(R, t))
    return np.stack(xs), np.stack(Es)


@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-9), (torch.float32, 1e-6)])
def test_exact_on_noise_free_data(dtype, tol, device):
    rng = np.random.default_rng(0)
    x, E_gt = _batch(rng, 6, 100)
    w = rng.uniform(0.1, 1.0, (6, 100))
    E = weighted_eight_point(torch.tensor(x, dtype=dtype, device=device), torch.tensor(w, dtype=dtype, device=device))
    assert E.shape == (6, 3, 3) and E.dtype == dtype and E.device.type == device.type
    for b in range(6):
        assert _sign_free_err(E[b].cpu().double().numpy(), E_gt[b]) < tol


def test_matches_float64_svd_reference():
    """Independent reference: weighted DLT by numpy SVD of sqrt(w) * A."""
    rng = np.random.default_rng(1)
    x, _ = _batch(rng, 3, 60, noise=3e-3)
    x[:, :10, 2:] = rng.uniform(-0.5, 0.5, (3, 10, 2))  # outliers
    w = rng.uniform(0.0, 1.0, (3, 60))
    E = weighted_eight_point(torch.tensor(x), torch.tensor(w)).numpy()
    for b in range(3):
        p, q, pt, qt = x[b].T
        A = np.column_stack([pt * p, pt * q, pt, qt * p, qt * q, qt, p, q, np.ones_like(p)])
        _, _, Vt = np.linalg.svd(np.sqrt(w[b])[:, None] * A)
        assert _sign_free_err(E[b], Vt[-1].reshape(3, 3)) < 1e-9


def test_zero_weights_ignore_matches():
    rng = np.random.default_rng(2)
    x, E_gt = _batch(rng, 1, 50)
    x[0, 30:] = rng.uniform(-1, 1, (20, 4))  # garbage with zero weight
    w = np.ones((1, 50))
    w[0, 30:] = 0
    E = weighted_eight_point(torch.tensor(x), torch.tensor(w)).numpy()
    assert _sign_free_err(E[0], E_gt[0]) < 1e-9


def test_invariant_to_weight_scale_and_permutation():
    rng = np.random.default_rng(3)
    x, _ = _batch(rng, 2, 80, noise=1e-3)
    w = rng.uniform(0.1, 1, (2, 80))
    E1 = weighted_eight_point(torch.tensor(x), torch.tensor(w)).numpy()
    perm = rng.permutation(80)
    E2 = weighted_eight_point(torch.tensor(x[:, perm]), torch.tensor(7.5 * w[:, perm])).numpy()
    for b in range(2):
        assert _sign_free_err(E1[b], E2[b]) < 1e-10


def test_gradcheck_float64():
    rng = np.random.default_rng(4)
    x, _ = _batch(rng, 2, 16, noise=5e-3)
    xs = torch.tensor(x, requires_grad=True)
    ws = torch.tensor(rng.uniform(0.2, 1.0, (2, 16)), requires_grad=True)
    assert torch.autograd.gradcheck(weighted_eight_point, (xs, ws), eps=1e-6, atol=1e-5)


@pytest.mark.parametrize("case", ["all_zero", "five_nonzero", "duplicates", "single_point"])
def test_degenerate_weights_finite_output_and_gradients(case):
    rng = np.random.default_rng(5)
    x, _ = _batch(rng, 1, 40)
    w = np.ones((1, 40))
    if case == "all_zero":
        w[:] = 0
    elif case == "five_nonzero":
        w[0, 5:] = 0
    elif case == "duplicates":  # every match identical: repeated smallest eigenvalues
        x[0, :] = x[0, :1]
    elif case == "single_point":
        x = x[:, :1]
        w = w[:, :1]
    xs = torch.tensor(x, requires_grad=True)
    ws = torch.tensor(w, requires_grad=True)
    E = weighted_eight_point(xs, ws)
    assert torch.isfinite(E).all()
    np.testing.assert_allclose(torch.linalg.matrix_norm(E).detach().numpy(), 1.0, atol=1e-9)
    (E * torch.tensor(rng.normal(size=(3, 3)))).sum().backward()
    assert torch.isfinite(xs.grad).all() and torch.isfinite(ws.grad).all()


def test_nonfinite_pair_does_not_poison_batch():
    rng = np.random.default_rng(6)
    x, E_gt = _batch(rng, 2, 30)
    x[1, 3, 0] = np.nan
    E = weighted_eight_point(torch.tensor(x), torch.ones(2, 30, dtype=torch.float64))
    assert torch.isnan(E[1]).all()
    assert _sign_free_err(E[0].numpy(), E_gt[0]) < 1e-9


def test_bad_inputs():
    with pytest.raises(ValueError, match="weights"):
        weighted_eight_point(torch.zeros(2, 10, 4), torch.zeros(2, 11))
    with pytest.raises(ValueError, match="non-negative"):
        weighted_eight_point(torch.zeros(2, 10, 4), -torch.ones(2, 10))
    with pytest.raises(ValueError, match="x"):
        weighted_eight_point(torch.zeros(2, 10, 3), torch.ones(2, 10))
