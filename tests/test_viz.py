"""nacnet.viz: the pair figure (colours, epipolar lines), image loading, atomic saving."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from nacnet.viz import _clip_line, fundamental_from_essential, load_rgb, plot_pair, save_figure, save_pair_figure


def _images(h: int = 240, w: int = 320) -> tuple[np.ndarray, np.ndarray]:
    img = np.full((h, w, 3), 128, np.uint8)  # grey: neither green nor red
    return img, img.copy()


def _count(png: np.ndarray, rgb: tuple[int, int, int], tol: int = 60) -> int:
    bgr = np.array(rgb[::-1])
    return int((np.abs(png.astype(int) - bgr).max(-1) < tol).sum())


def test_plot_pair_colours_and_png(tmp_path):
    img0, img1 = _images()
    rng = np.random.default_rng(0)
    k0 = rng.uniform(20, 300, (40, 2))
    k1 = rng.uniform(20, 220, (40, 2))
    inl = np.arange(40) < 20
    p = save_pair_figure(tmp_path / "sub" / "pair.png", img0, img1, k0, k1, inl, title="test")
    png = cv2.imread(str(p))
    assert png is not None and png.shape[0] > 200 and png.shape[1] > 600
    assert _count(png, (26, 204, 26)) > 100  # inliers green
    assert _count(png, (230, 26, 26)) > 100  # outliers red
    assert not list((tmp_path / "sub").glob("*.tmp"))  # atomic: no temp file left


def test_only_inliers_means_no_red(tmp_path):
    img0, img1 = _images()
    k = np.random.default_rng(1).uniform(20, 200, (30, 2))
    png = cv2.imread(str(save_pair_figure(tmp_path / "a.png", img0, img1, k, k, np.ones(30, bool))))
    assert _count(png, (230, 26, 26), tol=40) == 0 and _count(png, (26, 204, 26)) > 50


def test_epipolar_lines_pass_through_the_match():
    """F = K1^-T E K0^-1 and the clipped line end points: independent pixel-space check."""
    K0 = np.array([[500.0, 0, 160], [0, 500, 120], [0, 0, 1]])
    K1 = np.array([[600.0, 0, 170], [0, 600, 110], [0, 0, 1]])
    R = cv2.Rodrigues(np.array([0.05, -0.1, 0.02]))[0]
    t = np.array([1.0, 0.2, 0.1])
    E = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]]) @ R
    X = np.array([0.3, -0.2, 5.0])
    u0 = K0 @ X
    u0 = u0 / u0[2]
    u1 = K1 @ (R @ X + t)
    u1 = u1 / u1[2]
    F = fundamental_from_essential(E, K0, K1)
    assert abs(u1 @ F @ u0) < 1e-9 * np.abs(F).max() * 1e4
    seg = _clip_line(F @ u0, 320, 240)
    assert seg is not None
    # the match lies on the segment's line, and the end points are on the image border
    d = np.cross(np.append(seg[0], 1), np.append(seg[1], 1))
    assert abs(d @ u1) / np.hypot(d[0], d[1]) < 1e-6
    for x, y in seg:
        assert min(abs(x + 0.5), abs(x - 319.5), abs(y + 0.5), abs(y - 239.5)) < 1e-6


def test_clip_line_axis_aligned_and_outside():
    seg = _clip_line(np.array([1.0, 0.0, -10.0]), 100, 50)  # u = 10
    assert np.allclose(sorted(seg[:, 1]), [-0.5, 49.5]) and np.allclose(seg[:, 0], 10)
    assert _clip_line(np.array([1.0, 0.0, 500.0]), 100, 50) is None  # u = -500: outside


def test_plot_with_epilines_and_big_image(tmp_path):
    big = np.full((3000, 4000), 90, np.uint8)  # gray, large: shown downscaled
    K = np.array([[3000.0, 0, 1999.5], [0, 3000, 1499.5], [0, 0, 1]])
    rng = np.random.default_rng(2)
    k0 = rng.uniform(0, 3000, (50, 2))
    E = np.array([[0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])  # pure x translation: horizontal lines
    fig = plot_pair(big, big, k0, k0 + [5, 0], np.ones(50, bool), E=E, K0=K, K1=K, max_size=800, num_epilines=3)
    w, h = fig.get_size_inches() * fig.dpi
    assert w < 1700 and h < 700
    p = save_figure(fig, tmp_path / "big.jpg")
    assert cv2.imread(str(p)) is not None


@pytest.mark.parametrize("kind", ["gray", "rgba", "16bit"])
def test_load_rgb_files(tmp_path, kind):
    base = (np.arange(60 * 80).reshape(60, 80) % 256).astype(np.uint8)
    img = {
        "gray": base,
        "rgba": np.dstack([base, base, base, np.full_like(base, 255)]),
        "16bit": base.astype(np.uint16) * 257,
    }[kind]
    p = tmp_path / f"{kind}.png"
    cv2.imwrite(str(p), img)
    rgb = load_rgb(p)
    assert rgb.shape == (60, 80, 3) and rgb.dtype == np.uint8
    assert np.array_equal(rgb[..., 0], base)


def test_load_rgb_errors(tmp_path):
    with pytest.raises(FileNotFoundError):
        load_rgb(tmp_path / "missing.png")
    bad = tmp_path / "bad.png"
    bad.write_text("not an image")
    with pytest.raises(ValueError, match="could not decode"):
        load_rgb(bad)
    with pytest.raises(ValueError, match="shape"):
        load_rgb(np.zeros((4, 4, 2), np.uint8))
    with pytest.raises(ValueError, match="lengths differ"):
        plot_pair(
            np.zeros((10, 10), np.uint8),
            np.zeros((10, 10), np.uint8),
            np.zeros((3, 2)),
            np.zeros((2, 2)),
            np.ones(3, bool),
        )
