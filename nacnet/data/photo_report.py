"""Photo sets, the written record (:mod:`nacnet.data.photos`): ``pairs.txt``, ``pairs_meta.jsonl``,
``verify.json``, the set's ``README.md`` and the :class:`PhotoSetSummary` of a build.

``pairs.txt`` has the 38 columns of :func:`nacnet.data.image_pairs.read_pairs_file`
(``path0 path1 rot0 rot1 K0(9) K1(9) T_0to1(16)``, row-major, float64 written exactly); K in
OpenCV pixels of the stored images, ``T_0to1`` maps camera-0 to camera-1 coordinates. All names
are re-exported by :mod:`nacnet.data.photos`.
"""

from __future__ import annotations

import datetime
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from nacnet.data.photo_pairs import PairSelection, _View
from nacnet.data.photo_sfm import JPEG_QUALITY
from nacnet.data.pose_check import CheckRule


@dataclass
class PhotoSetSummary:
    """What :func:`build_photo_set` did. ``times`` in seconds per stage."""

    out: Path
    images: int = 0
    registered: int = 0
    unregistered: list[str] = field(default_factory=list)
    candidates: int = 0
    kept: int = 0
    dropped: dict[str, int] = field(default_factory=dict)
    null_test: dict[str, Any] = field(default_factory=dict)
    times: dict[str, float] = field(default_factory=dict)
    reused: list[str] = field(default_factory=list)
    hdf5: Path | None = None

    def lines(self) -> list[str]:
        """Human-readable summary lines."""
        out = [
            f"wrote {self.out}: {self.registered} of {self.images} images registered, "
            f"{self.kept} of {self.candidates} candidate pairs kept"
        ]
        for reason, n in sorted(self.dropped.items(), key=lambda kv: -kv[1]):
            out.append(f"  dropped {n}: {reason}")
        if self.unregistered:
            out.append(
                f"  not registered: {', '.join(self.unregistered[:10])}"
                + (f" (and {len(self.unregistered) - 10} more)" if len(self.unregistered) > 10 else "")
            )
        if self.null_test:
            nt = self.null_test
            out.append(
                f"  null test: {nt['gt_inliers']} matches within 1 px of the pseudo-GT epipolar lines vs "
                f"{nt['wrong_mean']} +- {nt['wrong_sd']} (max {nt['wrong_max']}) under wrong poses, z = {nt['z']} "
                f"({'ok' if nt['passed'] else 'FAILED'})"
            )
        if self.reused:
            out.append(f"  reused from a previous run: {', '.join(self.reused)}")
        out.append("  time: " + ", ".join(f"{k} {v:.1f} s" for k, v in self.times.items()))
        if self.hdf5 is not None:
            out.append(f"  OANet-layout HDF5: {self.hdf5}")
        return out


def _fmt(a: np.ndarray) -> str:
    return " ".join(repr(float(v)) for v in np.asarray(a, np.float64).reshape(-1))  # exact float64 round trip


def set_files(
    views: dict[int, _View],
    kept: list[dict[str, Any]],
    dropped: list[tuple[dict[str, Any], str]],
    rule: CheckRule,
    null_test: dict[str, Any],
    num_candidates: int,
) -> tuple[list[str], list[dict[str, Any]], dict[str, Any]]:
    """``(lines, meta, verify)``: the ``pairs.txt`` lines, the ``pairs_meta.jsonl`` records and the
    ``verify.json`` content of the kept pairs (:func:`nacnet.data.photos.check_pairs`)."""
    nt = null_test
    lines, meta, per_pair = [], [], []
    for k, e in enumerate(kept):
        v0, v1 = views[e["i"]], views[e["j"]]
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = e["R"], e["t"]
        lines.append(f"images/{v0.name} images/{v1.name} 0 0 {_fmt(v0.K)} {_fmt(v1.K)} {_fmt(T)}")
        ch = e["check"]
        meta.append(
            {
                "index": k,
                "image0": f"images/{v0.name}",
                "image1": f"images/{v1.name}",
                "gt_rot_deg": round(e["rot_deg"], 3),
                "baseline_over_depth": round(e["baseline_over_depth"], 4),
                "covisibility": round(e["covisibility"], 3),
                "shared_points": e["shared_points"],
                "check_err_R": round(ch["err_R"], 3),
                "check_err_t": round(ch["err_t"], 3),
                "check_support_ratio": round(ch["support_ratio"], 3),
            }
        )
        per_pair.append(
            {
                "pair": [v0.name, v1.name],
                "n_matches": ch["matches"],
                "gt_rot_deg": round(e["rot_deg"], 2),
                "gt_inliers_1px": ch["support"],
                "gt_inlier_ratio_1px": ch["support"] / max(ch["matches"], 1),
                "poselib_inliers": ch["num_inliers"],
                "poselib_support_1px": ch["support_est"],
                "support_ratio": ch["support_ratio"],
                "err_R": ch["err_R"],
                "err_t": ch["err_t"],
                "err": max(ch["err_R"], ch["err_t"]),
            }
        )
    errs = np.array([p["err"] for p in per_pair])
    verdict = (
        f"null test: {nt['gt_inliers']} matches within 1 px of the pseudo-GT epipolar lines vs {nt['wrong_mean']} "
        f"+- {nt['wrong_sd']} (max {nt['wrong_max']}) under 40 wrong poses, z = {nt['z']} "
        f"({'ok' if nt['passed'] else 'FAILED'}, need > max and z >= 3); pair rule: {rule.describe()}"
    )
    verify = {
        "summary": {
            "pairs": len(kept),
            "candidates": num_candidates,
            "median_matches": float(np.median([p["n_matches"] for p in per_pair])),
            "mean_gt_inlier_ratio_1px": round(float(np.mean([p["gt_inlier_ratio_1px"] for p in per_pair])), 4),
            "median_err_R": round(float(np.median([p["err_R"] for p in per_pair])), 3),
            "median_err_t": round(float(np.median([p["err_t"] for p in per_pair])), 3),
            "median_err": round(float(np.median(errs)), 3),
            "share_err_lt5": round(float((errs < 5).mean()), 4),
            "share_err_lt10": round(float((errs < 10).mean()), 4),
            "null_test": {k: v for k, v in nt.items() if k != "passed"},
        },
        "verdict": verdict,
        "passed": bool(nt["passed"]),
        "rule": rule.to_dict(),
        "dropped": [
            {
                "pair": [views[e["i"]].name, views[e["j"]].name],
                "reason": why,
                **{k: e["check"].get(k) for k in ("err_R", "err_t", "support_ratio", "num_inliers", "matches")},
            }
            for e, why in dropped
        ],
        "pairs": per_pair,
    }
    return lines, meta, verify


def _readme(
    folder: Path,
    out: Path,
    root: Path,
    names: list[str],
    views: dict[int, _View],
    s: PhotoSetSummary,
    sel_log: dict[str, int],
    sel: PairSelection,
    rule: CheckRule,
    verify: dict[str, Any],
    dropped: list[tuple[dict[str, Any], str]],
    settings: dict[str, Any],
    rec: Any,
) -> str:
    src_readme = folder / "README.md"
    sizes = sorted({v.size for v in views.values()})
    vs = verify["summary"]
    rots = [m for m in (e["gt_rot_deg"] for e in verify["pairs"])]
    L = [
        f"# {out.name} (from photos)",
        "",
        f"Set folder `{out.name}`, built by `nacnet prepare --from photos` on "
        f"{datetime.datetime.now(datetime.timezone.utc).strftime('%Y-%m-%d %H:%M UTC')}.",
        "",
        f"- **Source**: `{folder.resolve()}` ({len(names)} images under `{root.resolve()}`)"
        + (", its README is copied at the end." if src_readme.is_file() else "."),
        "- **GT**: none; pseudo-GT from a pycolmap incremental reconstruction (SIFT, "
        f"{settings['matcher']} matching, cameras: {settings['camera']}, SIMPLE_RADIAL with EXIF focal priors where "
        f"present; {rec.num_cameras()} camera(s)), undistorted to pinhole; model in `colmap/undistorted/sparse`. "
        "Poses are up to a similarity: only rotations and translation directions are meaningful.",
        f"- **Images**: {s.registered} of {len(names)} registered (undistorted, long side <= {settings['max_side']} px, "
        f"JPEG quality {JPEG_QUALITY}); sizes {sizes}.",
        f"- **Pairs**: {s.kept} kept of {s.candidates} candidates; relative rotation {min(rots):.1f}-{max(rots):.1f} deg "
        f"(median {np.median(rots):.1f}).",
        f"- **How pairs were chosen**: all registered image pairs with relative rotation <= {sel.max_rotation_deg:g} deg, "
        f"baseline / scene depth >= {sel.min_baseline:g} and covisibility >= {sel.min_covisibility:g} (min over both "
        "directions of the share of one view's reconstructed 3D points that project inside the other view)"
        + (f", at most {sel.max_pairs_per_image} pairs per image" if sel.max_pairs_per_image else "")
        + f". Selection log: {json.dumps(sel_log)}.",
        f"- **Pseudo-GT check per pair** (independent of the reconstruction's matches): SIFT-4000 ratio-test (0.8) matches "
        f"of the two stored images, PoseLib 5-point LO-RANSAC at 1 px; kept when {rule.describe()}. "
        "Thresholds measured on sets with true GT: nacnet's `benchmarks/RESULTS.md`, section *Pseudo-GT check*.",
        "",
        "## Format",
        "",
        "`pairs.txt`: one pair per line, 38 columns: `path0 path1 rot0 rot1 K0(9) K1(9) T_0to1(16)` (row-major), paths "
        "relative to this folder, rot flags 0. `T_0to1` maps camera-0 coordinates to camera-1 coordinates "
        "(X1 = R X0 + t). K in pixels of the stored images, integer coordinates at pixel centres (OpenCV; COLMAP's "
        "principal point - 0.5). Images are undistorted (pinhole). `pairs_meta.jsonl`: per pair rotation, baseline, "
        "covisibility, shared 3D points and the check's numbers. `colmap/`: database, model, undistorted images "
        "(a second run of the same command resumes from them).",
        "",
        "## Check of this build",
        "",
        "| pairs | median matches | mean pseudo-GT-inlier ratio (1 px) | median err R / t vs PoseLib (deg) | "
        "share max-err < 5 / < 10 deg | null test: pseudo-GT vs wrong poses (z) |",
        "|---|---|---|---|---|---|",
        f"| {vs['pairs']} | {vs['median_matches']:.0f} | {vs['mean_gt_inlier_ratio_1px']:.3f} | {vs['median_err_R']:.2f} / "
        f"{vs['median_err_t']:.2f} | {vs['share_err_lt5']:.2f} / {vs['share_err_lt10']:.2f} | "
        f"{vs['null_test']['gt_inliers']} vs {vs['null_test']['wrong_mean']} (z = {vs['null_test']['z']}) |",
        "",
        f"Verdict: {verify['verdict']}. Per-pair results: `verify.json`.",
        "",
        f"Time: {', '.join(f'{k} {v:.0f} s' for k, v in s.times.items())}"
        + (f" (reused: {', '.join(s.reused)})" if s.reused else "")
        + ".",
        "",
        "## Images not registered",
        "",
    ]
    L += [f"- `{n}`: not registered by the mapper (too few verified matches to the model)" for n in s.unregistered] or [
        "None."
    ]
    L += ["", "## Dropped pairs", ""]
    if dropped:
        L += ["| image0 | image1 | reason |", "|---|---|---|"]
        L += [f"| {views[e['i']].name} | {views[e['j']].name} | {why} |" for e, why in dropped]
    else:
        L.append("None (of the candidates).")
    L += [
        "",
        f"Candidates not formed: {sel_log['rot']} pairs over the rotation window, {sel_log['baseline']} below the "
        f"baseline, {sel_log['covis']} below the covisibility"
        + (f", {sel_log['per_image_limit']} over the per-image limit" if "per_image_limit" in sel_log else "")
        + ".",
    ]
    if src_readme.is_file():
        L += [
            "",
            "## Source README (copied)",
            "",
            "> " + src_readme.read_text(encoding="utf-8", errors="replace").strip().replace("\n", "\n> "),
        ]
    return "\n".join(L) + "\n"
