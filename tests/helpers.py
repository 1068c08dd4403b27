"""Independent numpy references shared by the tests (importable as ``helpers``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from nacnet import NACNet


def rotation_np(rng: np.random.Generator, max_deg: float = 30.0) -> np.ndarray:
    """Random rotation (Rodrigues formula, numpy) with angle up to ``max_deg``."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    ang = np.deg2rad(rng.uniform(0.5, max_deg))
    Kx = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(ang) * Kx + (1 - np.cos(ang)) * Kx @ Kx


def scene_np(rng: np.random.Generator, n: int = 200, noise: float = 0.0, max_deg: float = 30.0):
    """A two-view scene in normalized coordinates, built with numpy only.

    Returns ``x (n, 4)``, ``R (3, 3)``, ``t (3,)`` unit (X1 = R X0 + t), ``X0 (n, 3)``.
    """
    R = rotation_np(rng, max_deg)
    t = rng.normal(size=3)
    t /= np.linalg.norm(t)
    X0 = np.column_stack([rng.uniform(-1.5, 1.5, n), rng.uniform(-1.5, 1.5, n), rng.uniform(4, 8, n)])
    X1 = X0 @ R.T + t
    x = np.column_stack([X0[:, :2] / X0[:, 2:], X1[:, :2] / X1[:, 2:]])
    x = x + noise * rng.normal(size=x.shape)
    return x, R, t, X0


# Two cameras of different intrinsics (pixels, OpenCV convention) for pixel-space API tests.
K_A = np.array([[800.0, 0.0, 319.5], [0.0, 780.0, 239.5], [0.0, 0.0, 1.0]])
K_B = np.array([[950.0, 0.0, 330.0], [0.0, 950.0, 250.0], [0.0, 0.0, 1.0]])


def project(X: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pinhole projection of camera-frame points ``X (n, 3)`` to pixels ``(n, 2)``."""
    return (X[:, :2] / X[:, 2:]) * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]


def pixel_scene(
    rng: np.random.Generator, n: int = 200, noise_px: float = 0.0, kind: str = "general", max_deg: float = 20.0
):
    """Pixel matches (numpy) of ``n`` points seen by ``K_A`` and ``K_B``: ``(kpts0, kpts1, R, t)``,
    X1 = R X0 + t, |t| = 1 (t = 0 for ``kind="rotation"``). ``kind``: ``"general"``, ``"plane"``
    (all points on one plane), ``"line"`` (on one 3-D line), ``"rotation"`` (pure rotation)."""
    R = rotation_np(rng, max_deg)
    t = rng.normal(size=3)
    t /= np.linalg.norm(t)
    X = np.column_stack([rng.uniform(-2, 2, n), rng.uniform(-1.5, 1.5, n), rng.uniform(4, 8, n)])
    if kind == "plane":
        X[:, 2] = 5.0 + 0.3 * X[:, 0] - 0.2 * X[:, 1]
    elif kind == "line":
        s = rng.uniform(-1, 1, n)
        X = np.column_stack([2.0 * s, 0.5 * s, 6.0 + s])
    elif kind == "rotation":
        t = np.zeros(3)
    k0 = project(X, K_A) + noise_px * rng.normal(size=(n, 2))
    k1 = project(X @ R.T + t, K_B) + noise_px * rng.normal(size=(n, 2))
    return k0, k1, R, t


def scene(n: int = 200, seed: int = 0, noise_px: float = 0.0, kind: str = "general", max_deg: float = 20.0):
    """:func:`pixel_scene` with its own generator seeded by ``seed``."""
    return pixel_scene(np.random.default_rng(seed), n, noise_px, kind, max_deg)


def essential_np(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    E = tx @ R
    return E / np.linalg.norm(E)


def tiny_model(all_inlier: bool = False, seed: int = 0) -> NACNet:
    """A seeded dim-16 NACNet for API tests; ``all_inlier``: every match is classified an
    inlier (outlier logit bias -30) and the noise heads are muted, so the pose comes from the
    weighted eight-point on all matches (exact on noise-free input)."""
    torch.manual_seed(seed)
    m = NACNet(dim=16, num_res_blocks=1, num_nac_blocks=2).eval()
    if all_inlier:
        with torch.no_grad():
            m.blocks[-1].cls_head[2].bias[0] = -30.0  # outlier logit: every match an inlier
        m.set_mute_noise(True)
    return m


def write_odd_images(folder, src: np.ndarray) -> dict:
    """Valid images in the formats the readers must handle, made from the BGR uint8 image
    ``src``: ``gray`` (1 channel), ``rgba`` (alpha 200), ``16bit`` (uint16, x257), ``tiny``
    (16 x 16); PNG files in ``folder``. Returns name -> path."""
    import cv2

    folder = Path(folder)
    images = {
        "gray": cv2.cvtColor(src, cv2.COLOR_BGR2GRAY),
        "rgba": np.dstack([src, np.full(src.shape[:2], 200, np.uint8)]),
        "16bit": src.astype(np.uint16) * 257,
        "tiny": cv2.resize(src, (16, 16), interpolation=cv2.INTER_AREA),
    }
    out = {}
    for name, img in images.items():
        out[name] = folder / f"{name}.png"
        cv2.imwrite(str(out[name]), img)
    return out


def pairs_line_ground_truth(pairs_txt: str | Path, line: int = 0) -> dict:
    """One line of a SuperGlue-format ``pairs.txt`` (38 columns: ``path0 path1 rot0 rot1 K0(9)
    K1(9) T_0to1(16)``), read with numpy: image paths (relative to the file's folder), ``K0``,
    ``K1``, ``R`` (the file's 10-digit rotation projected onto SO(3)) and ``t`` of T_0to1."""
    pairs_txt = Path(pairs_txt)
    tok = [ln.split() for ln in pairs_txt.read_text().splitlines() if ln.strip()][line]
    assert len(tok) == 38
    vals = np.array([float(v) for v in tok[4:]])
    T = vals[18:].reshape(4, 4)
    U, _, Vt = np.linalg.svd(T[:3, :3])
    return {
        "img0": pairs_txt.parent / tok[0],
        "img1": pairs_txt.parent / tok[1],
        "K0": vals[:9].reshape(3, 3),
        "K1": vals[9:18].reshape(3, 3),
        "R": U @ Vt,
        "t": T[:3, 3],
    }


def demo_ground_truth() -> dict:
    """The bundled demo pair's line (:func:`pairs_line_ground_truth`)."""
    return pairs_line_ground_truth(Path(__file__).resolve().parents[1] / "nacnet" / "assets" / "demo" / "pairs.txt")


def pose_errors_deg_np(R: np.ndarray, t: np.ndarray, R_gt: np.ndarray, t_gt: np.ndarray) -> tuple[float, float]:
    """Rotation error (angle of ``R R_gt^T``) and translation-direction error folded to [0, 90]
    (the sign of t is not observable from E), degrees, float64 numpy. ``R_gt`` must be a rotation
    to ~1e-12 (near 0 deg the arccos amplifies a 1e-7 scale error to 0.003 deg)."""
    R, t, R_gt, t_gt = (np.asarray(a, dtype=np.float64) for a in (R, t, R_gt, t_gt))
    c = np.clip((np.trace(R @ R_gt.T) - 1.0) / 2.0, -1.0, 1.0)
    ct = abs(float(t @ t_gt)) / (np.linalg.norm(t) * np.linalg.norm(t_gt))
    return float(np.degrees(np.arccos(c))), float(np.degrees(np.arccos(min(ct, 1.0))))
