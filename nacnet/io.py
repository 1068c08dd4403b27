"""Atomic file writes: a temp file in the destination's folder, then ``os.replace``.

A reader never sees a half-written file, and an interrupted or failed write (disk full, a
crash, Ctrl-C) leaves the previous version of the file intact and no temp file behind.
:func:`check_output_path` / :func:`check_output_dir` tell before any work whether an output can
be written (the commands' ``--json``, ``--out``, ...).
"""

from __future__ import annotations

import os
import tempfile
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


@contextmanager
def atomic_path(path: str | os.PathLike, *, fsync: bool = False) -> Iterator[Path]:
    """Context manager yielding a temporary path to write; on success it replaces ``path``.

    The temp file is created empty in ``path``'s folder (created if needed) with the usual
    permissions (``0o666`` minus the umask). With ``fsync`` the data are flushed to disk before
    the rename (for checkpoints that must survive a power loss). On any exception the temp file
    is removed and the exception propagates.
    """
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.parent / f".{p.name}.{os.getpid()}.{uuid.uuid4().hex[:12]}.tmp"
    os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
    try:
        yield tmp
        if fsync:
            fd = os.open(tmp, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        os.replace(tmp, p)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


def atomic_write_bytes(path: str | os.PathLike, data: bytes, *, fsync: bool = False) -> Path:
    """Write ``data`` to ``path`` atomically. Returns the path."""
    with atomic_path(path, fsync=fsync) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def atomic_write_text(path: str | os.PathLike, text: str, *, fsync: bool = False) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically. Returns the path."""
    return atomic_write_bytes(path, text.encode("utf-8"), fsync=fsync)


def check_output_path(path: str | os.PathLike | None, what: str) -> Path | None:
    """Fail before any work if an output file cannot be written: its folder is created (as the
    write would) and a temporary file is made and removed there. ``what`` names the option in
    the error (``OSError`` subclasses: ``IsADirectoryError``, ``PermissionError``, ...). None
    stays None."""
    if path is None:
        return None
    p = Path(path).expanduser()
    if p.is_dir():
        raise IsADirectoryError(f"{what}: expected a file name, got a directory: {p}")
    _check_writable_dir(p.parent if str(p.parent) else Path("."), what, p)
    return p


def check_output_dir(path: str | os.PathLike, what: str) -> Path:
    """Fail before any work if an output folder cannot be created or written into (as
    :func:`check_output_path`; ``NotADirectoryError`` for a file in the way)."""
    p = Path(path).expanduser()
    if p.exists() and not p.is_dir():
        raise NotADirectoryError(f"{what}: not a folder: {p}")
    _check_writable_dir(p, what, p)
    return p


def _check_writable_dir(folder: Path, what: str, target: Path) -> None:
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError as exc:
        reason = exc.strerror or str(exc)
        if isinstance(exc, (FileExistsError, NotADirectoryError)):
            reason = "a parent of it is a file, not a folder"
        raise type(exc)(f"{what}: cannot write {target}: {reason}") from None
