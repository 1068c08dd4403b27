"""Regenerate the registry's derived files from ``registry.json`` and the committed entries.

    python datasets/make_index.py [--shared-data ../shared/data]

Writes ``validation/validation.json`` (the fixed validation pair lists: per kind, every pair of
every validation scene, by scene and image names) and ``README.md`` (the per-scene table and the
licences). Run after an entry or a ``registry.json`` record changed, and commit the result with
it (a reviewed change). The wide-baseline pairs (``validation/wide_baseline.txt``) are made by
``nacnet.data.registry.wide_pairs`` (``--wide`` rewrites them; needs SIFT, a few minutes).
"""

from __future__ import annotations

import argparse
import json
from collections import Counter
from pathlib import Path

from nacnet.data.registry import KINDS, VALIDATION_DIR, WIDE_SET, default_shared_data, load_registry, read_entry

HERE = Path(__file__).resolve().parent
GT_VALIDATION = ["strecha_castlep30", "middlebury_dino", "sceaux_castle", "bundler_kermit"]


def _gt_pairs(shared: Path, name: str) -> list[list[str]]:
    out = []
    for line in (shared / name / "pairs.txt").read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            a, b = line.split()[:2]
            out.append([name, a.removeprefix("images/"), b.removeprefix("images/")])
    return out


def write_validation(shared: Path) -> dict:
    scenes = load_registry(HERE)
    groups = []
    for kind in KINDS:
        names = [n for n, s in scenes.items() if s.kind == kind and s.role == "validation"]
        pairs: list[list[str]] = []
        for n in names:
            if scenes[n].type == "gt":
                pairs += _gt_pairs(shared, n)
            else:
                _, recs = read_entry(HERE, n)
                pairs += [[n, r["image0"], r["image1"]] for r in recs]
        groups.append({"kind": kind, "scenes": names, "num_pairs": len(pairs), "pairs": pairs})
    wide = HERE / VALIDATION_DIR / f"{WIDE_SET}.txt"
    wide_lines = (
        [ln for ln in wide.read_text().splitlines() if ln.strip() and not ln.startswith("#")] if wide.is_file() else []
    )
    doc = {
        "about": "Fixed validation pairs (issue 20): every number reported on validation uses these pairs. "
        "Photo scenes: the registry entry's kept pairs (names relative to the photo folder's images/); "
        "gt scenes: the shared set's pairs.txt (fixed by its SHA-256 in registry.json). The wide-baseline "
        "group is wide_baseline.txt (38 columns, true GT).",
        "num_pairs": sum(g["num_pairs"] for g in groups),
        "groups": groups,
        "wide_baseline": {
            "file": f"{WIDE_SET}.txt",
            "num_pairs": len(wide_lines),
            "per_set": dict(Counter(ln.split()[0].split("/")[1] for ln in wide_lines)),
        },
    }
    (HERE / VALIDATION_DIR).mkdir(exist_ok=True)
    (HERE / VALIDATION_DIR / "validation.json").write_text(json.dumps(doc, indent=1) + "\n")
    return doc


def _settings_text(st: dict) -> str:
    """camera / matcher / long side px / SIFT keypoints of the SfM / pairs-per-image cap (+ mapper)."""
    parts = [
        st["camera"],
        st["matcher"],
        f"{st['max_side']} px",
        f"SIFT {st.get('sift_max_features', 8192)}",
        f"<= {st['max_pairs_per_image']} pairs/img" if st.get("max_pairs_per_image") else "no pair cap",
    ]
    if st.get("mapper"):
        parts.append("mapper " + ", ".join(f"{k}={v:g}" for k, v in st["mapper"].items()))
    return " / ".join(parts)


def write_readme(shared: Path, val: dict) -> None:
    scenes = load_registry(HERE)
    raw = json.loads((HERE / "registry.json").read_text())["scenes"]
    L = [
        "# Scene registry (`datasets/`)",
        "",
        "Every real scene nacnet trains or validates on, built once (issue 20). Photo folders of "
        "`../shared/data/photos/` carry their committed pycolmap reconstruction (cameras and image poses in COLMAP "
        "text, no 3-D points) and their kept pair list, so a fresh machine rebuilds every set without running the "
        "SfM mapper, with the same pairs and poses exactly:",
        "",
        "```bash",
        "nacnet prepare --from registry datasets --out ~/.cache/nacnet/registry_sets",
        "```",
        "",
        "(progress bar, cached, resumable; `docs/data.md`, *The scene registry*). The shared sets with true GT are "
        "used from `../shared/data` as they are (their `pairs.txt` SHA-256 is fixed in `registry.json`).",
        "",
        "Files: `registry.json` (every scene: type, kind, role, source, licence, build settings), "
        "`scenes/<name>/model/` (COLMAP text model), `scenes/<name>/entry.json` (undistorted cameras, source "
        "image SHA-256, the build's figures), `scenes/<name>/pairs.jsonl` (kept pairs with the pose check's "
        "numbers), `validation/validation.json` (the fixed validation pairs per kind), "
        "`validation/wide_baseline.txt` (30-60 deg pairs with true GT), `make_index.py` (writes validation.json "
        "and this README). Changing an entry is a reviewed commit, never a side effect of training.",
        "",
        "## Scenes",
        "",
        "Photo scenes: `registered` images of the folder, pairs `kept` by the pseudo-GT check of `candidates`, "
        "median agreement of the pseudo-GT with PoseLib's pose on SIFT ratio matches (rotation / translation "
        "direction, deg), null-test z (matches on the pseudo-GT epipolar lines vs 40 wrong poses per pair). "
        "GT scenes: pairs of the shared set and its own GT check (SIFT+RANSAC vs GT, median error; null-test z).",
        "",
        "| scene | kind | role | type | build settings | registered | pairs kept / candidates | median err R / t (deg) | null z | licence class |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    tot = Counter()
    for n, s in scenes.items():
        if s.type == "gt":
            v = json.loads((shared / n / "verify.json").read_text())["summary"]
            row = [
                n,
                s.kind,
                s.role,
                "true GT",
                "-",
                "-",
                f"{v['pairs']}",
                f"{v['median_err_R']:.2f} / {v['median_err_t']:.2f}",
                f"{v['null_test']['z']}",
            ]
            tot[s.role] += v["pairs"]
        else:
            e, _ = read_entry(HERE, n)
            wrong = {k: (v, s.settings.get(k)) for k, v in e["settings"].items() if s.settings.get(k) != v}
            if wrong:
                raise ValueError(
                    f"{n}: registry.json settings disagree with the entry's build (entry, record): {wrong}"
                )
            f = e["figures"]
            row = [
                n,
                s.kind,
                s.role,
                "pseudo-GT",
                _settings_text(s.settings),
                f"{e['registered']} of {e['images']}",
                f"{f['kept']} / {f['candidates']}",
                f"{f['median_err_R']:.2f} / {f['median_err_t']:.2f}",
                f"{f['null_test']['z']}",
            ]
            tot[s.role] += f["kept"]
        row.append(raw[n].get("licence_class", ""))
        L.append("| " + " | ".join(str(c) for c in row) + " |")
    failed = json.loads((HERE / "registry.json").read_text()).get("failed", {})
    L += [
        "",
        f"{len(scenes)} scenes ({sum(s.type == 'gt' for s in scenes.values())} with true GT); pairs: "
        f"{tot['training']} training, {tot['validation']} validation.",
        "",
    ]
    if failed:
        L += (
            ["Photo folders that gave no scene (`registry.json`, `failed`):", ""]
            + [f"- `{n}` ({d['settings']}): {d['reason']}" for n, d in failed.items()]
            + [""]
        )
    pending = json.loads((HERE / "registry.json").read_text()).get("pending", {})
    if pending:
        L += [
            "Photo folders not in the registry yet (`registry.json`, `pending`: records ready, no SfM build "
            "committed; build and export them as `docs/data.md` says): "
            + ", ".join(f"`{n}` ({d['kind']}, {d['role']})" for n, d in pending.items())
            + ".",
            "",
        ]
    L += [
        "Build settings (the SfM builds of 2026-12-20, 2 shared CPU cores; `benchmarks/RESULTS.md`, *Scene "
        "registry*): cameras `shared` where a folder is one camera (one EXIF device, else one image size), "
        "`per-image` for internet photos and for `opensfm_lund` (no model with one shared camera); `sequential` "
        "matching for video frames, exhaustive otherwise; the KITTI sequences with the mapper's initial "
        "triangulation angle at 4 deg and forward motion allowed (driving straight ahead). The pose check costs "
        "1.5-3 s a candidate pair on that machine, so folders of 19 or more images keep at most 3-6 pairs per "
        "image (most co-visible first); exhaustive matching at pycolmap's 8192 SIFT keypoints took ~0.9 s a "
        "pair (12 min for 40 images), so the folders of 32 or more images were reconstructed with 2000-3000 "
        "keypoints, and the training ones among them at 800 or 640 px. Low-texture or wide captures registered "
        "fewer images with these settings (`gsdata_room`, `vork_blowtorch`, `vork_statue_of_liberty`, "
        "`opensfm_lund`); re-runs of `gsdata_room` and `vork_blowtorch` at 1024 px with 8192 keypoints "
        "registered the same 8 and 10 of 40 images: the captures, not the keypoint budget. A rebuild with "
        "other settings is a reviewed change of the entry.",
        "",
    ]
    L += ["Why each photo folder's cameras and matcher (`registry.json`, `notes`):", ""]
    L += [f"- `{n}`: {s.notes.removeprefix('cameras: ')}" for n, s in scenes.items() if s.type == "photos"]
    L += [
        "",
        "## Validation (fixed pairs)",
        "",
        f"{val['num_pairs']} pairs of {len(val['groups'])} kinds, split by scene (no scene is in both training and "
        "validation; the shipped `nacnet-cpu-v5` lineage trained on none of the validation scenes):",
        "",
        "| kind | scenes | pairs |",
        "|---|---|---|",
    ]
    L += [f"| {g['kind']} | {', '.join(g['scenes'])} | {g['num_pairs']} |" for g in val["groups"]]
    wb = val["wide_baseline"]
    L += [
        "",
        f"**Wide-baseline group** (`validation/wide_baseline.txt`, {wb['num_pairs']} pairs: "
        + ", ".join(f"{k} {v}" for k, v in wb["per_set"].items())
        + "): image pairs of the four validation scenes "
        "with true GT whose GT relative rotation is 30-60 deg (the shared sets' own pairs stop at 30 deg). Image "
        "poses are chained from each set's GT pairs (one GT frame per set: the chain reproduces every GT pair to "
        "< 1e-8 deg); a pair is kept when the true GT explains at least 30 SIFT ratio-test matches within 1 px "
        "and beats 40 perturbed poses (null test, z >= 3). No pose is estimated in the selection.",
        "",
        "Caveat: the photo scenes' pairs passed a check against PoseLib on SIFT ratio matches, so they favour "
        "SIFT + RANSAC; the true-GT scenes and the wide-baseline group do not.",
        "",
        "## Licences",
        "",
        "Weights trained on these scenes inherit their terms; the model card of any such weights lists them. "
        "**Non-commercial** (explicit licence): "
        + ", ".join(f"`{n}`" for n, d in raw.items() if d.get("licence_class") == "non-commercial")
        + ". "
        "**No licence stated** (no rights granted: research use only, at the user's risk): "
        + ", ".join(f"`{n}`" for n, d in raw.items() if d.get("licence_class") == "none stated")
        + ". "
        "**Free for research** (no licence file): "
        + ", ".join(f"`{n}`" for n, d in raw.items() if d.get("licence_class") == "research")
        + ". "
        "**Permissive** (BSD / MIT, images not excluded): "
        + ", ".join(f"`{n}`" for n, d in raw.items() if d.get("licence_class") == "permissive")
        + ".",
        "",
        "| scene | source | licence |",
        "|---|---|---|",
    ]
    L += [f"| {n} | {s.source} | {s.licence} |" for n, s in scenes.items()]
    (HERE / "README.md").write_text("\n".join(L) + "\n")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shared-data", type=Path, default=None)
    ap.add_argument("--wide", action="store_true", help="also recompute validation/wide_baseline.txt")
    a = ap.parse_args()
    shared = a.shared_data or default_shared_data()
    if a.wide:
        from nacnet.data.registry import wide_pairs

        lines, meta = wide_pairs(shared, GT_VALIDATION)
        (HERE / VALIDATION_DIR).mkdir(exist_ok=True)
        (HERE / VALIDATION_DIR / f"{WIDE_SET}.txt").write_text("\n".join(lines) + "\n")
        (HERE / VALIDATION_DIR / f"{WIDE_SET}_meta.jsonl").write_text(
            "".join(json.dumps(m) + "\n" for m in meta if m["kept"])
        )
    val = write_validation(shared)
    write_readme(shared, val)
    print(f"validation: {val['num_pairs']} pairs + {val['wide_baseline']['num_pairs']} wide-baseline; README written")


if __name__ == "__main__":
    main()
