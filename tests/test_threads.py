"""nacnet's inference threading (``nacnet.api.inference_threads``, issue 10): one torch thread
per estimation call unless the caller chose a count, and the caller's count is never changed."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from helpers import tiny_model

import nacnet.api as api
import nacnet.inference.threads as threads

K = np.array([[800.0, 0.0, 319.5], [0.0, 780.0, 239.5], [0.0, 0.0, 1.0]])


def _threads_seen_in_forward(model, monkeypatch_env=None) -> list[int]:
    seen: list[int] = []
    h = model.blocks[0].register_forward_pre_hook(lambda mod, args: seen.append(torch.get_num_threads()))
    rng = np.random.default_rng(0)
    k0 = rng.uniform(0, 600, (100, 2))
    k1 = k0 + rng.normal(size=(100, 2))
    try:
        api.estimate_relative_pose(k0, k1, K, K, model=model)
        api.estimate_relative_pose_batch([k0, k0[:50]], [k1, k1[:50]], K, K, model=model)
    finally:
        h.remove()
    return seen


@pytest.fixture
def startup_threads(monkeypatch):
    """A process where nobody chose a thread count: torch at 2 threads, as at nacnet's import."""
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    monkeypatch.setattr(threads, "_STARTUP_THREADS", 2)  # was nacnet.api._STARTUP_THREADS
    for k in ("NACNET_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        monkeypatch.delenv(k, raising=False)
    yield
    torch.set_num_threads(before)


def test_default_is_one_thread_and_restored(startup_threads):
    model = tiny_model()
    assert api.inference_threads() == 1
    assert set(_threads_seen_in_forward(model)) == {1}
    assert torch.get_num_threads() == 2  # the caller's setting, untouched


def test_a_callers_choice_is_respected(startup_threads):
    model = tiny_model()
    torch.set_num_threads(3)  # the caller chose (after importing nacnet)
    assert api.inference_threads() == 0
    assert set(_threads_seen_in_forward(model)) == {3}
    assert torch.get_num_threads() == 3


def test_env_overrides(startup_threads, monkeypatch):
    model = tiny_model()
    monkeypatch.setenv("NACNET_THREADS", "0")
    assert set(_threads_seen_in_forward(model)) == {2}
    monkeypatch.setenv("NACNET_THREADS", "2")
    torch.set_num_threads(1)
    assert set(_threads_seen_in_forward(model)) == {2} and torch.get_num_threads() == 1
    monkeypatch.setenv("OMP_NUM_THREADS", "2")
    monkeypatch.delenv("NACNET_THREADS")
    torch.set_num_threads(2)
    assert api.inference_threads() == 0
    monkeypatch.setenv("NACNET_THREADS", "many")
    with pytest.raises(ValueError, match="NACNET_THREADS"):
        api.inference_threads()
    monkeypatch.setenv("NACNET_THREADS", "-1")
    with pytest.raises(ValueError, match="NACNET_THREADS"):
        api.inference_threads()
