"""``nacnet estimate`` and ``nacnet demo`` end to end, and the CLI's hostile inputs (issue 6).

The success path runs the shipped default weights (issue 27): ``nacnet estimate`` and ``nacnet demo``
on pairs with true ground truth must succeed, with errors under a bound stated from the
measurement, and the error they print / write must equal one the test recomputes (numpy) from
the pose they report and the ground truth of the pairs file. The input-handling tests use a tiny
random-init model (``--weights PATH``) to stay fast; there the exit code must agree with the
JSON's ``success``. The demo's OpenCV RANSAC row checks the bundled pair's intrinsics and ground
truth independently (it must be accurate).
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from helpers import write_odd_images

from nacnet import NACNet
from nacnet.cli import main
from nacnet.commands.demo import DEMO_DIR
from nacnet.commands.estimate import approximate_intrinsics, exif_focal_35mm, parse_intrinsics
from nacnet.pretrained import save_weights

DEMO0 = DEMO_DIR / "castle_0003.jpg"
DEMO1 = DEMO_DIR / "castle_0006.jpg"
DEMO_K = "919.8266667 921.8365625 506.5633333 335.4339502"


@pytest.fixture(scope="module")
def weights(tmp_path_factory) -> Path:
    torch.manual_seed(0)
    return save_weights(NACNet(dim=16, num_res_blocks=1, num_nac_blocks=2), tmp_path_factory.mktemp("w") / "tiny.pt")


def run_cli(capsys, *argv: str) -> tuple[int, str, list[str]]:
    rc = main([str(a) for a in argv])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err.strip().splitlines()


# nacnet-cpu-v5 (the default, with the default refinement), measured (AMD EPYC, torch 2.16 CPU):
# the bundled demo pair 0.100 / 0.087 deg (rotation / translation), lund_door line 1 0.031 /
# 0.270 deg, the same pair listed swapped 0.057 / 0.114 deg (the paper's linear pose, printed
# below it: 0.475 / 2.365, 0.061 / 0.783, 0.140 / 2.295). Bounds: 2x the measurement.
MEASURED_DEG = {"demo": (0.100, 0.087), "lund": (0.031, 0.270), "lund_swapped": (0.057, 0.114)}
FACTOR = 2.0
PRINTED = re.compile(r"pose error vs ground truth \((.+)\): rotation (\d+\.\d{3}) deg, translation (\d+\.\d{3}) deg")


def _check_reported_error(out: str, res: dict, gt: dict, case: str) -> tuple[float, float]:
    """The printed and JSON pose errors equal the ones recomputed here from the reported pose."""
    from helpers import pose_errors_deg_np

    assert res["success"] and res["reason"] == "", res["reason"]
    eR, et = pose_errors_deg_np(np.array(res["R"]), np.array(res["t"]), gt["R"], gt["t"])
    (m,) = PRINTED.findall(out)
    assert abs(float(m[1]) - eR) <= 5.1e-4 and abs(float(m[2]) - et) <= 5.1e-4, (m, eR, et)
    js = res["ground_truth"]
    assert abs(js["err_R_deg"] - eR) < 1e-6 and abs(js["err_t_deg"] - et) < 1e-6, (js, eR, et)
    bound = tuple(FACTOR * v for v in MEASURED_DEG[case])
    assert eR < bound[0] and et < bound[1], (case, eR, et, bound)
    return eR, et


def test_estimate_default_weights_on_the_demo_pair(tmp_path, capsys):
    from helpers import demo_ground_truth

    gt = demo_ground_truth()
    js, png = tmp_path / "out" / "r.json", tmp_path / "out" / "r.png"
    rc, out, err = run_cli(
        capsys, "estimate", DEMO0, DEMO1, "--pairs", DEMO_DIR / "pairs.txt", "--json", js, "--viz", png
    )
    assert rc == 0 and err == [], err
    res = json.loads(js.read_text())
    assert res["num_matches"] == 2000 == len(res["matches"]["kpts0"]) == len(res["matches"]["inliers"])
    assert res["num_inliers"] == sum(res["matches"]["inliers"]) and f"inliers: {res['num_inliers']} / 2000" in out
    assert np.isclose(np.linalg.norm(res["t"]), 1.0) and "R =" in out
    assert np.allclose(res["K0"], gt["K0"]) and np.allclose(res["K1"], gt["K1"])
    _check_reported_error(out, res, gt, "demo")
    img = cv2.imread(str(png))
    assert img is not None and img.shape[1] > img.shape[0]


def test_estimate_default_weights_on_shared_pair_with_gt(shared_data, tmp_path, capsys):
    from helpers import pairs_line_ground_truth

    d = Path(shared_data) / "lund_door"
    gt = pairs_line_ground_truth(d / "pairs.txt", 0)
    img0, img1 = d / "images" / "DSC_0001.jpg", d / "images" / "DSC_0002.jpg"
    assert (gt["img0"], gt["img1"]) == (img0, img1)
    js = tmp_path / "r.json"
    rc, out, err = run_cli(capsys, "estimate", img0, img1, "--pairs", d / "pairs.txt", "--json", js)
    assert rc == 0 and err == [], err
    assert "pairs.txt, line 1)" in out and "intrinsics: from" in out
    _check_reported_error(out, json.loads(js.read_text()), gt, "lund")
    # the same pair listed swapped: the pose is inverted (T_1to0 = T_0to1^-1), K swapped
    rc, out, err = run_cli(capsys, "estimate", img1, img0, "--pairs", d / "pairs.txt", "--json", js)
    assert rc == 0 and "listed swapped; pose inverted" in out
    inv = dict(gt, R=gt["R"].T, t=-gt["R"].T @ gt["t"], K0=gt["K1"], K1=gt["K0"])
    _check_reported_error(out, json.loads(js.read_text()), inv, "lund_swapped")


def _rc_agrees(rc: int, js: Path, err: list[str]) -> dict:
    """Exit code 0 with a pose, 1 with one 'no pose: <reason>' line on stderr (tiny random model)."""
    res = json.loads(js.read_text())
    if res["success"]:
        assert rc == 0 and res["R"] is not None and np.isclose(np.linalg.norm(res["t"]), 1.0), (rc, err)
    else:
        assert rc == 1 and res["R"] is None and res["reason"], (rc, res["reason"])
        assert err == [f"nacnet estimate: no pose: {res['reason']}"], err
    return res


def test_estimate_demo_pair_K_and_exif_fallback(weights, tmp_path, capsys):
    js = tmp_path / "r.json"
    rc, out, err = run_cli(capsys, "estimate", DEMO0, DEMO1, "--weights", weights, "--K0", DEMO_K, "--json", js)
    assert "intrinsics: from --K0/--K1 (--K1 = --K0)" in out
    res = _rc_agrees(rc, js, err)
    assert np.allclose(res["K0"], [[919.8266667, 0, 506.5633333], [0, 921.8365625, 335.4339502], [0, 0, 1]])
    kfile = tmp_path / "K.txt"
    kfile.write_text("919.8266667 0 506.5633333\n0 921.8365625 335.4339502\n0 0 1\n")
    rc, out, err = run_cli(
        capsys, "estimate", DEMO0, DEMO1, "--weights", weights, "--K0", kfile, "--K1", kfile, "--json", js
    )
    assert "from --K0/--K1" in out and np.allclose(_rc_agrees(rc, js, err)["K1"], res["K0"])
    rc, out, err = run_cli(capsys, "estimate", DEMO0, DEMO1, "--weights", weights, "--json", js)
    assert "no EXIF focal length: assumed f = 1.2 * max(w, h) = 1228.8 px" in out
    assert np.allclose(_rc_agrees(rc, js, err)["K0"], [[1228.8, 0, 511.5], [0, 1228.8, 341.0], [0, 0, 1]])


def test_parse_intrinsics_and_exif(tmp_path):
    K = parse_intrinsics("500 510 320 240", "--K0")
    assert np.allclose(K, [[500, 0, 320], [0, 510, 240], [0, 0, 1]])
    assert np.allclose(parse_intrinsics("[[500, 0, 1], [0, 500, 2], [0, 0, 1]]", "--K0")[:, 2], [1, 2, 1])
    for bad, match in (
        ("500 320 240", "got 3"),
        ("500 500 320 x", "no such file"),
        ("-5 5 1 1", "positive"),
        ("nan 5 1 1", "NaN"),
    ):
        with pytest.raises((ValueError, FileNotFoundError), match=match):
            parse_intrinsics(bad, "--K0")
    # EXIF 35 mm-equivalent focal: f_px = f35 / 36 * max(w, h), principal point at the centre
    from PIL import Image

    p = tmp_path / "exif.jpg"
    im = Image.fromarray(np.zeros((300, 400, 3), np.uint8))
    exif = Image.Exif()
    exif.get_ifd(0x8769)[0xA405] = 28
    im.save(p, exif=exif)
    assert exif_focal_35mm(p) == 28.0
    K, note = approximate_intrinsics(p, (400, 300))
    assert np.allclose(K, [[28 / 36 * 400, 0, 199.5], [0, 28 / 36 * 400, 149.5], [0, 0, 1]])
    assert "EXIF" in note and "f35 / 36" in note
    plain = tmp_path / "plain.png"
    cv2.imwrite(str(plain), np.zeros((30, 40), np.uint8))
    K, note = approximate_intrinsics(plain, (40, 30))
    assert K[0, 0] == pytest.approx(48.0) and "no EXIF" in note


def _write_images(tmp_path: Path) -> dict[str, Path]:
    """Hostile image files; the good ones are derived from the bundled pair."""
    src = cv2.resize(cv2.imread(str(DEMO0)), (400, 267), interpolation=cv2.INTER_AREA)
    files = {"small": tmp_path / "small.jpg"}
    cv2.imwrite(str(files["small"]), src)
    files["empty"] = tmp_path / "empty.jpg"
    files["empty"].write_bytes(b"")
    data = DEMO0.read_bytes()
    files["truncated"] = tmp_path / "truncated.jpg"
    files["truncated"].write_bytes(data[: len(data) // 3])
    files["text"] = tmp_path / "notes.png"
    files["text"].write_text("this is not an image\n")
    files["dir"] = tmp_path / "a_folder"
    files["dir"].mkdir()
    files.update(write_odd_images(tmp_path, src))
    return files


@pytest.mark.parametrize(
    "kind, match",
    [
        ("missing", "image not found"),
        ("empty", "empty"),
        ("truncated", "truncated"),
        ("text", "could not decode"),
        ("dir", "not a file"),
    ],
)
def test_estimate_bad_images_one_line_exit_2(weights, tmp_path, capsys, kind, match):
    files = _write_images(tmp_path)
    bad = files.get(kind, tmp_path / "missing.jpg")
    rc, out, err = run_cli(capsys, "estimate", bad, DEMO1, "--weights", weights, "--K0", DEMO_K)
    assert rc == 2
    assert len(err) == 1 and err[0].startswith("nacnet estimate: error:") and match in err[0], err
    assert "Traceback" not in out


@pytest.mark.parametrize("kind", ["gray", "rgba", "16bit"])
def test_estimate_image_formats(weights, tmp_path, capsys, kind):
    files = _write_images(tmp_path)
    rc, out, err = run_cli(
        capsys,
        "estimate",
        files[kind],
        files["small"],
        "--weights",
        weights,
        "--K0",
        "360 360 199.5 133",
        "--viz",
        tmp_path / "v.png",
        "--json",
        tmp_path / "v.json",
    )
    n = _rc_agrees(rc, tmp_path / "v.json", err)["num_matches"]
    assert n > 100 and f"matches: {n}" in out and (tmp_path / "v.png").is_file()


def test_estimate_tiny_image(weights, tmp_path, capsys):
    files = _write_images(tmp_path)
    rc, out, err = run_cli(
        capsys,
        "estimate",
        files["tiny"],
        files["tiny"],
        "--weights",
        weights,
        "--K0",
        "20 20 7.5 7.5",
        "--json",
        tmp_path / "t.json",
    )
    assert rc == 1 and len(err) == 1 and "match(es)" in err[0]
    assert json.loads((tmp_path / "t.json").read_text())["success"] is False


def test_estimate_huge_image_is_resized_with_a_note(weights, tmp_path, capsys):
    """8000 x 6000 (a smooth gradient: cheap to write). SIFT on the default 4096 px copy takes
    ~5-12 s on this 2-core machine, so the test lowers --max-size; the code path is the same."""
    big = tmp_path / "huge.jpg"
    g = np.linspace(0, 255, 8000, dtype=np.float32)[None, :].repeat(6000, 0).astype(np.uint8)
    cv2.imwrite(str(big), g, [cv2.IMWRITE_JPEG_QUALITY, 50])
    rc, out, err = run_cli(
        capsys,
        "estimate",
        big,
        DEMO1,
        "--weights",
        weights,
        "--no-cache",
        "--max-size",
        "1024",
        "--json",
        tmp_path / "h.json",
    )
    _rc_agrees(rc, tmp_path / "h.json", err)
    assert "note: image0 is 8000x6000 px: SIFT ran on a copy resized to 1024 px long side" in out
    assert json.loads((tmp_path / "h.json").read_text())["image_size0"] == [8000, 6000]


def test_estimate_user_errors(weights, tmp_path, capsys):
    cases = [
        (["--K0", "1 2 3"], "expected 4 numbers"),
        (["--K0", "0 500 10 10"], "singular"),
        (["--K1", DEMO_K], "--K1 given without --K0"),
        (["--pairs", tmp_path / "nope.txt"], "pairs file not found"),
        (["--weights", tmp_path / "nope.pt"], "weights file not found"),
        (["--device", "cuda:7"] if not torch.cuda.is_available() else ["--device", "bogus"], "--device"),
        (["--viz", tmp_path], "directory"),
    ]
    for extra, match in cases:
        args = ["estimate", DEMO0, DEMO1] + (["--weights", weights] if "--weights" not in extra else []) + extra
        rc, _, err = run_cli(capsys, *args)
        assert rc == 2 and len(err) == 1 and match in err[0], (extra, err)
    pairs = tmp_path / "pairs.txt"
    pairs.write_text((DEMO_DIR / "pairs.txt").read_text().replace("castle_0003.jpg", "other.jpg"))
    rc, _, err = run_cli(capsys, "estimate", DEMO0, DEMO1, "--weights", weights, "--pairs", pairs)
    assert rc == 2 and "no line lists" in err[0]


def test_estimate_without_shipped_weights(monkeypatch, tmp_path, capsys):
    import nacnet.inference.models as api  # the model cache (was nacnet.api._MODEL_CACHE)
    import nacnet.pretrained as pretrained

    monkeypatch.setattr(pretrained, "WEIGHTS_DIR", tmp_path)
    monkeypatch.setattr(api, "_MODEL_CACHE", {})
    rc, _, err = run_cli(capsys, "estimate", DEMO0, DEMO1)
    assert rc == 2 and len(err) == 1 and "not installed in this build" in err[0] and "--weights PATH" in err[0]


# ----------------------------------------------------------------------------------------------
# demo


def test_demo_assets():
    from nacnet.data.image_pairs import read_pairs_file

    (pair,) = read_pairs_file(DEMO_DIR / "pairs.txt")
    assert pair.path0 == DEMO0 and pair.path1 == DEMO1
    for p in (DEMO0, DEMO1):
        assert p.stat().st_size < 300_000
        assert cv2.imread(str(p)).shape == (683, 1024, 3)
    readme = (DEMO_DIR / "README.md").read_text()
    for needed in ("Source", "Licence", "free for research use", "Strecha", "CVPR 2008", "Ground truth"):
        assert needed in readme


def test_demo_default_weights_reports_the_true_error(tmp_path, capsys):
    """``nacnet demo`` (shipped default): success, and the error it prints and writes equals the
    one recomputed here from the README path's pose (same matches, model and seed) and the GT."""
    from helpers import demo_ground_truth, pose_errors_deg_np

    import nacnet

    out_dir = tmp_path / "demo"
    rc, out, err = run_cli(capsys, "demo", "--out", out_dir)
    assert rc == 0 and err == [], err
    assert "pose error vs ground truth" in out and "OpenCV RANSAC (0.5 px" in out
    res = json.loads((out_dir / "demo.json").read_text())
    # independent check of the bundled K and ground truth: OpenCV RANSAC is accurate on this pair
    assert (
        res["opencv_ransac"]["success"]
        and max(res["opencv_ransac"]["err_R_deg"], res["opencv_ransac"]["err_t_deg"]) < 2.0
    )
    gt = demo_ground_truth()
    m = nacnet.match_images(gt["img0"], gt["img1"])
    api = nacnet.estimate_relative_pose(
        m["kpts0"],
        m["kpts1"],
        gt["K0"],
        gt["K1"],
        model=nacnet.load_pretrained(),
        ratios=m["ratios"],
        mutual=m["mutual"],
    )
    eR, et = pose_errors_deg_np(api["R"], api["t"], gt["R"], gt["t"])
    nac = res["nacnet"]
    assert nac["weights"] == "nacnet-cpu-v5" and nac["success"] and nac["reason"] == ""
    assert nac["num_inliers"] == api["num_inliers"]
    assert abs(nac["err_R_deg"] - eR) < 1e-6 and abs(nac["err_t_deg"] - et) < 1e-6, (nac, eR, et)
    label = "nacnet refined (default)" if api["refined"] else "nacnet (nacnet-cpu-v5, all matches)"
    (row,) = [ln for ln in out.splitlines() if ln.strip().startswith(label)]
    pR, pt, pn = row.split(")")[-1].split()[:3]
    assert abs(float(pR) - eR) <= 5.1e-4 and abs(float(pt) - et) <= 5.1e-4 and int(pn) == api["num_inliers"], row
    bound = tuple(FACTOR * v for v in MEASURED_DEG["demo"])
    assert eR < bound[0] and et < bound[1], (eR, et, bound)
    # issue 28 / 26: the refined and the linear (paper) errors from one call, and the quality line
    assert nac["refined"] == api["refined"] and abs(nac["quality"] - api["quality"]) < 1e-9
    eRl, etl = pose_errors_deg_np(api["R_linear"], api["t_linear"], gt["R"], gt["t"])
    assert abs(nac["err_R_linear_deg"] - eRl) < 1e-6 and "quality:" in out
    if nac["refined"]:
        assert "nacnet refined (default)" in out and "nacnet linear (paper, --no-refine)" in out
    png = cv2.imread(str(out_dir / "demo.png"))
    assert png is not None and png.shape[1] > 1000


def test_python_m_nacnet_demo_help():
    import subprocess
    import sys

    repo = Path(__file__).resolve().parents[1]
    proc = subprocess.run(
        [sys.executable, "-m", "nacnet", "demo", "--help"],
        capture_output=True,
        text=True,
        cwd=repo,
        env={**os.environ, "PYTHONPATH": str(repo)},
        timeout=120,
    )
    assert proc.returncode == 0 and "--weights" in proc.stdout and "--out" in proc.stdout


def test_missing_image_is_reported_before_torch_is_imported(tmp_path):
    """`nacnet estimate /missing ...` answers at once: the path check runs before the heavy imports."""
    import subprocess
    import sys

    code = (
        "import sys\nfrom nacnet.cli import main\n"
        "try:\n    rc = main(['estimate', sys.argv[1], sys.argv[1]])\nexcept SystemExit as e:\n    rc = e.code\n"
        "print(rc, 'torch' in sys.modules)"
    )
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    proc = subprocess.run(
        [sys.executable, "-c", code, str(tmp_path / "missing.jpg")],
        capture_output=True,
        text=True,
        timeout=120,
        env=env,
    )
    assert proc.stdout.split() == ["2", "False"], proc.stdout + proc.stderr
    assert proc.stderr.strip().splitlines() == [f"nacnet estimate: error: image not found: {tmp_path / 'missing.jpg'}"]
