#!/usr/bin/env python
"""The picture of rendered pairs in the docs (``docs/rendered_pairs.png``): a few pairs of the
``rendered`` source with their SIFT matches, inliers (the OTM labels the network is trained
on) green, outliers red, one row per pair.

    OMP_NUM_THREADS=1 nice -n 10 python benchmarks/rendered_figure.py [--items 0 3 7] [--seed 0] \\
        [--root ../shared/data] [--out docs/rendered_pairs.png] [--max-size 440]

Each row is :func:`nacnet.viz.plot_pair` of :meth:`nacnet.data.rendered.RenderedPairs.render`
``(i, keep_images=True)`` (default config, photos of every set except the validation scenes),
titled with the photo set, the drawn rotation, the baseline over depth and the inlier count;
``--max-drawn`` random inliers and as many outliers are drawn, to keep it legible.
The PNG is palette-quantized to stay small (< 300 KB).
"""

from __future__ import annotations

import argparse
import io
import os
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--items", type=int, nargs="+", default=[0, 3, 7])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--root", default=os.environ.get("NACNET_SHARED_DATA", str(REPO.parent / "shared" / "data")))
    p.add_argument("--out", default=str(REPO / "docs" / "rendered_pairs.png"))
    p.add_argument("--max-size", type=int, default=440)
    p.add_argument("--max-drawn", type=int, default=80, help="inliers and outliers drawn per pair (seeded)")
    a = p.parse_args()

    import cv2
    import torch
    from PIL import Image, ImageDraw, ImageFont

    torch.set_num_threads(1)
    from nacnet.data import rendered as rd
    from nacnet.io import atomic_path
    from nacnet.viz import plot_pair

    ds = rd.build_rendered_source(
        {
            "root": a.root,
            "sets": [],
            "exclude": None,
            "config": {},
            "num_pairs": max(a.items) + 1,
            "seed": a.seed,
            "cache": False,
            "disk_cache": False,
        },
        a.root,
    )
    rows = []
    for i in a.items:
        s = ds.render(i, keep_images=True)
        lab = s["labels"].numpy().astype(bool)
        name = Path(s["photo"]).parent.parent.name
        rng = np.random.default_rng(i)
        show = np.sort(
            np.concatenate(
                [
                    rng.permutation(np.flatnonzero(lab))[: a.max_drawn],
                    rng.permutation(np.flatnonzero(~lab))[: a.max_drawn],
                ]
            )
        )
        title = (
            f"{name}: rotation {s['rotation_deg']:.0f} deg, baseline/depth {s['baseline_over_depth']:.2f}, "
            f"inliers {int(lab.sum())}/{len(lab)} ({lab.mean():.0%}); {a.max_drawn}+{a.max_drawn} drawn"
        )
        fig = plot_pair(
            cv2.cvtColor(s["image0"], cv2.COLOR_BGR2RGB),
            cv2.cvtColor(s["image1"], cv2.COLOR_BGR2RGB),
            s["kpts0"].numpy()[show],
            s["kpts1"].numpy()[show],
            lab[show],
            max_size=a.max_size,
            max_outliers=a.max_drawn,
            num_epilines=0,
            seed=i,
        )
        fig.canvas.draw()
        rows.append((title, np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()))
        print(title)
    width = max(max(r.shape[1] for _, r in rows), 620)
    strips = []
    for title, r in rows:  # a title strip above each row (the figure's own title is cut on narrow rows)
        head = Image.new("RGB", (width, 18), "white")
        ImageDraw.Draw(head).text((4, 3), title, fill="black", font=ImageFont.load_default())
        strips += [np.asarray(head), r]
    rows = [("", r) for r in strips]
    canvas = np.concatenate(
        [np.pad(r, ((0, 2), (0, width - r.shape[1]), (0, 0)), constant_values=255) for _, r in rows]
    )
    img = Image.fromarray(canvas).quantize(colors=192, method=Image.Quantize.MEDIANCUT)
    buf = io.BytesIO()
    img.save(buf, format="PNG", optimize=True)
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(out) as tmp:
        Path(tmp).write_bytes(buf.getvalue())
    print(f"wrote {out} ({out.stat().st_size / 1024:.0f} KB, {canvas.shape[1]} x {canvas.shape[0]} px)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
