"""Per-stage wall-clock timing of nacnet's estimation path (``nacnet estimate --verbose``, the
speed benchmark).

Functions of the path carry ``@stage("name")``; while no :func:`record` block is open they cost
one global lookup per call. Inside ``with record() as rec:`` every call of a marked function
adds its *exclusive* time (its own, less that of marked functions it calls) to ``rec[name]``,
in milliseconds, so the stages add up to the marked share of the total; the rest of the block's
time is what :func:`summary` reports as ``other``. On CUDA the stages are asynchronous: a
stage's time is then where the host waited, unless ``record(sync=True)``, which synchronizes
the device at every stage boundary (slower, but attributes the GPU time).

    from nacnet.timing import record, summary
    with record() as rec:
        nacnet.estimate_relative_pose(...)
    print(summary(rec))
"""

from __future__ import annotations

import contextlib
import functools
import time
from collections.abc import Callable, Iterator
from typing import Any, TypeVar

F = TypeVar("F", bound=Callable[..., Any])

_ACTIVE: Record | None = None  # the innermost open record (one per process: the CLI, a benchmark)


class Record(dict):
    """Stage name -> milliseconds (exclusive), in the order each stage first finished;
    ``total_ms`` is the wall time of the whole ``with record()`` block and ``calls`` counts the
    calls per stage."""

    def __init__(self, sync: bool = False) -> None:
        super().__init__()
        self.sync = sync
        self.total_ms = 0.0
        self.calls: dict[str, int] = {}
        self._stack: list[list[float]] = []  # per open stage: [start, child seconds]


def _sync() -> None:
    import torch

    if torch.cuda.is_available() and torch.cuda.is_initialized():
        torch.cuda.synchronize()


def stage(name: str) -> Callable[[F], F]:
    """Decorator: time every call of the function as stage ``name`` while a :func:`record` is open."""

    def deco(fn: F) -> F:
        @functools.wraps(fn)
        def wrapper(*args: Any, **kwargs: Any) -> Any:
            rec = _ACTIVE
            if rec is None:
                return fn(*args, **kwargs)
            if rec.sync:
                _sync()
            frame = [time.perf_counter(), 0.0]
            rec._stack.append(frame)
            try:
                return fn(*args, **kwargs)
            finally:
                if rec.sync:
                    _sync()
                rec._stack.pop()
                spent = time.perf_counter() - frame[0]
                if rec._stack:
                    rec._stack[-1][1] += spent
                rec[name] = rec.get(name, 0.0) + (spent - frame[1]) * 1e3
                rec.calls[name] = rec.calls.get(name, 0) + 1

        return wrapper  # type: ignore[return-value]

    return deco


@contextlib.contextmanager
def record(sync: bool = False) -> Iterator[Record]:
    """Collect the stage times of everything run inside the block into a :class:`Record`."""
    global _ACTIVE
    outer = _ACTIVE
    rec = Record(sync)
    _ACTIVE = rec
    t0 = time.perf_counter()
    try:
        yield rec
    finally:
        if sync:
            _sync()
        rec.total_ms = (time.perf_counter() - t0) * 1e3
        _ACTIVE = outer


def begin(sync: bool = False) -> Record:
    """Open a record without a ``with`` block (closed by :func:`end`): for a command that times
    several separate statements."""
    global _ACTIVE
    rec = Record(sync)
    rec._outer = _ACTIVE  # type: ignore[attr-defined]
    rec._t0 = time.perf_counter()  # type: ignore[attr-defined]
    _ACTIVE = rec
    return rec


def end(rec: Record) -> Record:
    """Close a record opened by :func:`begin` (its total: from ``begin``); returns it."""
    global _ACTIVE
    if rec.sync:
        _sync()
    rec.total_ms = (time.perf_counter() - rec._t0) * 1e3  # type: ignore[attr-defined]
    if _ACTIVE is rec:
        _ACTIVE = rec._outer  # type: ignore[attr-defined]
    return rec


def summary(rec: Record, title: str = "time per stage") -> str:
    """One line per stage, ``name  ms  (% of total)``, then ``other`` (unmarked time) and the
    total, as the CLI's ``--verbose`` prints it."""
    total = max(rec.total_ms, 1e-9)
    width = max([len(k) for k in rec] + [len("other"), len("total")])
    lines = [f"{title}:"]
    for k, v in rec.items():
        n = rec.calls.get(k, 1)
        lines.append(f"  {k:<{width}}  {v:8.1f} ms  {100 * v / total:5.1f} %" + (f"  ({n} calls)" if n > 1 else ""))
    other = rec.total_ms - sum(rec.values())
    lines.append(f"  {'other':<{width}}  {other:8.1f} ms  {100 * other / total:5.1f} %")
    lines.append(f"  {'total':<{width}}  {rec.total_ms:8.1f} ms")
    return "\n".join(lines)
