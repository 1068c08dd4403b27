"""Rendered training pairs: every real photo becomes a 3-D scene with exact labels.

The coordinate-space generator (:mod:`nacnet.data.synthetic`) draws matches directly; this
source keeps what real matching does to a pair (SIFT keypoints where real texture is, real
descriptor ambiguity, the real distribution of Lowe ratios and mutual flags) while the geometry,
and so every label, is known exactly.

How a pair is made (:func:`render_pair`; one NumPy ``Generator``, so item ``i`` of
:class:`RenderedPairs` is a pure function of ``(seed, i)``):

1. **Texture and camera 0.** A photo (any image of the data root: the GT scenes' and the photo
   folders' ``images/``) resized to view 0's size (long side in ``size0``, the photo's aspect);
   ``K0`` from a field of view in ``fov_deg`` along the long side, principal point near the
   centre. Pixels follow OpenCV: integer coordinates at pixel centres.
2. **Depth map of camera 0** (:func:`random_depth`): several planes at random orientations and
   depths (a back plane; walls, ground and facades tilted up to ``max_plane_tilt_deg``),
   combined into a *street / room* (the nearest plane along each ray) or an *object / building
   corner* (the farthest of the front-facing planes), bent by a smooth multiplicative
   low-frequency field (``smooth_amplitude``), plus ``num_foreground`` occluding foreground
   pieces (random polygons on their own tilted planes, nearer by ``foreground_depth``) with
   depth discontinuities at their borders. Never a single plane. Depths are in units of the
   distance to the look-at point (only ratios matter).
3. **Camera 1** (:func:`sample_pose`): orbits a look-at point near the image centre by an angle
   drawn in ``[0, wide_from_deg)`` or, with probability ``wide_share``, in ``[wide_from_deg,
   max_rotation_deg]`` (the wide-baseline share), about a random axis orthogonal to the viewing
   direction, at ``camera_distance_ratio`` times camera 0's distance, looking at the point moved
   by up to ``look_at_jitter``, rolled by up to ``max_roll_deg``; redrawn until the
   baseline-to-depth ratio is in ``baseline_range``, the rotation at most ``max_rotation_deg`` and
   at least ``min_overlap`` of view 0 projects into view 1 (the GT scenes: rotation 0-30 deg,
   baseline / depth 0.015-1.25, median 0.3, covisibility mostly above 0.8, ``pairs_meta.jsonl``).
   View 1 has its own resolution (long side ``size1_scale`` times view 0's) and focal length
   (shared with probability ``same_camera_prob``).
4. **Rendering view 1** (:func:`render_view`): forward splatting of camera 0's depth into a
   z-buffer of view 1 (nearest surface wins), holes closed from their neighbours, then a few
   fixed-point steps that put each view-1 ray exactly onto the surface, then inverse warping
   (``cv2.remap``) of the texture, with a depth test: a view-1 pixel whose surface point is
   hidden in view 0 (disocclusion) or outside it shows *filler texture* (the photo flipped and
   shifted), never flat black.
5. **Photometry** per view (:func:`photometric`): exposure, gamma, colour gains, Gaussian blur,
   noise, JPEG.
6. **Matching** with the code that matches real pairs (:func:`nacnet.data.matching.match_images`:
   SIFT-2000, unfiltered nearest neighbours, Lowe ratio and mutual flag).
7. **Labels** (:func:`true_correspondences`): every view-0 keypoint is reprojected with its
   depth; it is *visible* in view 1 when it projects inside view 1, in front of the camera and is
   not hidden there (z-buffer); ``true_match`` = visible and within ``true_match_px`` of the
   matched keypoint. ``labels`` follow the project's epipolar rule (paper Sec. 4.1: OTM displacement <=
   3e-3 and positive depths, :func:`nacnet.data.sample.make_sample`), as for real pairs;
   ``label_rule: reprojection`` also makes every match that is not a ``true_match`` an outlier
   (occluded points, matches on the epipolar line at the wrong place).
8. A pair is **kept** when it has at least ``min_true_inliers`` matches that are both
   ``labels`` inliers and ``true_match``; otherwise the pair is redrawn (a new photo, scene and
   pose, up to ``max_tries``; after that the last draw is returned, flagged ``kept = False``).

Extra keys of the sample dict (besides :mod:`nacnet.data.sample`'s): ``true_match (N,) bool``,
``visible (N,) bool``, ``reproj_px (N,) float32`` (distance of ``kpts1`` to the reprojection,
inf where not visible), ``kept`` (bool), ``tries`` (int), ``photo`` (str), ``rotation_deg``,
``baseline_over_depth``, ``overlap`` (floats).

:class:`RenderedPairs` is the training source (``type: rendered`` in a config); rendered pairs
are cached on disk (``<cache>/rendered/<key>/<i>.npz``, atomic writes), and
``python -m nacnet.data.rendered`` fills the cache (resumable, tqdm).
"""

from __future__ import annotations

import argparse
import hashlib
import os
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
import yaml
from torch.utils.data import Dataset
from tqdm import tqdm

import nacnet
from nacnet.data.cache import cache_root, hash_key, load_npz, save_npz
from nacnet.data.matching import match_images
from nacnet.data.rendered_scene import (  # re-exported: public names of this module (steps 1-3)
    IMAGE_SUFFIXES,
    LABEL_RULES,
    RenderedConfig,
    _rotation,  # noqa: F401 (re-exported for tests)
    depth_edges,
    intrinsics,
    list_photo_sets,
    pixel_rays,
    plane_depth,
    random_depth,
    read_photo,
    rotation_angle_deg,
    sample_depth,
    sample_pose,
    select_photos,
)
from nacnet.data.rendered_views import (  # re-exported: public names of this module (steps 4-5, 7)
    draw_scene,
    photometric,
    render_view,
    true_correspondences,
)
from nacnet.data.sample import make_sample
from nacnet.geometry import essential_from_pose

__all__ = [
    "IMAGE_SUFFIXES",
    "LABEL_RULES",
    "VALIDATION_SCENES",
    "RenderedConfig",
    "RenderedPairs",
    "build_rendered_source",
    "code_digest",
    "depth_edges",
    "draw_scene",
    "intrinsics",
    "list_photo_sets",
    "main",
    "photometric",
    "pixel_rays",
    "plane_depth",
    "random_depth",
    "read_photo",
    "render_pair",
    "render_view",
    "rotation_angle_deg",
    "sample_depth",
    "sample_pose",
    "select_photos",
    "true_correspondences",
]

_CACHE_NAMESPACE = "rendered"
_CACHE_VERSION = 1


# ----------------------------------------------------------------------------- pairs


def render_pair(
    rng: np.random.Generator,
    photo: np.ndarray,
    config: RenderedConfig | None = None,
    name: str = "",
    return_scene: bool = False,
) -> dict[str, Any] | None:
    """One rendered pair of ``photo`` (module docstring): the sample dict of
    :func:`nacnet.data.sample.make_sample` (pixel ``kpts0/1``, ``K0/1``, unit ``t``, OTM
    ``labels``, ``ratios``, ``mutual``, image sizes) plus ``true_match``, ``visible``,
    ``reproj_px`` and the scene info, and ``kept`` (enough true inliers); ``None`` if no pose
    passed the checks. The rendered views are returned under ``image0`` / ``image1`` (uint8 BGR);
    with ``return_scene``, the :func:`draw_scene` dict (depth maps, unnormalized ``t``) under ``scene``."""
    cfg = config or RenderedConfig()
    sc = draw_scene(rng, photo, cfg)
    if sc is None:
        return None
    v0 = photometric(sc["image0"], rng, cfg)
    v1 = photometric(sc["image1"], rng, cfg)
    m = match_images(v0, v1, cfg.max_keypoints, max_size=None, cache=False)
    tc = true_correspondences(
        m["kpts0"], m["kpts1"], sc["depth0"], sc["depth1"], sc["K0"], sc["K1"], sc["R"], sc["t"], sc["size1"]
    )
    true_match = tc["visible"] & (tc["reproj_px"] <= cfg.true_match_px)
    s = make_sample(
        sc["R"],
        sc["t"],
        kpts0=m["kpts0"],
        kpts1=m["kpts1"],
        K0=sc["K0"],
        K1=sc["K1"],
        name=name,
        ratios=m["ratios"],
        mutual=m["mutual"],
        image_size0=tuple(float(v) for v in sc["size0"]),
        image_size1=tuple(float(v) for v in sc["size1"]),
    )
    tm = torch.from_numpy(true_match)
    if cfg.label_rule == "reprojection":
        s["labels"] = s["labels"] & tm
        s["x_clean"] = torch.where(s["labels"][:, None], s["x_clean"], s["x"])
    n_true = int((s["labels"] & tm).sum())
    s.update(
        true_match=tm,
        visible=torch.from_numpy(tc["visible"]),
        reproj_px=torch.from_numpy(tc["reproj_px"].astype(np.float32)),
        kept=n_true >= cfg.min_true_inliers,
        true_inliers=n_true,
        image0=v0,
        image1=v1,
        **{k: v for k, v in sc["info"].items()},
    )
    if return_scene:
        s["scene"] = sc
    return s


# ----------------------------------------------------------------------------- dataset and cache

# per-pair arrays of a cache entry (the sample's tensors; images are not stored)
_STORED = (
    "kpts0",
    "kpts1",
    "K0",
    "K1",
    "R",
    "t",
    "x",
    "x_clean",
    "labels",
    "ratios",
    "mutual",
    "virtual",
    "image_size0",
    "image_size1",
    "true_match",
    "visible",
    "reproj_px",
)
_INFO = (
    "rotation_deg",
    "orbit_deg",
    "baseline_over_depth",
    "overlap",
    "wide",
    "num_planes",
    "num_foreground",
    "true_inliers",
    "tries",
)


def code_digest() -> str:
    """Digest of the code a rendered pair depends on (this module and its ``rendered_scene`` /
    ``rendered_views`` parts, the SIFT matcher, the sample builder and :mod:`nacnet.geometry`) and
    of OpenCV's version."""
    pkg = Path(nacnet.__file__).resolve().parent
    h = hashlib.blake2b(digest_size=16)
    h.update(cv2.__version__.encode())
    for pattern in ("data/rendered*.py", "data/matching.py", "data/sample.py", "geometry/*.py"):
        for f in sorted(pkg.glob(pattern)):
            h.update(str(f.relative_to(pkg)).encode())
            h.update(f.read_bytes())
    return h.hexdigest()


class RenderedPairs(Dataset):
    """``num_pairs`` rendered pairs from ``photos``; item ``i`` is drawn from ``(seed, i)`` alone
    (photo, scene, pose, photometry), so it is identical in every worker, run and resume.

    Items are sample dicts (module docstring) named ``"rendered/{seed}-{i}/{photo stem}"``. With
    ``cache`` (default), a pair is rendered once and stored as ``<cache root>/rendered/<key>/
    <i>.npz`` (atomic write), the key hashing the config, the seed, the photo list (paths and
    sizes) and :func:`code_digest`; :meth:`fill` renders every missing item (resumable).

    Args:
        photos: image paths (e.g. :func:`select_photos`).
        config: :class:`RenderedConfig` or a mapping of its fields.
        num_pairs: items of the set.
        seed: the set's seed.
        cache: read / write the disk cache.
        cache_dir: cache root (default ``$NACNET_CACHE`` or ``~/.cache/nacnet``).
    """

    def __init__(
        self,
        photos: Sequence[str | os.PathLike],
        config: RenderedConfig | Mapping[str, Any] | None = None,
        num_pairs: int = 1000,
        seed: int = 0,
        cache: bool = True,
        cache_dir: str | os.PathLike | None = None,
    ) -> None:
        if config is None or isinstance(config, Mapping):
            config = RenderedConfig.from_dict(config)
        if not isinstance(config, RenderedConfig):
            raise ValueError(f"config: expected a RenderedConfig or a mapping, got {type(config).__name__}")  # noqa: TRY004
        if isinstance(num_pairs, bool) or not isinstance(num_pairs, (int, np.integer)) or num_pairs < 0:
            raise ValueError(f"num_pairs: expected a non-negative integer, got {num_pairs!r}")
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"seed: expected a non-negative integer, got {seed!r}")
        self.photos = [Path(p) for p in photos]
        if not self.photos:
            raise ValueError("photos: expected at least one image path")
        missing = [str(p) for p in self.photos if not p.is_file()]
        if missing:
            raise FileNotFoundError(f"{len(missing)} photo(s) not found: {', '.join(missing[:3])}")
        self.config, self.num_pairs, self.seed, self.cache = config, int(num_pairs), int(seed), bool(cache)
        self.cache_dir = cache_dir
        self._folder: Path | None = None

    def __len__(self) -> int:
        return self.num_pairs

    @property
    def folder(self) -> Path:
        """The cache folder of this set's pairs."""
        if self._folder is None:
            photos = [(str(p.resolve()), p.stat().st_size) for p in self.photos]
            key = hash_key(_CACHE_VERSION, code_digest(), sorted(self.config.to_dict().items()), self.seed, photos)
            self._folder = cache_root(self.cache_dir) / _CACHE_NAMESPACE / key
        return self._folder

    def _index(self, i: int) -> int:
        if isinstance(i, bool) or not isinstance(i, (int, np.integer)):
            raise TypeError(f"RenderedPairs indices must be integers, got {type(i).__name__}")
        i = int(i)
        if i < 0:
            i += self.num_pairs
        if not 0 <= i < self.num_pairs:
            raise IndexError(f"index {i} out of range for {self.num_pairs} rendered pairs")
        return i

    def render(self, i: int, keep_images: bool = False) -> dict[str, Any]:
        """Render item ``i`` (no cache): up to ``max_tries`` draws of ``default_rng([seed, i, try])``
        until one is kept."""
        i = self._index(i)
        last = None
        for k in range(self.config.max_tries):
            rng = np.random.default_rng([self.seed, i, k])
            photo = self.photos[int(rng.integers(len(self.photos)))]
            s = render_pair(
                rng,
                read_photo(photo),
                self.config,
                name=f"rendered/{self.seed}-{i}/{photo.parent.parent.name}-{photo.stem}",
            )
            if s is None:
                continue
            s["tries"], s["photo"] = k + 1, str(photo)
            last = s
            if s["kept"]:
                break
        if last is None:
            raise RuntimeError(
                f"rendered item {i}: no pose passed the checks in {self.config.max_tries} draws "
                "(loosen min_overlap / baseline_range)"
            )
        if not keep_images:
            last.pop("image0", None)
            last.pop("image1", None)
        return last

    def __getitem__(self, i: int) -> dict[str, Any]:
        i = self._index(i)
        if self.cache:
            hit = self._load(i)
            if hit is not None:
                return hit
        s = self.render(i)
        if self.cache:
            self._save(i, s)
        return s

    def _path(self, i: int) -> Path:
        return self.folder / f"{i:07d}.npz"

    def _save(self, i: int, s: Mapping[str, Any]) -> None:
        arrays = {k: (s[k].numpy() if torch.is_tensor(s[k]) else np.asarray(s[k])) for k in _STORED}
        arrays.update({k: np.asarray(float(s[k])) for k in _INFO})
        arrays.update(
            kept=np.asarray(bool(s["kept"])),
            name=np.asarray(str(s["name"])),
            photo=np.asarray(str(s["photo"])),
            kind=np.asarray(str(s["kind"])),
        )
        try:
            self._path(i).parent.mkdir(parents=True, exist_ok=True)
            save_npz(self._path(i), arrays)
        except OSError:  # a read-only or full cache only costs the next run the time
            pass

    def _load(self, i: int) -> dict[str, Any] | None:
        z = load_npz(self._path(i))
        if z is None or not set(_STORED) <= set(z):
            return None
        out: dict[str, Any] = {}
        for k in _STORED:
            v = torch.from_numpy(np.ascontiguousarray(z[k]))
            out[k] = v
        out["E"] = essential_from_pose(out["R"][None], out["t"][None])[0]
        for k in _INFO:
            out[k] = float(z[k])
        out.update(kept=bool(z["kept"]), name=str(z["name"]), photo=str(z["photo"]), kind=str(z["kind"]))
        return out

    def cached(self, i: int) -> bool:
        """Whether item ``i`` is in the disk cache."""
        return self._path(self._index(i)).is_file()

    def fill(self, progress: bool = True, indices: Sequence[int] | None = None) -> int:
        """Render (and cache) every item not yet cached (tqdm progress); returns how many were
        rendered. Resumable: an interrupted fill keeps what it wrote."""
        if not self.cache:
            raise ValueError("fill needs the disk cache (cache=True)")
        todo = [i for i in (indices if indices is not None else range(self.num_pairs)) if not self.cached(i)]
        for i in tqdm(todo, desc="rendering pairs", unit="pair", disable=not progress):
            self._save(i, self.render(i))
        return len(todo)


def build_rendered_source(src: Mapping[str, Any], data_root: str) -> RenderedPairs:
    """The :class:`RenderedPairs` of a resolved ``type: rendered`` source config (keys of
    :data:`nacnet.config.SOURCE_SCHEMAS` ``["rendered"]``); ``root`` null: ``data_root``;
    ``exclude`` null: the :data:`VALIDATION_SCENES` found under the root."""
    root = os.path.expanduser(str(src.get("root") or data_root))
    exclude = src.get("exclude")
    if exclude is None:  # the validation scenes never serve as textures
        found = list_photo_sets(root)
        exclude = [n for n in VALIDATION_SCENES if n in found]
    photos = select_photos(root, src.get("sets") or (), exclude)
    return RenderedPairs(
        photos,
        RenderedConfig.from_dict(src.get("config") or {}),
        num_pairs=src["num_pairs"],
        seed=src["seed"],
        cache=src.get("disk_cache", True),
        cache_dir=src.get("cache_dir"),
    )


# validation scenes of the project's protocol (nacnet/configs/cpu-campaign.yaml and the photo
# sets of the model card's validation, nacnet/weights/nacnet-cpu-v5.md): never used as textures
# by default
VALIDATION_SCENES = (
    "strecha_castlep30",
    "middlebury_dino",
    "sceaux_castle",
    "bundler_kermit",
    "hloc_sacre_coeur",
    "vggsfm_british_museum",
    "vggsfm_kitchen",
)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m nacnet.data.rendered``: fill the cache of a rendered set."""
    p = argparse.ArgumentParser(
        prog="python -m nacnet.data.rendered", description="Render pairs from photos into the disk cache (resumable)."
    )
    p.add_argument(
        "--root",
        default=os.environ.get("NACNET_SHARED_DATA", "../shared/data"),
        help="data root (set folders with images/, photos/<name>/images)",
    )
    p.add_argument("--sets", nargs="*", default=[], help="photo sets (default: all found)")
    p.add_argument(
        "--exclude",
        nargs="*",
        default=None,
        help="sets left out (default: the validation scenes found under --root, VALIDATION_SCENES)",
    )
    p.add_argument("--num-pairs", type=int, default=1000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--start", type=int, default=0, help="first item to render")
    p.add_argument("--stop", type=int, default=None, help="one past the last item (default: num-pairs)")
    p.add_argument("--config", default=None, help="YAML file of RenderedConfig fields")
    p.add_argument("--cache-dir", default=None)
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    conf = None
    if a.config:
        conf = yaml.safe_load(Path(a.config).read_text()) or {}
    ds = build_rendered_source(
        {
            "root": a.root,
            "sets": a.sets,
            "exclude": a.exclude,
            "config": conf,
            "num_pairs": a.num_pairs,
            "seed": a.seed,
            "cache_dir": a.cache_dir,
        },
        a.root,
    )
    stop = a.num_pairs if a.stop is None else min(a.stop, a.num_pairs)
    n = ds.fill(progress=not a.no_progress, indices=range(a.start, stop))
    print(f"rendered {n} pair(s) into {ds.folder}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
