"""nacnet.timing (issue 25): exclusive per-stage times against hand-built nestings of known
durations (a fake clock: exact, whatever the machine's load), the disabled path, the estimation
path's stages, and ``--verbose``. No test asserts a real duration."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from nacnet import NACNet, estimate_relative_pose, timing
from nacnet.cli import main
from nacnet.commands.demo import DEMO_DIR
from nacnet.pretrained import save_weights
from nacnet.timing import begin, end, record, stage, summary


class _Clock:
    """A fake ``time`` module for :mod:`nacnet.timing`: ``perf_counter`` returns a clock that
    only :meth:`spend` advances, so stage times are exact (no sleeping, no load dependence)."""

    def __init__(self) -> None:
        self.now = 1000.0

    def perf_counter(self) -> float:
        return self.now

    def spend(self, ms: float) -> None:
        self.now += ms / 1e3


@pytest.fixture()
def clock(monkeypatch: pytest.MonkeyPatch) -> _Clock:
    c = _Clock()
    monkeypatch.setattr(timing, "time", c)
    return c


def _make(clock: _Clock):
    @stage("inner")
    def inner(ms: float) -> int:
        clock.spend(ms)
        return 7

    @stage("outer")
    def outer(ms_own: float, ms_inner: float) -> int:
        clock.spend(ms_own / 2)
        r = inner(ms_inner) + 1
        clock.spend(ms_own / 2)
        return r

    @stage("failing")
    def failing(ms: float) -> None:
        clock.spend(ms)
        raise RuntimeError("boom")

    return inner, outer, failing


def test_exclusive_times_of_nested_stages(clock: _Clock) -> None:
    inner, outer, failing = _make(clock)
    with record() as rec:
        assert outer(50, 100) == 8
        assert inner(20) == 7
        clock.spend(30)  # unmarked
        with pytest.raises(RuntimeError):
            failing(5)  # a stage that raises is still counted, and its frame popped
        assert outer(10, 1) == 8
    # outer: its own time only (the inner calls are subtracted); inner accumulates three calls
    assert rec["outer"] == pytest.approx(60, abs=1e-6)
    assert rec["inner"] == pytest.approx(121, abs=1e-6)
    assert rec["failing"] == pytest.approx(5, abs=1e-6)
    assert rec.calls == {"outer": 2, "inner": 3, "failing": 1}
    assert list(rec) == ["inner", "outer", "failing"]  # first-finished order
    assert rec.total_ms == pytest.approx(216, abs=1e-6)
    text = summary(rec)
    lines = text.splitlines()
    assert lines[0] == "time per stage:"
    assert "(3 calls)" in text and "(2 calls)" in text
    other = lines[-2].split()
    total = lines[-1].split()
    assert other[0] == "other" and float(other[1]) == pytest.approx(30, abs=0.05)
    assert total[0] == "total" and float(total[1]) == pytest.approx(216, abs=0.05)
    pct = {ln.split()[0]: float(ln.split()[3]) for ln in lines[1:-1]}
    assert pct["inner"] == pytest.approx(100 * 121 / 216, abs=0.05)


def test_disabled_outside_record_and_begin_end(clock: _Clock) -> None:
    inner, outer, _ = _make(clock)
    assert outer(1, 1) == 8  # no record open: plain calls
    assert timing._ACTIVE is None
    rec = begin()
    inner(10)
    clock.spend(4)
    end(rec)
    inner(3)  # after end(): not recorded
    assert rec.calls == {"inner": 1} and rec["inner"] == pytest.approx(10)
    assert rec.total_ms == pytest.approx(14)
    assert timing._ACTIVE is None
    with record() as a:  # nested records: the inner one collects, the outer resumes
        inner(1)
        with record() as b:
            inner(2)
        inner(4)
    assert b.calls == {"inner": 1} and b["inner"] == pytest.approx(2)
    assert a.calls == {"inner": 2} and a["inner"] == pytest.approx(5)
    assert a.total_ms == pytest.approx(7)
    assert timing._ACTIVE is None


def test_wrapper_keeps_name_and_result() -> None:
    @stage("x")
    def f(a: int, *, b: int = 2) -> tuple[int, int]:
        """doc"""
        return a, b

    assert f.__name__ == "f" and f.__doc__ == "doc"
    assert f(1, b=3) == (1, 3)
    with record() as rec:
        assert f(1) == (1, 2)
    assert rec.calls == {"x": 1} and rec["x"] >= 0.0


def test_estimation_path_stages() -> None:
    torch.manual_seed(0)
    model = NACNet(dim=16, num_res_blocks=1, num_nac_blocks=2).eval()
    rng = np.random.default_rng(0)
    k0, k1 = rng.uniform(0, 640, (300, 2)), rng.uniform(0, 480, (300, 2))
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    with record() as rec:
        estimate_relative_pose(k0, k1, K, K, model=model)
    for name in (
        "input checks",
        "network",
        "weighted eight-point",
        "pose: decompose E + cheirality",
        "Sampson distances",
        "degeneracy checks",
        "result building",
    ):
        assert name in rec, name
    assert rec.calls["weighted eight-point"] == 2  # one per NAC block
    assert sum(rec.values()) <= rec.total_ms + 1e-6


def test_cli_verbose_prints_stages(tmp_path, capsys) -> None:
    torch.manual_seed(0)
    w = save_weights(NACNet(dim=16, num_res_blocks=1, num_nac_blocks=2), tmp_path / "tiny.pt")
    img0, img1 = DEMO_DIR / "castle_0003.jpg", DEMO_DIR / "castle_0006.jpg"
    rc = main(["estimate", str(img0), str(img1), "--weights", str(w), "--K0", "919.8 921.8 506.6 335.4", "--verbose"])
    out = capsys.readouterr().out
    assert rc in (0, 1)
    assert "time per stage" in out and "SIFT matching" in out and "network" in out and "total" in out
    rc = main(["estimate", str(img0), str(img1), "--weights", str(w), "--K0", "919.8 921.8 506.6 335.4"])
    assert "time per stage" not in capsys.readouterr().out


def test_first_estimate_does_not_import_torch_onnx() -> None:
    """The eight-point's export check reads torch.onnx only once something imported it: its first
    import cost ~0.5 s of every process's first estimate (issue 25). Fresh interpreter."""
    import subprocess
    import sys

    code = (
        "import sys, numpy as np, torch\n"
        "from nacnet import NACNet, estimate_relative_pose\n"
        "torch.manual_seed(0)\n"
        "m = NACNet(dim=16, num_res_blocks=1, num_nac_blocks=2).eval()\n"
        "rng = np.random.default_rng(0)\n"
        "K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])\n"
        "r = estimate_relative_pose(rng.uniform(0, 640, (300, 2)), rng.uniform(0, 480, (300, 2)), K, K, model=m)\n"
        "assert 'torch.onnx' not in sys.modules, 'torch.onnx was imported'\n"
        "from nacnet.geometry.solver import _exporting\n"
        "assert _exporting() is False\n"
        "print('ok')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, check=False)
    assert out.returncode == 0 and out.stdout.strip().endswith("ok"), out.stderr[-2000:]


def test_exporting_sees_an_onnx_export(monkeypatch: pytest.MonkeyPatch) -> None:
    import torch.onnx

    from nacnet.geometry import solver

    assert solver._exporting() is False
    monkeypatch.setattr(torch.onnx, "is_in_onnx_export", lambda: True)
    assert solver._exporting() is True
