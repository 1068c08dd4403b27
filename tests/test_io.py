import os

import pytest

from nacnet.io import atomic_path, atomic_write_text


def test_atomic_write_replaces_and_leaves_no_temp(tmp_path):
    p = tmp_path / "sub" / "a.txt"
    atomic_write_text(p, "one")
    atomic_write_text(p, "two", fsync=True)
    assert p.read_text() == "two"
    assert sorted(os.listdir(p.parent)) == ["a.txt"]
    umask = os.umask(0)
    os.umask(umask)
    assert (p.stat().st_mode & 0o777) == (0o666 & ~umask)


def test_failed_write_keeps_previous_version(tmp_path):
    p = tmp_path / "a.txt"
    atomic_write_text(p, "good")
    with pytest.raises(OSError, match="disk full"):
        with atomic_path(p) as tmp:
            tmp.write_text("half")
            raise OSError(28, "disk full")
    assert p.read_text() == "good"
    assert sorted(os.listdir(tmp_path)) == ["a.txt"]
