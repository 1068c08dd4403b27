"""The driving scenes' pseudo-GT against KITTI's own ground truth (issue 20).

    python benchmarks/kitti_pseudo_gt.py SET_DIR PHOTO_FOLDER [SET_DIR PHOTO_FOLDER ...]

For every pair of a set built from ``kitti_seq1/2`` (by SfM or from the registry), the relative
pose from ``PHOTO_FOLDER/gt/poses.txt`` (line i = frame i, 3x4 camera->world of the left camera)
against the set's pseudo-GT ``T_0to1``: rotation error and translation-direction error (deg,
``nacnet.data.pose_check.pose_angles``); also the focal length of the set against KITTI's P0
scaled to the stored images (``gt/calib.txt``). Prints a Markdown table.
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

import numpy as np

from nacnet.data.image_pairs import read_pairs_file
from nacnet.data.pose_check import pose_angles


def gt_poses(folder: Path) -> list[np.ndarray]:
    """cam_from_world (4, 4) per source frame."""
    out = []
    for line in (folder / "gt" / "poses.txt").read_text().splitlines():
        if line.strip():
            P = np.eye(4)
            P[:3, :4] = np.array(line.split(), float).reshape(3, 4)
            out.append(np.linalg.inv(P))
    return out


def compare(set_dir: Path, folder: Path) -> dict:
    T = gt_poses(folder)
    eR, et, rot = [], [], []
    for p in read_pairs_file(set_dir / "pairs.txt"):
        i, j = int(p.path0.stem), int(p.path1.stem)
        G = T[j] @ np.linalg.inv(T[i])
        a, b = pose_angles(p.T_0to1[:3, :3], p.T_0to1[:3, 3], G[:3, :3], G[:3, 3])
        eR.append(a)
        et.append(b)
        rot.append(pose_angles(G[:3, :3], np.array([1.0, 0, 0]), np.eye(3), np.array([1.0, 0, 0]))[0])
    P0 = np.array((folder / "gt" / "calib.txt").read_text().split()[:12], float).reshape(3, 4)
    K_set = read_pairs_file(set_dir / "pairs.txt")[0].K0
    from PIL import Image

    m = re.search(r"original sizes \[\((\d+), (\d+)\)\]", (folder / "README.md").read_text())
    if m is None:
        raise ValueError(f"{folder}/README.md: no 'original sizes [(W, H)]' (the size calib.txt refers to)")
    w_src = int(m.group(1))
    w = Image.open(sorted((folder / "images").iterdir())[0]).size[0]
    s = w / w_src
    return {
        "set": set_dir.name,
        "pairs": len(eR),
        "gt_rot_median": float(np.median(rot)),
        "err_R_median": float(np.median(eR)),
        "err_R_max": float(np.max(eR)),
        "err_t_median": float(np.median(et)),
        "err_t_max": float(np.max(et)),
        "focal_set": float(K_set[0, 0]),
        "focal_kitti": float(P0[0, 0] * s),
    }


def main(argv: list[str]) -> None:
    if len(argv) < 2 or len(argv) % 2:
        raise SystemExit(__doc__)
    print(
        "| set | pairs | median GT rotation (deg) | err R median / max (deg) | err t-direction median / max (deg) "
        "| focal: set / KITTI (px) |"
    )
    print("|---|---|---|---|---|---|")
    for s, f in zip(argv[::2], argv[1::2]):
        r = compare(Path(s), Path(f))
        print(
            f"| {r['set']} | {r['pairs']} | {r['gt_rot_median']:.2f} | {r['err_R_median']:.3f} / {r['err_R_max']:.3f} "
            f"| {r['err_t_median']:.2f} / {r['err_t_max']:.2f} | {r['focal_set']:.1f} / {r['focal_kitti']:.1f} |"
        )


if __name__ == "__main__":
    main(sys.argv[1:])
