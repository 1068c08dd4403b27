"""Seeded random streams in torch for the batched synthetic generator (:mod:`nacnet.data.synthetic_torch`).

:func:`batch_generator` gives a ``torch.Generator`` whose state is a pure function of
``(seed, index)`` (the same batch in every run and after a resume, per device type; CPU and
CUDA generators give different numbers). ``_Rand`` draws float64 tensors from one generator on
one device: uniform, normal, inclusive integers, Gamma (Marsaglia-Tsang rejection), Beta and
Student-t. Both are re-exported by :mod:`nacnet.data.synthetic_torch`.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

F64 = torch.float64
_STREAM_TAG = 7301  # mixed into the seed so these streams differ from other users of (seed, index)


def batch_generator(seed: int, index: int, device: torch.device | str = "cpu") -> torch.Generator:
    """A ``torch.Generator`` on ``device`` whose state is a pure function of ``(seed, index)``
    (non-negative integers), independent of any global random state."""
    for name, v in (("seed", seed), ("index", index)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
            raise ValueError(f"{name}: expected a non-negative integer, got {v!r}")
    state = np.random.SeedSequence([int(seed), int(index), _STREAM_TAG]).generate_state(2, np.uint32)
    g = torch.Generator(device=torch.device(device))
    g.manual_seed((int(state[0]) << 31) ^ int(state[1]))
    return g


class _Rand:
    """Draws from one generator on one device (float64)."""

    def __init__(self, g: torch.Generator, device: torch.device) -> None:
        self.g, self.dev = g, device

    def rand(self, *shape: int) -> torch.Tensor:
        return torch.rand(shape, generator=self.g, device=self.dev, dtype=F64)

    def randn(self, *shape: int) -> torch.Tensor:
        return torch.randn(shape, generator=self.g, device=self.dev, dtype=F64)

    def uniform(self, lo: Any, hi: Any, *shape: int) -> torch.Tensor:
        return lo + (hi - lo) * self.rand(*shape)

    def randint(self, lo: int, hi: int, *shape: int) -> torch.Tensor:
        """Integers in ``[lo, hi]`` (inclusive)."""
        return torch.randint(int(lo), int(hi) + 1, shape, generator=self.g, device=self.dev)

    def gamma(self, alpha: float, *shape: int, tries: int = 4) -> torch.Tensor:
        """Gamma(alpha, 1) by Marsaglia-Tsang rejection, boosted for ``alpha < 1``: ``tries``
        proposals per value at once (each accepted with probability > 0.95), the first accepted
        one kept; the rare values with none accepted are drawn again."""
        a = alpha + 1.0 if alpha < 1.0 else alpha
        d = a - 1.0 / 3.0
        c = 1.0 / math.sqrt(9.0 * d)
        val = torch.full(shape, d, dtype=F64, device=self.dev)
        todo = torch.ones(shape, dtype=torch.bool, device=self.dev)
        for _ in range(20):
            x = self.randn(tries, *shape)
            u = self.rand(tries, *shape)
            v = (1.0 + c * x) ** 3
            acc = (v > 0) & (torch.log(u) < 0.5 * x * x + d - d * v + d * torch.log(v.clamp_min(1e-300)))
            first = acc.to(torch.uint8).argmax(0, keepdim=True)
            new = (d * v).gather(0, first).squeeze(0)
            take = todo & acc.any(0)
            val = torch.where(take, new, val)
            todo = todo & ~take
            if not bool(todo.any()):
                break
        if alpha < 1.0:
            val = val * self.rand(*shape) ** (1.0 / alpha)
        return val

    def beta(self, a: float, b: float, *shape: int) -> torch.Tensor:
        ga, gb = self.gamma(a, *shape), self.gamma(b, *shape)
        return ga / (ga + gb).clamp_min(1e-300)

    def student_t(self, dof: float, *shape: int) -> torch.Tensor:
        return self.randn(*shape) / torch.sqrt(self.gamma(0.5 * dof, *shape) * (2.0 / dof)).clamp_min(1e-300)
