"""The deterministic weighted mix: pure function of (seed, k), proportions, passes, DDP shards."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch.utils.data import Dataset

from nacnet.data.mix import CHUNK, MixBatchSampler, MixedDataset, MixSchedule


class _Items(Dataset):
    def __init__(self, n, tag):
        self.n, self.tag = n, tag

    def __len__(self):
        return self.n

    def __getitem__(self, i):
        return {"tag": self.tag, "i": int(i), "x": torch.zeros(3, 4)}


def test_schedule_is_a_pure_function_of_seed_and_k():
    a = MixSchedule([7, 13, 2], [1.0, 2.0, 0.5], seed=5)
    ks = list(range(0, 3 * CHUNK, 7))
    ref = [a.locate(k) for k in ks]
    # a fresh schedule, queried in another order (as after a resume), gives the same answers
    b = MixSchedule([7, 13, 2], [1.0, 2.0, 0.5], seed=5)
    assert [b.locate(k) for k in reversed(ks)] == ref[::-1]
    c = MixSchedule([7, 13, 2], [1.0, 2.0, 0.5], seed=6)
    assert [c.locate(k) for k in ks] != ref
    g1, g2 = a.rng(123), b.rng(123)
    assert g1.random() == g2.random()


def test_proportions_follow_the_weights():
    w = np.array([1.0, 3.0, 0.0, 4.0])
    s = MixSchedule([5, 5, 5, 5], w, seed=0)
    n = 40000
    src = np.array([s.locate(k)[0] for k in range(n)])
    share = np.bincount(src, minlength=4) / n
    expected = w / w.sum()
    # binomial standard error <= 0.0025 at n = 40000: 5 sigma
    assert np.abs(share - expected).max() < 0.0125
    assert share[2] == 0.0  # weight 0 never drawn


def test_every_item_once_per_pass():
    sizes = [5, 11]
    s = MixSchedule(sizes, [1.0, 1.0], seed=2)
    per_source = {0: [], 1: []}
    for k in range(3000):
        src, i = s.locate(k)
        per_source[src].append(i)
    for src, items in per_source.items():
        n = sizes[src]
        full = len(items) // n
        assert full >= 3
        passes = [sorted(items[p * n : (p + 1) * n]) for p in range(full)]
        assert all(p == list(range(n)) for p in passes)
        # the order changes between passes
        assert items[:n] != items[n : 2 * n]


def test_ddp_shards_are_disjoint_and_cover_the_global_batch():
    single = list(MixBatchSampler(8, num_steps=5, start_step=1))
    r0 = list(MixBatchSampler(8, num_steps=5, start_step=1, rank=0, world_size=2))
    r1 = list(MixBatchSampler(8, num_steps=5, start_step=1, rank=1, world_size=2))
    assert len(single) == len(r0) == len(r1) == 4
    for b, a0, a1 in zip(single, r0, r1):
        assert a0 + a1 == b and not set(a0) & set(a1)
    assert single[0] == list(range(8, 16))  # start_step=1: the data position of step 1
    with pytest.raises(ValueError, match="multiple"):
        MixBatchSampler(6, 5, world_size=4)


def test_mixed_dataset_transform_uses_the_sample_rng():
    seen = []

    def transform(sample, rng):
        sample = dict(sample)
        sample["r"] = float(rng.random())
        seen.append(sample["r"])
        return sample

    ds = MixedDataset([_Items(4, "a"), _Items(6, "b")], [1, 1], seed=9, transform=transform, names=["a", "b"])
    x1 = [ds[k] for k in range(50)]
    x2 = [ds[k] for k in reversed(range(50))][::-1]
    assert [(s["tag"], s["i"], s["r"]) for s in x1] == [(s["tag"], s["i"], s["r"]) for s in x2]
    assert {s["source"] for s in x1} == {"a", "b"}
    assert all(s["source"] == s["tag"] for s in x1)


def test_bad_arguments():
    with pytest.raises(ValueError):
        MixSchedule([3], [1.0, 2.0])
    with pytest.raises(ValueError):
        MixSchedule([3, 4], [0.0, 0.0])
    with pytest.raises(ValueError):
        MixSchedule([3, 4], [1.0, -1.0])
    with pytest.raises(ValueError):
        MixSchedule([0, 4], [1.0, 1.0])
    with pytest.raises(ValueError):
        MixSchedule([3], [1.0]).locate(-1)
