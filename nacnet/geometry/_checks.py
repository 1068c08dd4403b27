"""Input validation shared by the geometry functions (readable errors instead of torch crashes)."""

from __future__ import annotations

import torch


def check_tensor(t: object, name: str, trailing: tuple[int, ...]) -> torch.Tensor:
    """Return ``t`` if it is a floating tensor whose last dims equal ``trailing``.

    Raises ``ValueError`` naming the argument and the expected shape otherwise.
    """
    if not torch.is_tensor(t):
        raise ValueError(f"{name}: expected a torch.Tensor, got {type(t).__name__}")
    if not (t.is_floating_point()):
        raise ValueError(f"{name}: expected a floating-point tensor (float32/float64), got {t.dtype}")
    if t.dim() < len(trailing) or tuple(t.shape[t.dim() - len(trailing) :]) != trailing:
        exp = "(..., " + ", ".join(str(s) for s in trailing) + ")"
        raise ValueError(f"{name}: expected shape {exp}, got {tuple(t.shape)}")
    return t


def check_points(x: object, name: str, dim: int) -> torch.Tensor:
    """Check a ``(..., N, dim)`` floating tensor."""
    if not torch.is_tensor(x):
        raise ValueError(f"{name}: expected a torch.Tensor of shape (B, N, {dim}), got {type(x).__name__}")
    if not x.is_floating_point():
        raise ValueError(f"{name}: expected a floating-point tensor (float32/float64), got {x.dtype}")
    if x.dim() < 2 or x.shape[-1] != dim:
        raise ValueError(f"{name}: expected shape (B, N, {dim}) or (N, {dim}), got {tuple(x.shape)}")
    return x


def check_batch(a: torch.Tensor, b: torch.Tensor, name_a: str, name_b: str, dims_a: int, dims_b: int) -> None:
    """Check that the batch dims (all but the last ``dims_*``) of two tensors broadcast."""
    ba, bb = a.shape[: a.dim() - dims_a], b.shape[: b.dim() - dims_b]
    try:
        broadcast_shapes(ba, bb)
    except ValueError:
        raise ValueError(f"{name_a} has batch shape {tuple(ba)} but {name_b} has batch shape {tuple(bb)}") from None


def broadcast_shapes(*shapes: tuple[int, ...]) -> tuple[int, ...]:
    """Broadcast shape of ``shapes`` (numpy rules); ``ValueError`` if they do not broadcast.

    (``torch.broadcast_shapes`` imports sympy on first use, a 2 s delay in the first call.)"""
    nd = max((len(s) for s in shapes), default=0)
    out = []
    for i in range(nd):
        dims = {s[len(s) - nd + i] for s in shapes if len(s) - nd + i >= 0} - {1}
        if len(dims) > 1:
            raise ValueError(f"shapes {[tuple(s) for s in shapes]} do not broadcast")
        out.append(dims.pop() if dims else 1)
    return tuple(out)
