"""Torch intra-op threads of nacnet's estimation calls (``docs/usage.md``, "Threads on a shared
machine"): :func:`inference_threads` is the policy, :func:`bounded_threads` applies a resolved
count for the duration of a call and restores the caller's setting."""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator

import torch

__all__ = ["THREADS_ENV", "bounded_threads", "inference_threads"]

THREADS_ENV = "NACNET_THREADS"
_STARTUP_THREADS = torch.get_num_threads()  # torch's setting when nacnet's inference layer was imported
_THREADS_ACTIVE = False  # inside a nacnet estimation call (nested calls keep the outer setting)


def inference_threads() -> int:
    """Torch intra-op threads that nacnet's estimation calls run with (0: torch's own setting).

    - ``NACNET_THREADS`` in the environment: that number (0 = leave torch's setting alone);
    - else, if the caller chose a thread count (``torch.set_num_threads`` after importing nacnet,
      or ``OMP_NUM_THREADS`` / ``MKL_NUM_THREADS`` set): that choice (0);
    - else 1: one pair is too little work for OpenMP threads to pay off on a CPU, and their
      spin-waiting slows a call down on a machine where another process is busy
      (``docs/inference-notes.md``).
    The setting is applied for the duration of the call only and restored afterwards, so a
    caller's ``torch.set_num_threads`` is never changed.

    Raises:
        ValueError: ``NACNET_THREADS`` is not a non-negative integer.
    """
    env = os.environ.get(THREADS_ENV, "").strip()
    if env:
        try:
            n = int(env)
        except ValueError:
            raise ValueError(
                f"NACNET_THREADS: expected a number of threads (0 = torch's setting), got {env!r}"
            ) from None
        if n < 0:
            raise ValueError(f"NACNET_THREADS: expected >= 0, got {n}")
        return n
    if (
        torch.get_num_threads() != _STARTUP_THREADS
        or os.environ.get("OMP_NUM_THREADS")
        or os.environ.get("MKL_NUM_THREADS")
    ):
        return 0
    return 1


@contextlib.contextmanager
def bounded_threads(n: int) -> Iterator[None]:
    """Run the block with ``n`` torch threads (0: torch's setting), restoring the caller's count.
    Inside another such block (a nested estimation call) the outer setting is kept."""
    global _THREADS_ACTIVE
    if _THREADS_ACTIVE:
        yield
        return
    before = torch.get_num_threads()
    change = n > 0 and n != before
    _THREADS_ACTIVE = True
    try:
        if change:
            torch.set_num_threads(n)
        yield
    finally:
        _THREADS_ACTIVE = False
        if change:
            torch.set_num_threads(before)
