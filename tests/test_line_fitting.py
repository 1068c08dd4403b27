"""examples/line_fitting.py (paper Fig. 2) runs, denoises and saves its figure."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import numpy as np

SCRIPT = Path(__file__).resolve().parents[1] / "examples" / "line_fitting.py"


def test_line_fitting_quick(tmp_path):
    out = tmp_path / "fig" / "lines.png"
    proc = subprocess.run(
        [sys.executable, str(SCRIPT), "--quick", "--out", str(out), "--eval-sets", "20"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    m = re.search(r"before ([0-9.]+)\s+after ([0-9.]+)", proc.stdout)
    assert m, proc.stdout
    before, after = float(m.group(1)), float(m.group(2))
    # inlier noise is N(0, 0.02^2) per axis: mean |distance to the line| = 0.02 sqrt(2 / pi)
    assert abs(before - 0.02 * np.sqrt(2 / np.pi)) < 0.002
    assert after < 0.95 * before
    # inlier F1 measured 0.460 (--quick, seeded; AMD EPYC CPU); labelling every point an inlier
    # scores 2 * 0.1 / 1.1 = 0.18 (100 inliers of 1000). Bound: the measurement / 1.5 = 0.31.
    f1 = float(re.search(r"F1 ([0-9.]+)", proc.stdout).group(1))
    assert 0.460 / 1.5 < f1 <= 1.0, f1
    assert out.is_file() and out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not list(out.parent.glob(".*tmp*"))


def test_line_fitting_data_geometry():
    sys.path.insert(0, str(SCRIPT.parent))
    try:
        import line_fitting as lf
    finally:
        sys.path.remove(str(SCRIPT.parent))
    d = lf.sample_sets(np.random.default_rng(0), 4)
    assert d["x"].shape == (4, 1000, 2) and d["inlier"].sum(1).tolist() == [100] * 4
    assert np.abs(d["x"]).max() <= 1.0 + 0.2
    # noise-free points are on the line, and outliers are their own clean points
    res_clean = lf.line_residual(d["clean"].astype(np.float64), d["normal"], d["rho"])
    assert res_clean[d["inlier"]].max() < 1e-5
    np.testing.assert_array_equal(d["clean"][~d["inlier"]], d["x"][~d["inlier"]])
    # clean inliers lie on the chord inside the square, up to the noise along the line
    assert np.abs(d["clean"][d["inlier"]]).max() <= 1.0 + 5 * lf.NOISE_SIGMA
