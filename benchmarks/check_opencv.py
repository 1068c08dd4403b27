#!/usr/bin/env python
"""Independent check of the benchmark's ``opencv-ransac`` numbers: OpenCV alone, no nacnet code.

Per set folder (``pairs.txt`` + images): its own SIFT (``cv2.SIFT_create(nfeatures=2000,
contrastThreshold=1e-5)`` on ``cv2.imread(..., IMREAD_GRAYSCALE)``), ``cv2.BFMatcher`` (L2)
``knnMatch(k=2)`` with Lowe's ratio test < 0.8, ``cv2.findEssentialMat`` (RANSAC) on normalized
coordinates with threshold ``0.5 px / mean focal``, ``prob=0.999``, ``maxIters=1000``, then
``cv2.recoverPose``; rotation / translation errors and OANet's mAP (fractions of pairs with
``max(err_R, err_t) < 5, 10, 15, 20`` deg, averaged; the pose of recoverPose is taken as it
is, as OANet does: only "no E found" is a failure). Prints a Markdown table and optionally
writes a JSON file.

``--matches nacnet`` replaces the own SIFT + BFMatcher by the benchmark's matches (nacnet's
cached SIFT-2000 nearest neighbours, ratio < 0.8), so that only the estimation and the metric are
independent; ``--shuffles K`` reruns RANSAC on K random permutations of each pair's matches
(OpenCV's RANSAC has a fixed seed, so the match order is its only randomness) and reports the
spread of mAP@5: the noise floor of any comparison between two pipelines.

Usage: ``python benchmarks/check_opencv.py ../shared/data/lund_door [more sets] [--json out.json]
[--matches own|nacnet] [--shuffles K]`` (a folder of set folders stands for all of them).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import cv2
import numpy as np

THRESHOLD_PX = 0.5
RATIO = 0.8


def read_pairs(set_dir):
    pairs = []
    with open(os.path.join(set_dir, "pairs.txt")) as f:
        for line in f:
            v = line.split()
            if len(v) != 38 or line.startswith("#"):
                continue
            K0 = np.array(v[4:13], float).reshape(3, 3)
            K1 = np.array(v[13:22], float).reshape(3, 3)
            T = np.array(v[22:38], float).reshape(4, 4)
            pairs.append((v[0], v[1], K0, K1, T[:3, :3], T[:3, 3]))
    return pairs


def sift(path, cache):
    if path not in cache:
        img = cv2.imread(path, cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise SystemExit(f"cannot read {path}")
        det = cv2.SIFT_create(nfeatures=2000, contrastThreshold=1e-5)
        kp, desc = det.detectAndCompute(img, None)
        cache[path] = (np.array([k.pt for k in kp], np.float64), desc)
    return cache[path]


def angle_errors(R, t, R_gt, t_gt):
    cos_r = np.clip((np.trace(R @ R_gt.T) - 1.0) / 2.0, -1.0, 1.0)
    err_R = np.degrees(np.arccos(cos_r))
    cos_t = np.clip(abs(t @ t_gt) / (np.linalg.norm(t) * np.linalg.norm(t_gt)), 0.0, 1.0)
    return err_R, np.degrees(np.arccos(cos_t))


def own_matches(set_dir, p0, p1, cache, matcher):
    k0, d0 = sift(os.path.join(set_dir, p0), cache)
    k1, d1 = sift(os.path.join(set_dir, p1), cache)
    knn = matcher.knnMatch(d0, d1, k=2)
    good = [m[0] for m in knn if len(m) == 2 and m[0].distance < RATIO * m[1].distance]
    return k0[[m.queryIdx for m in good]].reshape(-1, 2), k1[[m.trainIdx for m in good]].reshape(-1, 2)


def nacnet_matches(dataset, index):
    m = dataset.matches(index)
    keep = m["ratios"] < RATIO
    return m["kpts0"][keep].astype(np.float64), m["kpts1"][keep].astype(np.float64)


def ransac_errors(u0, u1, K0, K1, R_gt, t_gt):
    if len(u0) < 5:
        return 180.0, 90.0
    x0 = cv2.undistortPoints(u0.reshape(-1, 1, 2), K0, None).reshape(-1, 2)
    x1 = cv2.undistortPoints(u1.reshape(-1, 1, 2), K1, None).reshape(-1, 2)
    f = np.mean([K0[0, 0], K0[1, 1], K1[0, 0], K1[1, 1]])
    E, mask = cv2.findEssentialMat(
        x0, x1, np.eye(3), method=cv2.RANSAC, prob=0.999, threshold=THRESHOLD_PX / f, maxIters=1000
    )
    if E is None or E.shape[0] < 3 or E.shape[1] != 3:
        return 180.0, 90.0
    _, R, t, _ = cv2.recoverPose(E[:3], x0, x1, np.eye(3), mask=mask)  # several solutions: the first
    return angle_errors(R, t.ravel(), R_gt, t_gt)


def oanet_map(errors):
    e = np.max(np.array(errors, dtype=np.float64).reshape(-1, 2), axis=1)
    acc = [float(np.mean(e < th)) for th in (5, 10, 15, 20)]
    return {"mAP@5": acc[0], "mAP@10": float(np.mean(acc[:2])), "mAP@20": float(np.mean(acc))}


def run_set(set_dir, matches="own", shuffles=0):
    cache = {}
    matcher = cv2.BFMatcher(cv2.NORM_L2)
    cv2.setNumThreads(1)
    dataset = None
    if matches == "nacnet":
        from nacnet.data.image_pairs import ImagePairDataset  # lazy: the check runs on OpenCV alone otherwise

        dataset = ImagePairDataset(set_dir)
    errors, shuffled = [], [[] for _ in range(shuffles)]
    for i, (p0, p1, K0, K1, R_gt, t_gt) in enumerate(read_pairs(set_dir)):
        u0, u1 = own_matches(set_dir, p0, p1, cache, matcher) if dataset is None else nacnet_matches(dataset, i)
        errors.append(ransac_errors(u0, u1, K0, K1, R_gt, t_gt))
        for k in range(shuffles):
            perm = np.random.default_rng(k).permutation(len(u0))
            shuffled[k].append(ransac_errors(u0[perm], u1[perm], K0, K1, R_gt, t_gt))
    out = {
        "set": os.path.basename(os.path.normpath(set_dir)),
        "pairs": len(errors),
        "matches": matches,
        **oanet_map(errors),
        "errors": [list(map(float, x)) for x in errors],
    }
    if shuffles:
        out["shuffled_mAP@5"] = [oanet_map(e)["mAP@5"] for e in shuffled]
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("sets", nargs="+", help="set folders (or a folder of set folders)")
    ap.add_argument("--json", help="write the results here")
    ap.add_argument(
        "--matches",
        choices=("own", "nacnet"),
        default="own",
        help="own SIFT + BFMatcher (default) or the benchmark's cached nacnet matches",
    )
    ap.add_argument("--shuffles", type=int, default=0, help="also run on K random match orders")
    args = ap.parse_args(argv)
    dirs = []
    for d in args.sets:
        if os.path.isfile(os.path.join(d, "pairs.txt")):
            dirs.append(d)
        else:
            dirs += sorted(os.path.join(d, s) for s in os.listdir(d) if os.path.isfile(os.path.join(d, s, "pairs.txt")))
    start = time.time()
    results = [run_set(d, args.matches, args.shuffles) for d in dirs]
    extra = f" mAP@5 over {args.shuffles} match orders: min / mean / max |" if args.shuffles else ""
    print(f"| set | pairs | mAP@5 | mAP@10 | mAP@20 |{extra}")
    print("|---|---|---|---|---|" + ("---|" if args.shuffles else ""))
    for r in results:
        line = f"| {r['set']} | {r['pairs']} | {100 * r['mAP@5']:.1f} | {100 * r['mAP@10']:.1f} | {100 * r['mAP@20']:.1f} |"
        if args.shuffles:
            s = 100 * np.array(r["shuffled_mAP@5"])
            line += f" {s.min():.1f} / {s.mean():.1f} / {s.max():.1f} |"
        print(line)
    print(f"({time.time() - start:.0f} s; OpenCV {cv2.__version__})", file=sys.stderr)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(
                {
                    "opencv": cv2.__version__,
                    "threshold_px": THRESHOLD_PX,
                    "ratio": RATIO,
                    "matches": args.matches,
                    "shuffles": args.shuffles,
                    "sets": results,
                },
                f,
                indent=1,
            )


if __name__ == "__main__":
    main()
