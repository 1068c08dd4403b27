"""``nacnet estimate`` and ``nacnet demo`` end to end, and the CLI's hostile inputs (issue 6).

A tiny random-init model (``--weights PATH``) keeps this fast; accuracy is not the point here, so
the checks are on the outputs: the pose (or the failure reason), the pose error vs the ground
truth being reported, the JSON and the PNG. The demo's OpenCV RANSAC row checks the bundled
pair's intrinsics and ground truth independently (it must be accurate).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from helpers import write_odd_images
from nacnet import NACNet
from nacnet.cli import main
from nacnet.commands.estimate import approximate_intrinsics, exif_focal_35mm, parse_intrinsics
from nacnet.commands.demo import DEMO_DIR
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


def test_estimate_on_shared_pair_with_gt(shared_data, weights, tmp_path, capsys):
    d = Path(shared_data) / "lund_door"
    if not (d / "pairs.txt").is_file():
        pytest.skip("lund_door not in the shared data")
    img0, img1 = d / "images" / "DSC_0001.jpg", d / "images" / "DSC_0002.jpg"
    js, png = tmp_path / "out" / "r.json", tmp_path / "out" / "r.png"
    rc, out, err = run_cli(capsys, "estimate", img0, img1, "--weights", weights, "--pairs", d / "pairs.txt",
                           "--json", js, "--viz", png)
    assert rc in (0, 1), err
    assert "pose error vs ground truth" in out and "pairs.txt, line 1" in out
    assert "intrinsics: from" in out and "inliers:" in out
    res = json.loads(js.read_text())
    for key in ("success", "reason", "num_matches", "num_inliers", "E", "R", "t", "K0", "matches", "ground_truth"):
        assert key in res
    assert res["num_matches"] == len(res["matches"]["kpts0"]) == len(res["matches"]["inliers"])
    gt = res["ground_truth"]
    assert 0.0 <= gt["err_R_deg"] <= 180.0 and 0.0 <= gt["err_t_deg"] <= 90.0
    if res["success"]:
        assert rc == 0 and np.allclose(np.linalg.norm(res["t"]), 1.0) and "R =" in out
    else:
        assert rc == 1 and res["R"] is None and len(err) == 1 and err[0].startswith("nacnet estimate: no pose:")
    img = cv2.imread(str(png))
    assert img is not None and img.shape[1] > img.shape[0]
    # the same pair listed swapped: the pose is inverted, K swapped (same camera here)
    rc2, out2, _ = run_cli(capsys, "estimate", img1, img0, "--weights", weights, "--pairs", d / "pairs.txt")
    assert "listed swapped; pose inverted" in out2


def test_estimate_demo_pair_K_and_exif_fallback(weights, tmp_path, capsys):
    rc, out, err = run_cli(capsys, "estimate", DEMO0, DEMO1, "--weights", weights, "--K0", DEMO_K)
    assert rc in (0, 1) and "intrinsics: from --K0/--K1 (--K1 = --K0)" in out
    kfile = tmp_path / "K.txt"
    kfile.write_text("919.8266667 0 506.5633333\n0 921.8365625 335.4339502\n0 0 1\n")
    rc, out, _ = run_cli(capsys, "estimate", DEMO0, DEMO1, "--weights", weights, "--K0", kfile, "--K1", kfile)
    assert rc in (0, 1) and "from --K0/--K1" in out
    rc, out, _ = run_cli(capsys, "estimate", DEMO0, DEMO1, "--weights", weights)
    assert rc in (0, 1) and "no EXIF focal length: assumed f = 1.2 * max(w, h) = 1228.8 px" in out


def test_parse_intrinsics_and_exif(tmp_path):
    K = parse_intrinsics("500 510 320 240", "--K0")
    assert np.allclose(K, [[500, 0, 320], [0, 510, 240], [0, 0, 1]])
    assert np.allclose(parse_intrinsics("[[500, 0, 1], [0, 500, 2], [0, 0, 1]]", "--K0")[:, 2], [1, 2, 1])
    for bad, match in (("500 320 240", "got 3"), ("500 500 320 x", "no such file"), ("-5 5 1 1", "positive"),
                       ("nan 5 1 1", "NaN")):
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


@pytest.mark.parametrize("kind, match", [
    ("missing", "image not found"),
    ("empty", "empty"),
    ("truncated", "truncated"),
    ("text", "could not decode"),
    ("dir", "not a file"),
])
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
    rc, out, err = run_cli(capsys, "estimate", files[kind], files["small"], "--weights", weights, "--K0",
                           "360 360 199.5 133", "--viz", tmp_path / "v.png", "--json", tmp_path / "v.json")
    assert rc in (0, 1), err
    n = json.loads((tmp_path / "v.json").read_text())["num_matches"]
    assert n > 100 and f"matches: {n}" in out and (tmp_path / "v.png").is_file()


def test_estimate_tiny_image(weights, tmp_path, capsys):
    files = _write_images(tmp_path)
    rc, out, err = run_cli(capsys, "estimate", files["tiny"], files["tiny"], "--weights", weights, "--K0",
                           "20 20 7.5 7.5", "--json", tmp_path / "t.json")
    assert rc == 1 and len(err) == 1 and "match(es)" in err[0]
    assert json.loads((tmp_path / "t.json").read_text())["success"] is False


def test_estimate_huge_image_is_resized_with_a_note(weights, tmp_path, capsys):
    """8000 x 6000 (a smooth gradient: cheap to write). SIFT on the default 4096 px copy takes
    ~5-12 s on this 2-core machine, so the test lowers --max-size; the code path is the same."""
    big = tmp_path / "huge.jpg"
    g = np.linspace(0, 255, 8000, dtype=np.float32)[None, :].repeat(6000, 0).astype(np.uint8)
    cv2.imwrite(str(big), g, [cv2.IMWRITE_JPEG_QUALITY, 50])
    rc, out, err = run_cli(capsys, "estimate", big, DEMO1, "--weights", weights, "--no-cache", "--max-size", "1024",
                           "--json", tmp_path / "h.json")
    assert rc in (0, 1)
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
    import nacnet.api as api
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


def test_demo_runs_and_writes_png(weights, tmp_path, capsys):
    out_dir = tmp_path / "demo"
    rc, out, err = run_cli(capsys, "demo", "--weights", weights, "--out", out_dir)
    assert rc == 0, err
    assert "pose error vs ground truth" in out and "nacnet (" in out and "OpenCV RANSAC (0.5 px" in out
    res = json.loads((out_dir / "demo.json").read_text())
    # independent check of the bundled K and ground truth: OpenCV RANSAC is accurate on this pair
    assert res["opencv_ransac"]["success"] and max(res["opencv_ransac"]["err_R_deg"],
                                                   res["opencv_ransac"]["err_t_deg"]) < 2.0
    assert 0 <= res["nacnet"]["err_R_deg"] <= 180
    # issue 28 / 26: the refined and the linear (paper) errors, and the quality line
    nac = res["nacnet"]
    assert "quality:" in out and 0.0 <= nac["quality"] <= 1.0 and 0 <= nac["err_R_linear_deg"] <= 180
    if nac["refined"]:
        assert "nacnet refined (default)" in out and "nacnet linear (paper, --no-refine)" in out
    png = cv2.imread(str(out_dir / "demo.png"))
    assert png is not None and png.shape[1] > 1000


def test_python_m_nacnet_demo_help():
    import subprocess
    import sys

    repo = Path(__file__).resolve().parents[1]
    proc = subprocess.run([sys.executable, "-m", "nacnet", "demo", "--help"], capture_output=True, text=True,
                          cwd=repo, env={**os.environ, "PYTHONPATH": str(repo)}, timeout=120)
    assert proc.returncode == 0 and "--weights" in proc.stdout and "--out" in proc.stdout


def test_missing_image_is_reported_before_torch_is_imported(tmp_path):
    """`nacnet estimate /missing ...` answers at once: the path check runs before the heavy imports."""
    import subprocess
    import sys

    code = ("import sys\nfrom nacnet.cli import main\n"
            "try:\n    rc = main(['estimate', sys.argv[1], sys.argv[1]])\nexcept SystemExit as e:\n    rc = e.code\n"
            "print(rc, 'torch' in sys.modules)")
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    proc = subprocess.run([sys.executable, "-c", code, str(tmp_path / "missing.jpg")], capture_output=True,
                          text=True, timeout=120, env=env)
    assert proc.stdout.split() == ["2", "False"], proc.stdout + proc.stderr
    assert proc.stderr.strip().splitlines() == [f"nacnet estimate: error: image not found: {tmp_path / 'missing.jpg'}"]
