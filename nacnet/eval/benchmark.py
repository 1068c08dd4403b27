"""Benchmark of relative-pose estimators on real pairs: nacnet against the classical baselines.

::

    from nacnet.eval.benchmark import BenchmarkConfig, run_benchmark
    result = run_benchmark(["../shared/data/lund_door"], BenchmarkConfig(methods=("opencv-ransac",
                           "poselib")), out_dir="out/")   # writes results.md/.json, curves.png

Every method is a small wrapper (:class:`ClassicalEstimator`, :class:`NACNetEstimator`) called
on one sample dict (:mod:`nacnet.data.sample`) that returns the same :class:`PairEstimate` dict;
:func:`evaluate_pair` turns it into a per-pair record (pose errors, inlier-mask scores, time,
memory), :func:`nacnet.eval.report.summarize` into a table row.

Methods (:data:`METHODS`):

- ``opencv-ransac``, ``opencv-lo-ransac`` (``USAC_DEFAULT``), ``opencv-gc-ransac``
  (``USAC_ACCURATE``), ``opencv-magsac`` (``USAC_MAGSAC``, MAGSAC++), ``poselib`` (PoseLib 2.x):
  :func:`nacnet.eval.baselines.estimate` (``findEssentialMat`` on normalized coordinates, then
  ``recoverPose``; OpenCV with 1 thread, ``prob`` 0.999, ``maxIters`` 1000). Their input is by
  default the ratio-test filtered matches (``ratio < 0.8``, as the paper's baselines).
- ``nacnet``: the network on the unfiltered matches (the lineage's protocol, no RANSAC):
  predicted inliers = outlier probability < 0.5; pose from the predicted E on the original
  coordinates with the cheirality test of ``cv2.recoverPose``
  (:func:`nacnet.eval.protocol.pose_from_prediction`); fewer than 5 predicted inliers = failure.
- ``nacnet+refine`` (beyond the paper; the API's default): ``nacnet``'s pose, then PoseLib's
  robust nonlinear refinement on the matches the network trusts (:mod:`nacnet.refine`), still
  RANSAC-free. ``nacnet`` is the paper's raw output (the API's ``refine=False``).
- ``nacnet+ransac``: the network's predicted inliers, then OpenCV RANSAC (the ``opencv-ransac``
  default threshold) on them, as the paper's appendix.
- ``nacnet+poselib``: the hybrid mode (``mode="hybrid"`` of the API, :mod:`nacnet.hybrid` with
  its default :class:`~nacnet.hybrid.HybridOptions`; the threshold override sets its
  ``threshold_px``): the network's inlier probabilities choose and order the matches for
  PoseLib's LO-RANSAC (seed ``seed``); the refined RANSAC-free pose (``nacnet+refine``'s)
  where PoseLib finds no model. Its time is the network, the refinement and PoseLib together.

The RANSAC-free rows record each pair's ``quality`` (:mod:`nacnet.quality`); the report adds,
under each set's table, the same metrics on the *trusted* subset (quality >=
:data:`nacnet.quality.QUALITY_MIN`) beside the full set, with the share of trusted poses more
than 20 deg off.

Both network methods go through :func:`nacnet.api.estimate_from_normalized` with
``checks=False`` and ``max_matches=None`` (the lineage's protocol, the network sees every match).
A side-information model (``NACNet(side_info=[...])``, beyond the paper) also gets each sample's
``ratios`` / ``mutual`` (image folders: from the matcher; OANet HDF5 files: their ``ratios`` /
``mutuals`` groups, and a file without a group the model reads is refused before any work).

Inputs: an image-pair folder (``pairs.txt`` + images, the format of the shared development sets;
a folder whose sub-folders are such sets stands for all of them) is matched with the same SIFT-2000
nearest-neighbour matcher and cache as the training data (:class:`nacnet.data.ImagePairDataset`);
an OANet-layout HDF5 file uses its stored matches (:class:`nacnet.data.oanet_hdf5.OANetHDF5Dataset`),
see :func:`pixel_inputs` for how the classical methods get pixel coordinates there.

Thresholds are in pixels and converted to normalized units by the pair's mean focal length.
Defaults: :func:`nacnet.eval.baselines.default_threshold_px` (tuned on the development sets by
mean mAP@5); MAGSAC++'s threshold is its maximum noise scale sigma_max and is tuned on its own.
``sweep=True`` runs every classical method at each of :data:`~nacnet.eval.baselines.SWEEP_THRESHOLDS_PX`.

Measurements: ``time_s`` is the wall time of the estimation alone (not SIFT, not data loading,
not the ratio filter): for OpenCV / PoseLib the robust estimation and the pose recovery, for
nacnet the network forward, the weighted DLT (inside the forward) and the pose, at batch size 1.
Everything runs on one CPU thread by default (OpenCV ``num_threads=1``, PoseLib is
single-threaded, ``torch_threads=1``): on a loaded machine torch's intra-op threads can cost
100x (seen here: 1.7 s vs 18 ms for a small model's forward with 2 threads on 2 busy cores).
Peak memory: on Linux the *resident set size* high-water mark above the RSS before the call
(``/proc/self/status`` ``VmHWM - VmRSS``, reset per pair through ``/proc/self/clear_refs``), which
sees OpenCV, PoseLib and torch CPU allocations alike (tracemalloc sees none of them); memory the
allocator reuses from earlier pairs is not counted, so it is a lower bound. nacnet on CUDA reports
``torch.cuda.max_memory_allocated`` above the allocation before the call. The report names which.

Determinism: OpenCV's estimators use fixed internal seeds, PoseLib gets ``seed``, the network is
deterministic in eval mode on CPU; two runs give identical errors (times and memory differ).

Resume: every pair's record is appended to ``<out>/pairs/<set>/<method>-<key>.jsonl`` as soon as
it is computed (the key hashes the data and every setting that changes the result), so an
interrupted benchmark continues where it stopped; ``resume=False`` recomputes everything.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import json
import os
import platform
import re
import shlex
import sys
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypedDict

import numpy as np
import torch

from nacnet.data.cache import file_digest, hash_key
from nacnet.eval import baselines
from nacnet.eval import report as rep
from nacnet.eval.metrics import classification_scores

__all__ = [
    "CLASSICAL_METHODS",
    "NETWORK_METHODS",
    "METHODS",
    "INPUTS",
    "BenchmarkConfig",
    "Variant",
    "PairEstimate",
    "ClassicalEstimator",
    "NACNetEstimator",
    "DataSource",
    "parse_methods",
    "parse_thresholds",
    "resolve_sources",
    "build_variants",
    "pixel_inputs",
    "evaluate_pair",
    "run_benchmark",
    "render_markdown",
]

CLASSICAL_METHODS: tuple[str, ...] = baselines.METHODS
NETWORK_METHODS: tuple[str, ...] = ("nacnet", "nacnet+refine", "nacnet+ransac", "nacnet+poselib")
RANSAC_FREE_METHODS: tuple[str, ...] = ("nacnet", "nacnet+refine")  # no threshold, no sampling
METHODS: tuple[str, ...] = CLASSICAL_METHODS + NETWORK_METHODS
INPUTS: tuple[str, ...] = ("ratio", "all")  # ratio-test filtered matches, or all of them
HDF5_SUFFIXES = (".h5", ".hdf5", ".hdf")
MIN_INLIERS = 5  # fewer predicted inliers: the pair fails (docs/benchmark.md, protocol)
_RESULTS_VERSION = 2  # bump when a record's content or its computation changes


# ----------------------------------------------------------------------------------------------
# Configuration


def parse_methods(spec: str | Sequence[str]) -> tuple[str, ...]:
    """Method names from ``"a,b,c"`` (or a sequence); ``"classical"`` expands to every classical
    method, ``"all"`` to every method. Order is kept, duplicates dropped."""
    items = spec.split(",") if isinstance(spec, str) else list(spec)
    out: list[str] = []
    for raw in items:
        name = str(raw).strip()
        if not name:
            continue
        expanded = {"all": METHODS, "classical": CLASSICAL_METHODS}.get(name, (name,))
        for m in expanded:
            if m not in METHODS:
                raise ValueError(
                    f"unknown method {m!r}; expected a comma-separated list of "
                    f"{', '.join(METHODS)} (or 'classical', 'all')"
                )
            if m not in out:
                out.append(m)
    if not out:
        raise ValueError("no method given; expected e.g. --methods opencv-ransac,poselib")
    return tuple(out)


def _positive_px(value: Any, what: str) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{what}: expected a positive number of pixels, got {value!r}") from None
    if not np.isfinite(v) or v <= 0:
        raise ValueError(f"{what}: expected a positive number of pixels, got {value!r}")
    return v


def parse_thresholds(spec: str | float | Mapping[str, float] | None) -> dict[str, float]:
    """Pixel threshold overrides: a number (every thresholded method: the classical ones and
    ``nacnet+ransac``), ``"method=px,method=px"``, or a mapping. Returns ``{method: px}`` with the
    key ``"*"`` for the number form."""
    if spec is None or spec == "":
        return {}
    if isinstance(spec, Mapping):
        items = list(spec.items())
    elif isinstance(spec, (int, float)) and not isinstance(spec, bool):
        items = [("*", spec)]
    else:
        items = []
        for part in str(spec).split(","):
            part = part.strip()
            if not part:
                continue
            if "=" in part:
                k, v = part.split("=", 1)
                items.append((k.strip(), v.strip()))
            else:
                items.append(("*", part))
    out: dict[str, float] = {}
    for k, v in items:
        if k != "*" and (k not in METHODS or k in RANSAC_FREE_METHODS):
            valid = [m for m in METHODS if m not in RANSAC_FREE_METHODS]
            raise ValueError(f"threshold for unknown or unthresholded method {k!r}; expected one of {', '.join(valid)}")
        out[k] = _positive_px(v, f"threshold of {k}" if k != "*" else "threshold")
    return out


@dataclass
class BenchmarkConfig:
    """Settings of a benchmark run (every field is also a CLI flag of ``nacnet benchmark``).

    - ``methods``: names from :data:`METHODS`.
    - ``thresholds_px``: pixel threshold overrides, see :func:`parse_thresholds`; methods not
      named use :func:`nacnet.eval.baselines.default_threshold_px` for their input.
    - ``sweep``: also run every classical method at each of ``sweep_thresholds_px``.
    - ``ratio``: Lowe ratio of the ratio-test filter (``ratios < ratio``), default 0.8.
    - ``classical_input`` / ``nacnet_input``: ``"ratio"`` (filtered) or ``"all"`` matches;
      defaults ``"ratio"`` (the paper's baselines) and ``"all"`` (the lineage's protocol).
    - ``weights``: nacnet weights name or path (default: the shipped default weights).
    - ``device``: torch device of the network (default ``"cpu"``).
    - ``precision``: the network's precision, ``"fp32"``, ``"bf16"`` or ``"auto"`` (default:
      bf16 where the device has bf16 matrix instructions; a ``model`` object passed to
      :func:`run_benchmark` keeps its own unless this is ``"fp32"`` / ``"bf16"``).
    - ``compile``: ``torch.compile`` the network (:meth:`nacnet.NACNet.set_compile`); the
      one-time compile happens in the warm-up, outside the timed pairs.
    - ``torch_threads``: ``torch.set_num_threads`` during the run (default 1, single-threaded as
      the classical methods; None leaves torch's setting); restored afterwards.
    - ``seed``: seed of PoseLib's RANSAC (OpenCV's are fixed internally, see baselines).
    - ``max_pairs``: only the first ``max_pairs`` pairs of each set (None: all).
    - ``opencv_max_iters``, ``opencv_prob``: OpenCV RANSAC settings (1000, 0.999).
    - ``poselib_max_iters``: PoseLib's ``max_iterations`` (None: its default 100000).
    - ``max_keypoints``, ``cache_dir``: SIFT settings of image folders (2000; default cache).
    - ``assume_focal_px``: focal length for samples without intrinsics (see :func:`pixel_inputs`).
    - ``resume``: reuse per-pair records of an earlier run in the same ``out_dir``.
    - ``progress``: tqdm progress bars.
    """

    methods: tuple[str, ...] = CLASSICAL_METHODS
    thresholds_px: Mapping[str, float] = field(default_factory=dict)
    sweep: bool = False
    sweep_thresholds_px: tuple[float, ...] = baselines.SWEEP_THRESHOLDS_PX
    ratio: float = baselines.RATIO_THRESHOLD
    classical_input: str = "ratio"
    nacnet_input: str = "all"
    weights: str | None = None
    device: str = "cpu"
    precision: str = "auto"
    compile: bool = False
    torch_threads: int | None = 1
    seed: int = 0
    max_pairs: int | None = None
    opencv_max_iters: int = 1000
    opencv_prob: float = 0.999
    poselib_max_iters: int | None = None
    max_keypoints: int = 2000
    cache_dir: str | None = None
    assume_focal_px: float | None = None
    resume: bool = True
    progress: bool = True

    def __post_init__(self) -> None:
        self.methods = parse_methods(self.methods)
        if self.precision is None or str(self.precision).lower() == "auto":
            self.precision = "auto"
        else:
            from nacnet.models.nacnet import check_precision

            self.precision = check_precision(self.precision, "precision (fp32, bf16 or auto)")
        self.thresholds_px = parse_thresholds(self.thresholds_px)
        self.sweep_thresholds_px = tuple(_positive_px(v, "sweep threshold") for v in self.sweep_thresholds_px)
        if not self.sweep_thresholds_px:
            raise ValueError("sweep_thresholds_px: expected at least one threshold")
        try:
            self.ratio = float(self.ratio)
        except (TypeError, ValueError):
            raise ValueError(f"ratio: expected a number in (0, 1], got {self.ratio!r}") from None
        if not 0.0 < self.ratio <= 1.0:
            raise ValueError(f"ratio: expected a number in (0, 1], got {self.ratio!r}")
        for name in ("classical_input", "nacnet_input"):
            if getattr(self, name) not in INPUTS:
                raise ValueError(f"{name}: expected one of {INPUTS}, got {getattr(self, name)!r}")
        for name, allow_none in (
            ("seed", False),
            ("max_pairs", True),
            ("opencv_max_iters", False),
            ("poselib_max_iters", True),
            ("torch_threads", True),
            ("max_keypoints", False),
        ):
            v = getattr(self, name)
            if v is None and allow_none:
                continue
            low = 0 if name == "seed" else 1
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < low:
                raise ValueError(f"{name}: expected an integer >= {low}{' or None' if allow_none else ''}, got {v!r}")
        if self.assume_focal_px is not None:
            self.assume_focal_px = _positive_px(self.assume_focal_px, "assume_focal_px")
        if not 0.0 < float(self.opencv_prob) < 1.0:
            raise ValueError(f"opencv_prob: expected a probability in (0, 1), got {self.opencv_prob!r}")
        try:
            self.device = str(torch.device(self.device))
        except (RuntimeError, TypeError) as exc:
            raise ValueError(f"device: not a torch device: {self.device!r} ({exc})") from None
        if self.device.startswith("cuda") and not torch.cuda.is_available():
            raise ValueError(f"device {self.device!r} requested but CUDA is not available")


@dataclass(frozen=True)
class Variant:
    """One table row: a method with its input and threshold.

    ``threshold_px`` is None for ``nacnet`` (no threshold). ``label`` is the row name
    (``method`` or ``method@Xpx`` in a sweep); ``default`` marks the default-threshold row.
    """

    method: str
    input: str
    threshold_px: float | None
    label: str
    default: bool = True

    @property
    def threshold_text(self) -> str:
        if self.method == "nacnet":
            return "p_out < 0.5"
        if self.method == "nacnet+refine":
            return "p_out < 0.5, refined"
        return f"{self.threshold_px:g} px"


def _input_text(input_: str, ratio: float) -> str:
    return f"ratio<{ratio:g}" if input_ == "ratio" else "all"


def build_variants(config: BenchmarkConfig) -> list[Variant]:
    """The rows of a run: each method at its default (or overridden) threshold, plus, with
    ``config.sweep``, every classical method at each sweep threshold."""
    out: list[Variant] = []
    over = config.thresholds_px
    for m in config.methods:
        if m in RANSAC_FREE_METHODS:
            out.append(Variant(m, config.nacnet_input, None, m))
            continue
        if m == "nacnet+ransac":
            th = over.get(m, over.get("*", baselines.default_threshold_px("opencv-ransac", ratio_filtered=True)))
            out.append(Variant(m, config.nacnet_input, float(th), m))
            continue
        if m == "nacnet+poselib":
            from nacnet.hybrid import HybridOptions

            out.append(
                Variant(m, config.nacnet_input, float(over.get(m, over.get("*", HybridOptions().threshold_px))), m)
            )
            continue
        default = over.get(
            m, over.get("*", baselines.default_threshold_px(m, ratio_filtered=config.classical_input == "ratio"))
        )
        if not config.sweep:
            out.append(Variant(m, config.classical_input, float(default), m))
            continue
        ths = list(config.sweep_thresholds_px)
        if float(default) not in ths:
            ths.append(float(default))
        for th in sorted(ths):
            out.append(Variant(m, config.classical_input, float(th), f"{m}@{th:g}px", default=th == default))
    return out


# ----------------------------------------------------------------------------------------------
# Data


@dataclass
class DataSource:
    """One evaluated set: ``name``, its ``path``, ``kind`` (``"folder"`` or ``"hdf5"``), the
    ``dataset`` (indexable, yields sample dicts) and ``key`` (a hash of its content and the
    matching settings, for the resume store)."""

    name: str
    path: Path
    kind: str
    dataset: Any
    key: str

    def __len__(self) -> int:
        return len(self.dataset)


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", text).strip("_") or "set"


def resolve_sources(paths: Sequence[str | os.PathLike], config: BenchmarkConfig) -> list[DataSource]:
    """Data sources of the given paths (see module docstring): image-pair folders (a folder with
    ``pairs.txt``, or a folder of such folders: each becomes a source) and OANet HDF5 files."""
    from nacnet.data.image_pairs import PAIRS_FILE, ImagePairDataset, list_sets

    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    if not paths:
        raise ValueError("no data given; expected --data PATH (an image-pair folder or an HDF5 file)")
    sources: list[DataSource] = []
    for raw in paths:
        p = Path(raw).expanduser()
        if not p.exists():
            raise FileNotFoundError(f"data not found: {p}")
        if p.is_file():
            if p.suffix.lower() not in HDF5_SUFFIXES:
                raise ValueError(
                    f"{p}: expected an image-pair folder (with {PAIRS_FILE}) or an OANet HDF5 "
                    f"file ({', '.join(HDF5_SUFFIXES)})"
                )
            sources.append(_hdf5_source(p))
            continue
        sets = list_sets(p)
        if not sets:
            raise ValueError(
                f"{p}: no {PAIRS_FILE} in this folder or its sub-folders; expected an image-pair "
                "folder (see the SuperGlue pairs format in the nacnet docs, docs/data.md)"
            )
        for s in sets:
            ds = ImagePairDataset(s, max_keypoints=config.max_keypoints, cache_dir=config.cache_dir)
            key = hash_key("folder", str(s.resolve()), file_digest(s / PAIRS_FILE), config.max_keypoints, ds.max_size)
            sources.append(DataSource(ds.name, s, "folder", ds, key))
    names = [s.name for s in sources]
    for s in sources:  # two sets with the same folder name: disambiguate by the parent folder
        if names.count(s.name) > 1:
            s.name = f"{s.path.parent.name}/{s.name}"
    return sources


def _hdf5_source(path: Path) -> DataSource:
    try:
        from nacnet.data.oanet_hdf5 import OANetHDF5Dataset
    except ImportError as exc:
        raise ValueError(
            f"{path}: reading OANet HDF5 files needs nacnet.data.oanet_hdf5, which this build lacks ({exc})"
        ) from None
    ds = OANetHDF5Dataset(path)
    st = path.stat()
    key = hash_key("hdf5", str(path.resolve()), st.st_size, st.st_mtime_ns)
    return DataSource(path.stem, path, "hdf5", ds, key)


def _np(a: Any, dtype: Any = np.float64) -> np.ndarray:
    if torch.is_tensor(a):
        a = a.detach().cpu().numpy()
    return np.asarray(a, dtype=dtype)


def pixel_inputs(
    sample: Mapping[str, Any], focal_px: float | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Pixel matches and intrinsics ``(kpts0, kpts1 (N, 2), K0, K1 (3, 3))`` of a sample, for
    the classical methods (whose thresholds are in pixels).

    Image-pair folders carry ``kpts0/1`` and ``K0/1``: returned as they are. Samples with only
    normalized ``x`` (OANet HDF5) use their ``K0/K1`` (built by
    :class:`~nacnet.data.oanet_hdf5.OANetHDF5Dataset` from ``cx1s, cy1s, f1s, ...``):
    ``kpts = K [x, 1]``, which the estimators normalize back exactly. Without intrinsics,
    ``focal_px`` (``--assume-focal``) gives ``K = diag(f, f, 1)`` and ``kpts = f x``: the
    principal point does not matter to the estimation, only the px -> normalized conversion of
    the threshold (``px / f``) does. Neither: ``ValueError``.
    """
    if all(sample.get(k) is not None for k in ("kpts0", "kpts1", "K0", "K1")):
        return _np(sample["kpts0"]), _np(sample["kpts1"]), _np(sample["K0"]), _np(sample["K1"])
    x = _np(sample["x"])
    if x.ndim != 2 or x.shape[1] != 4:
        raise ValueError(f"sample {sample.get('name', '')!r}: x must be (N, 4), got {x.shape}")
    Ks = []
    for key in ("K0", "K1"):
        if sample.get(key) is not None:
            Ks.append(_np(sample[key]))
        elif focal_px is not None:
            Ks.append(np.diag([float(focal_px), float(focal_px), 1.0]))
        else:
            raise ValueError(
                f"sample {sample.get('name', '')!r} has normalized matches but no intrinsics {key}: "
                "the classical methods' pixel thresholds cannot be converted; give the focal length "
                "(--assume-focal PX) or use data with intrinsics (OANet cx1s/cy1s/f1s groups)"
            )
    ones = np.ones((len(x), 1))
    k0 = (np.concatenate([x[:, :2], ones], 1) @ Ks[0].T)[:, :2]
    k1 = (np.concatenate([x[:, 2:], ones], 1) @ Ks[1].T)[:, :2]
    return k0, k1, Ks[0], Ks[1]


def _input_mask(sample: Mapping[str, Any], input_: str, ratio: float) -> np.ndarray:
    n = int(sample["x"].shape[0])
    if input_ == "all":
        return np.ones(n, dtype=bool)
    ratios = sample.get("ratios")
    if ratios is None:
        raise ValueError(f"sample {sample.get('name', '')!r} has no Lowe ratios; use the unfiltered input")
    return baselines.ratio_filter(ratios, ratio)


# ----------------------------------------------------------------------------------------------
# Estimators


class PairEstimate(TypedDict):
    """What every estimator wrapper returns for one pair.

    ``R (3, 3)``, ``t (3,)`` (``T_0to1``, unit t) or None on failure; ``inliers (N,)`` bool over
    *all* N matches of the sample (False for matches the method was not given); ``success``;
    ``reason`` (why it failed, else ""); ``time_s`` (estimation alone); ``num_input`` (matches
    given to the method); ``num_inliers``; ``quality`` (RANSAC-free nacnet rows: the pair's
    :mod:`nacnet.quality` score; absent or None elsewhere).
    """

    R: np.ndarray | None
    t: np.ndarray | None
    inliers: np.ndarray
    success: bool
    reason: str
    time_s: float
    num_input: int
    num_inliers: int
    quality: float | None


class ClassicalEstimator:
    """A classical method of :mod:`nacnet.eval.baselines` on the (optionally ratio-filtered)
    pixel matches of a sample; ``__call__(sample) -> PairEstimate``."""

    def __init__(self, variant: Variant, config: BenchmarkConfig) -> None:
        if variant.method not in CLASSICAL_METHODS:
            raise ValueError(f"not a classical method: {variant.method!r}")
        self.variant = variant
        self.ratio = config.ratio
        self.seed = config.seed
        if variant.method == "poselib":
            self.opts: dict[str, Any] = {"max_iters": config.poselib_max_iters}
        else:
            self.opts = {"max_iters": config.opencv_max_iters, "prob": config.opencv_prob}
        self.focal = config.assume_focal_px

    def __call__(self, sample: Mapping[str, Any]) -> PairEstimate:
        keep = _input_mask(sample, self.variant.input, self.ratio)
        k0, k1, K0, K1 = pixel_inputs(sample, self.focal)
        res = baselines.estimate(
            self.variant.method,
            k0[keep],
            k1[keep],
            K0,
            K1,
            threshold_px=self.variant.threshold_px,
            seed=self.seed,
            **self.opts,
        )
        inliers = np.zeros(len(keep), dtype=bool)
        inliers[keep] = res["inliers"]
        return PairEstimate(
            R=res["R"],
            t=res["t"],
            inliers=inliers,
            success=bool(res["success"]),
            reason=res["reason"],
            time_s=float(res["time_s"]),
            num_input=int(keep.sum()),
            num_inliers=int(inliers.sum()),
        )


class NACNetEstimator:
    """``nacnet`` (pose from the network's E, no RANSAC) or ``nacnet+ransac`` (OpenCV RANSAC on
    the network's predicted inliers); ``__call__(sample) -> PairEstimate``.

    Args:
        variant: the row (method ``nacnet`` or ``nacnet+ransac``, input, RANSAC threshold).
        model: a :class:`nacnet.NACNet` in eval mode, on ``device``.
        config: the run's settings (ratio, seed, OpenCV settings, device).
    """

    def __init__(self, variant: Variant, model: torch.nn.Module, config: BenchmarkConfig) -> None:
        if variant.method not in NETWORK_METHODS:
            raise ValueError(f"not a network method: {variant.method!r}")
        self.variant = variant
        self.model = model
        self.device = torch.device(config.device)
        self.ratio = config.ratio
        self.seed = config.seed
        self.opts = {"max_iters": config.opencv_max_iters, "prob": config.opencv_prob}
        self.focal = config.assume_focal_px
        self.side_info: list[str] = list(getattr(model, "conf", {}).get("side_info", []))

    def _hybrid(
        self, out: Mapping[str, Any], sample: Mapping[str, Any], kp: tuple[np.ndarray, ...], idx: np.ndarray
    ) -> dict[str, Any]:
        """``nacnet+poselib``: :func:`nacnet.hybrid.estimate_from_scores` on the network's scores of
        the kept matches; the RANSAC-free pose of ``out`` where PoseLib finds no model."""
        import dataclasses

        from nacnet.hybrid import HybridOptions, estimate_from_scores

        k0, k1, K0, K1 = kp
        opts = dataclasses.replace(HybridOptions(), threshold_px=self.variant.threshold_px)
        ratios = sample.get("ratios")
        r = estimate_from_scores(
            k0[idx],
            k1[idx],
            K0,
            K1,
            out["scores"][0].cpu().numpy(),
            options=opts,
            ratios=None if ratios is None else _np(ratios)[idx],
            seed=self.seed,
        )
        if r["success"]:
            return r
        ok = bool(out["success"][0])
        return {
            "success": ok,
            "reason": "" if ok else out["reason"][0],
            "inliers": out["inliers"][0].cpu().numpy(),
            "R": out["R"][0].double().cpu().numpy() if ok else None,
            "t": out["t"][0].double().cpu().numpy() if ok else None,
        }

    def _sync(self) -> None:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)

    def _predict(
        self, x: torch.Tensor, side: Mapping[str, torch.Tensor] | None = None, focal: float | None = None
    ) -> dict[str, Any]:
        """The api's core on ``x (1, N, 4)`` (and ``side``: ``ratios`` / ``mutual (1, N)`` for a
        side-information model): the lineage's protocol (no degeneracy checks, no
        subsampling): inliers = outlier probability < 0.5, pose from the last block's E on the
        original coordinates, fewer than 5 predicted inliers = failure; ``nacnet+refine`` then
        refines that pose (and so does ``nacnet+poselib``, whose fallback is the API's default
        RANSAC-free pose; ``focal``: the pair's mean focal length in pixels, for the
        refinement's pixel scale)."""
        from nacnet.api import estimate_from_normalized

        f = None if focal is None else torch.tensor([float(focal)], dtype=torch.float64, device=x.device)
        return estimate_from_normalized(
            x,
            self.model,
            max_matches=None,
            seed=self.seed,
            min_inliers=MIN_INLIERS,
            checks=False,
            focal=f,
            refine=self.variant.method in ("nacnet+refine", "nacnet+poselib"),
            **(side or {}),
        )

    def _side(self, sample: Mapping[str, Any], keep: np.ndarray) -> dict[str, torch.Tensor]:
        """The sample's side information that the model reads, ``(1, n)`` tensors of the kept matches."""
        from nacnet.models.nacnet import SIDE_INFO_KEYS

        out = {}
        for name in self.side_info:
            key = SIDE_INFO_KEYS[name]
            v = sample.get(key)
            if v is None:
                raise ValueError(
                    f"sample {sample.get('name', '')!r} has no {key!r}, which this side-information "
                    f"model (side_info={self.side_info}) reads"
                )
            v = _np(v, bool if key == "mutual" else np.float32)[keep]
            out[key] = torch.as_tensor(v).to(self.device)[None]
        return out

    def warm_up(self, n: int = 256) -> None:
        """One untimed run on random matches (first-call allocations, kernel selection)."""
        g = torch.Generator().manual_seed(0)
        x = (torch.rand(1, n, 4, generator=g) - 0.5).to(self.device)
        side = {"ratios": torch.rand(n, generator=g), "mutual": torch.rand(n, generator=g) < 0.5}
        self._predict(x, self._side(side, np.ones(n, dtype=bool)) if self.side_info else None)
        self._sync()

    def __call__(self, sample: Mapping[str, Any]) -> PairEstimate:
        keep = _input_mask(sample, self.variant.input, self.ratio)
        idx = np.flatnonzero(keep)
        x = torch.as_tensor(_np(sample["x"], np.float32)[keep]).to(self.device)[None]
        side = self._side(sample, keep)
        kp = pixel_inputs(sample, self.focal) if self.variant.method in ("nacnet+ransac", "nacnet+poselib") else None
        focal = self._focal(sample)
        res = None
        self._sync()
        start = time.perf_counter()
        out = self._predict(x, side, focal)
        if self.variant.method == "nacnet+ransac":
            sel = out["inliers"][0].cpu().numpy()
            k0, k1, K0, K1 = kp
            res = baselines.estimate(
                "opencv-ransac",
                k0[idx[sel]],
                k1[idx[sel]],
                K0,
                K1,
                threshold_px=self.variant.threshold_px,
                seed=self.seed,
                **self.opts,
            )
        elif self.variant.method == "nacnet+poselib":
            res = self._hybrid(out, sample, kp, idx)
            sel = np.ones(len(idx), dtype=bool)
        else:
            success = bool(out["success"][0])  # reads the result: waits for the device
        self._sync()
        time_s = time.perf_counter() - start
        inliers = np.zeros(len(keep), dtype=bool)
        if res is None:
            inliers[idx[out["inliers"][0].cpu().numpy()]] = True
            R = out["R"][0].double().cpu().numpy() if success else None
            t = out["t"][0].double().cpu().numpy() if success else None
            if t is not None:
                t = t / np.linalg.norm(t)
            reason = "" if success else out["reason"][0]
            quality = float(out["quality"][0])
        else:
            inliers[idx[sel][res["inliers"]]] = True
            success, reason, R, t = bool(res["success"]), res["reason"], res["R"], res["t"]
            quality = None
        return PairEstimate(
            R=R,
            t=t,
            inliers=inliers,
            success=success,
            reason=reason,
            time_s=time_s,
            num_input=int(keep.sum()),
            num_inliers=int(inliers.sum()),
            quality=quality,
        )

    def _focal(self, sample: Mapping[str, Any]) -> float | None:
        """The pair's mean focal length in pixels (``K0``, ``K1``), else ``assume_focal_px``."""
        if sample.get("K0") is not None and sample.get("K1") is not None:
            K0, K1 = _np(sample["K0"]).reshape(3, 3), _np(sample["K1"]).reshape(3, 3)
            return 0.25 * float(K0[0, 0] + K0[1, 1] + K1[0, 0] + K1[1, 1])
        return self.focal


# ----------------------------------------------------------------------------------------------
# Per-pair evaluation


class _PeakMemory:
    """Extra peak memory of one call: RSS high-water mark on Linux, CUDA allocator on GPU."""

    def __init__(self, device: str = "cpu") -> None:
        self.cuda = device.startswith("cuda")
        self.kind = "cuda max_memory_allocated" if self.cuda else "RSS high-water mark (VmHWM - VmRSS)"
        self.available = self.cuda or self._rss_available()
        self._base = 0.0
        if not self.available:
            self.kind = "not measured (needs Linux /proc/self/clear_refs)"

    @staticmethod
    def _status() -> dict[str, float]:
        out = {}
        with open("/proc/self/status", encoding="ascii") as f:
            for line in f:
                if line.startswith(("VmHWM:", "VmRSS:")):
                    out[line.split(":")[0]] = float(line.split()[1]) / 1024.0  # kB -> MiB
        return out

    def _rss_available(self) -> bool:
        try:
            self._reset_rss()
            s = self._status()
            return "VmHWM" in s and "VmRSS" in s
        except OSError:
            return False

    @staticmethod
    def _reset_rss() -> None:
        with open("/proc/self/clear_refs", "w", encoding="ascii") as f:
            f.write("5")  # reset the peak RSS to the current RSS (Linux >= 4.0)

    def start(self) -> None:
        if not self.available:
            return
        if self.cuda:
            torch.cuda.reset_peak_memory_stats()
            self._base = torch.cuda.memory_allocated() / 2**20
        else:
            self._reset_rss()
            self._base = self._status()["VmRSS"]

    def stop(self) -> float | None:
        if not self.available:
            return None
        if self.cuda:
            return max(0.0, torch.cuda.max_memory_allocated() / 2**20 - self._base)
        return max(0.0, self._status()["VmHWM"] - self._base)


def evaluate_pair(estimate: PairEstimate, sample: Mapping[str, Any]) -> dict[str, Any]:
    """Per-pair record (see :mod:`nacnet.eval.report`) of an estimate against the sample's GT.

    ``err_R`` = angle of ``R R_gt^T``, ``err_t`` = angle between ``t`` and ``t_gt`` folded to
    [0, 90] deg (:func:`nacnet.geometry.pose_errors`); failures get 180 / 90. Precision, recall
    and F1 of ``estimate["inliers"]`` against the OTM labels (paper Sec. 4.1) over *all* N matches (0 when fewer
    than 4 predicted inliers), None without labels.
    """
    from nacnet.geometry import pose_errors

    R_gt = torch.as_tensor(_np(sample["R"]))
    t_gt = torch.as_tensor(_np(sample["t"]).reshape(3))
    if estimate["success"] and estimate["R"] is not None and estimate["t"] is not None:
        R = torch.as_tensor(np.asarray(estimate["R"], dtype=np.float64))
        t = torch.as_tensor(np.asarray(estimate["t"], dtype=np.float64).reshape(3))
        eR, et = pose_errors(R, t, R_gt, t_gt)
        err_R, err_t = float(eR), float(et)
    else:
        err_R, err_t = 180.0, 90.0
    rec: dict[str, Any] = {
        "name": str(sample.get("name", "")),
        "err_R": err_R,
        "err_t": err_t,
        "success": bool(estimate["success"]),
        "reason": estimate["reason"],
        "time_s": float(estimate["time_s"]),
        "num_matches": int(sample["x"].shape[0]),
        "num_input": int(estimate["num_input"]),
        "num_inliers": int(estimate["num_inliers"]),
        "R": None
        if estimate["R"] is None or not estimate["success"]
        else np.asarray(estimate["R"]).reshape(-1).tolist(),
        "t": None
        if estimate["t"] is None or not estimate["success"]
        else np.asarray(estimate["t"]).reshape(-1).tolist(),
        "precision": None,
        "recall": None,
        "f1": None,
        "quality": None if estimate.get("quality") is None else float(estimate["quality"]),
    }
    labels = sample.get("labels")
    if labels is not None:
        rec.update(classification_scores(estimate["inliers"], _np(labels, bool)))
    return rec


# ----------------------------------------------------------------------------------------------
# Resume store


class _PairStore:
    """Append-only JSONL of one (set, variant)'s per-pair records, keyed by pair index."""

    def __init__(self, path: Path, resume: bool) -> None:
        self.path = path
        self.records: dict[int, dict[str, Any]] = {}
        path.parent.mkdir(parents=True, exist_ok=True)
        if resume and path.exists():
            with open(path, encoding="utf-8") as f:
                for line in f:
                    try:
                        item = json.loads(line)
                        self.records[int(item["index"])] = item["record"]
                    except (ValueError, KeyError, TypeError):
                        continue  # a line cut by an interruption
        mode = "a" if resume else "w"
        self._f = open(path, mode, encoding="utf-8")
        if mode == "a" and self._f.tell() > 0:
            with open(path, "rb") as f:
                f.seek(-1, os.SEEK_END)
                if f.read(1) != b"\n":  # an interrupted write: end that line first
                    self._f.write("\n")

    def add(self, index: int, record: dict[str, Any]) -> None:
        self.records[index] = record
        self._f.write(json.dumps(rep._finite({"index": index, "record": record})) + "\n")
        self._f.flush()

    def close(self) -> None:
        self._f.close()


def _variant_key(variant: Variant, config: BenchmarkConfig, weights_digest: str | None, precision: str = "fp32") -> str:
    import cv2

    from nacnet import __version__

    parts: list[Any] = [
        _RESULTS_VERSION,
        __version__,
        cv2.__version__,
        variant.method,
        variant.input,
        variant.threshold_px,
        config.seed,
    ]
    if variant.input == "ratio":
        parts.append(config.ratio)
    if variant.method == "poselib":
        import poselib

        parts += [getattr(poselib, "__version__", ""), config.poselib_max_iters]
    elif variant.method == "nacnet+poselib":
        import poselib

        from nacnet.hybrid import HybridOptions

        parts += [getattr(poselib, "__version__", ""), repr(HybridOptions())]
    else:
        parts += [config.opencv_max_iters, config.opencv_prob]
    if variant.method in NETWORK_METHODS:
        parts += [weights_digest, config.device, torch.__version__, config.torch_threads]
        if precision != "fp32":  # (fp32 records keep the keys they had before precision existed)
            parts.append(precision)
        if config.compile:
            parts.append("compiled")
    return hash_key(*parts)[:16]


# ----------------------------------------------------------------------------------------------
# Running


def _machine() -> dict[str, Any]:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    try:
        load = os.getloadavg()
    except OSError:
        load = None
    gpu = torch.cuda.get_device_name() if torch.cuda.is_available() else None
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "system": f"{platform.system()} {platform.machine()}",
        "gpu": gpu,
        "load_avg": list(load) if load else None,
    }


def _versions() -> dict[str, str]:
    import cv2

    from nacnet import __version__

    v = {
        "nacnet": __version__,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "opencv": cv2.__version__,
        "torch": torch.__version__,
    }
    try:
        import poselib

        v["poselib"] = getattr(poselib, "__version__", "?")
    except ImportError:
        v["poselib"] = "not installed"
    return v


def _load_model(config: BenchmarkConfig) -> tuple[torch.nn.Module, dict[str, Any]]:
    from nacnet.pretrained import DEFAULT_WEIGHTS, load_pretrained, resolve_weights

    try:
        path = resolve_weights(config.weights)
    except FileNotFoundError as exc:
        raise FileNotFoundError(
            f"{exc}; the nacnet methods need weights: pass --weights NAME_OR_PATH "
            "(a .pt file from nacnet.pretrained.save_weights, a training checkpoint or an "
            "official NACNet .ckpt)"
        ) from None
    model = load_pretrained(path, device=config.device, precision=config.precision, compile=config.compile)
    info = {
        "weights": config.weights or DEFAULT_WEIGHTS,
        "weights_path": str(path),
        "weights_digest": file_digest(path),
        "model_conf": dict(model.conf),
        "num_parameters": int(model.num_parameters()),
        "training_data": (getattr(model, "meta", None) or {}).get("data"),
    }
    return model, info


def _identical_notes(variants: Sequence[Variant], records: Mapping[str, Sequence[Mapping[str, Any]]]) -> list[str]:
    """Notes on variants whose poses are bit-identical on every pair (e.g. USAC_ACCURATE vs
    USAC_DEFAULT)."""
    notes = []
    for i, a in enumerate(variants):
        for b in variants[i + 1 :]:
            ra, rb = records[a.label], records[b.label]
            if not ra or len(ra) != len(rb) or a.method == b.method:
                continue
            same = all(x["success"] == y["success"] and x["R"] == y["R"] and x["t"] == y["t"] for x, y in zip(ra, rb))
            if same and any(x["success"] for x in ra):
                notes.append(f"`{b.label}` gave bit-identical poses (R, t) to `{a.label}` on all {len(ra)} pairs.")
    return notes


def run_benchmark(
    data: Sequence[str | os.PathLike] | str | os.PathLike,
    config: BenchmarkConfig | None = None,
    out_dir: str | os.PathLike | None = None,
    command: str | None = None,
    model: torch.nn.Module | None = None,
) -> dict[str, Any]:
    """Run every method of ``config`` on every pair of ``data`` and write the report.

    Args:
        data: image-pair folder(s) and/or OANet HDF5 file(s) (see :func:`resolve_sources`).
        config: the settings (default :class:`BenchmarkConfig()`: the classical methods).
        out_dir: where ``results.md``, ``results.json`` and ``curves.png`` are written
            (atomically) and the per-pair resume store lives; None writes nothing.
        command: the command line recorded in the report (default: ``sys.argv``).
        model: a NACNet to use instead of loading ``config.weights`` (for ``nacnet`` methods).

    Returns:
        The ``results.json`` content: ``meta`` (date, machine, versions, command, protocol),
        ``sets`` (per set: info and per variant ``summary`` and per-pair ``pairs`` records) and
        ``markdown`` (the report text, also printed by the CLI).
    """
    config = config if config is not None else BenchmarkConfig()
    if not isinstance(config, BenchmarkConfig):
        raise ValueError(f"config: expected a BenchmarkConfig, got {type(config).__name__}")
    prev_threads = torch.get_num_threads()
    if config.torch_threads is not None:
        torch.set_num_threads(int(config.torch_threads))
    try:
        return _run_benchmark(data, config, out_dir, command, model)
    finally:
        torch.set_num_threads(prev_threads)


def _run_benchmark(
    data: Sequence[str | os.PathLike] | str | os.PathLike,
    config: BenchmarkConfig,
    out_dir: str | os.PathLike | None,
    command: str | None,
    model: torch.nn.Module | None,
) -> dict[str, Any]:
    sources = resolve_sources(data if not isinstance(data, (str, os.PathLike)) else [data], config)
    variants = build_variants(config)
    for src in sources:
        keys = getattr(src.dataset, "keys", None)
        if (
            src.kind == "hdf5"
            and keys is not None
            and "ratios" not in keys
            and any(v.input == "ratio" for v in variants)
        ):
            raise ValueError(
                f"{src.path}: the file has no 'ratios' group, so the ratio-test input is undefined; "
                "use --classical-input all (and --nacnet-input all)"
            )

    model_info: dict[str, Any] | None = None
    if any(v.method in NETWORK_METHODS for v in variants):
        if model is None:
            model, model_info = _load_model(config)
        else:
            from nacnet.models.nacnet import with_precision

            model = model.to(config.device).eval()
            if config.precision != "auto":
                model = with_precision(model, config.precision)
            if config.compile:
                model.set_compile(True)
            digest = hash_key(
                *(
                    f"{k}:{tuple(v.shape)}:{v.dtype}".encode() + v.detach().cpu().contiguous().numpy().tobytes()
                    for k, v in model.state_dict().items()
                )
            )
            model_info = {
                "weights": "(model object)",
                "weights_digest": digest,
                "model_conf": dict(model.conf),
                "num_parameters": int(model.num_parameters()),
            }
    if model is not None:
        _check_side_info_sources(sources, list(model.conf.get("side_info", [])))
    estimators: dict[str, Callable[[Mapping[str, Any]], PairEstimate]] = {}
    for v in variants:
        if v.method in NETWORK_METHODS:
            est = NACNetEstimator(v, model, config)
            est.warm_up()
            estimators[v.label] = est
        else:
            estimators[v.label] = ClassicalEstimator(v, config)
    if "poselib" in config.methods or "nacnet+poselib" in config.methods:
        baselines._import_poselib()  # a clear ImportError before any work

    out = Path(out_dir) if out_dir is not None else None
    weights_digest = model_info.get("weights_digest") if model_info else None
    precision = str(getattr(model, "precision", "fp32")) if model_info else "fp32"
    if model_info:
        model_info["precision"] = precision
    mem = {"classical": _PeakMemory("cpu"), "network": _PeakMemory(config.device)}
    started = time.time()
    from tqdm.auto import tqdm

    sets_out = []
    counts = {"computed": 0, "resumed": 0}
    for source in sources:
        n = len(source) if config.max_pairs is None else min(len(source), config.max_pairs)
        stores: dict[str, _PairStore | None] = {}
        for v in variants:
            if out is None:
                stores[v.label] = None
                continue
            path = (
                out
                / "pairs"
                / f"{_slug(source.name)}-{source.key[:12]}"
                / f"{_slug(v.label)}-{_variant_key(v, config, weights_digest, precision)}.jsonl"
            )
            stores[v.label] = _PairStore(path, config.resume)
        memory: dict[str, dict[int, dict[str, Any]]] = {v.label: {} for v in variants}
        stats = {"num_matches": [], "num_ratio": [], "inlier_ratio_all": [], "inlier_ratio_ratio": []}
        try:
            for i in tqdm(
                range(n), desc=f"benchmark {source.name}", disable=not config.progress, unit="pair", dynamic_ncols=True
            ):
                todo = [v for v in variants if not (stores[v.label] is not None and i in stores[v.label].records)]
                if not todo:
                    for v in variants:
                        memory[v.label][i] = stores[v.label].records[i]
                    counts["resumed"] += len(variants)
                    rec0 = memory[variants[0].label][i]
                    if "_set_stats" in rec0:
                        for k, val in rec0["_set_stats"].items():
                            stats[k].append(val)
                    continue
                sample = source.dataset[i]
                st = _sample_stats(sample, config.ratio)
                for k, val in st.items():
                    stats[k].append(val)
                for v in variants:
                    store = stores[v.label]
                    if store is not None and i in store.records:
                        memory[v.label][i] = store.records[i]
                        counts["resumed"] += 1
                        continue
                    counts["computed"] += 1
                    probe = mem["network" if v.method in NETWORK_METHODS else "classical"]
                    probe.start()
                    est = estimators[v.label](sample)
                    peak = probe.stop()
                    rec = evaluate_pair(est, sample)
                    rec["peak_mib"] = peak
                    rec["_set_stats"] = st
                    memory[v.label][i] = rec
                    if store is not None:
                        store.add(i, rec)
        finally:
            for s in stores.values():
                if s is not None:
                    s.close()
        rows = []
        per_variant_records = {}
        for v in variants:
            recs = [memory[v.label][i] for i in range(n)]
            for r in recs:
                r.pop("_set_stats", None)
            per_variant_records[v.label] = recs
            rows.append(
                {
                    "label": v.label,
                    "method": v.method,
                    "input": _input_text(v.input, config.ratio),
                    "threshold_px": v.threshold_px,
                    "threshold": v.threshold_text,
                    "default": v.default,
                    "memory": mem["network" if v.method in NETWORK_METHODS else "classical"].kind,
                    "summary": rep.summarize(recs),
                    "pairs": recs,
                }
            )
        info = {
            "name": source.name,
            "path": str(source.path),
            "kind": source.kind,
            "num_pairs": n,
            "num_pairs_total": len(source),
            "mean_matches": _mean(stats["num_matches"]),
            "mean_matches_ratio": _mean(stats["num_ratio"]),
            "mean_gt_inlier_ratio_all": _mean(stats["inlier_ratio_all"]),
            "mean_gt_inlier_ratio_ratio": _mean(stats["inlier_ratio_ratio"]),
        }
        sets_out.append(
            {**info, "variants": rows, "notes": _identical_notes([v for v in variants], per_variant_records)}
        )

    result: dict[str, Any] = {
        "meta": {
            "date": _dt.datetime.now().astimezone().strftime("%Y-%m-%d %H:%M:%S %Z"),
            "command": command if command is not None else " ".join(shlex.quote(a) for a in sys.argv),
            "machine": _machine(),
            "versions": _versions(),
            "wall_time_s": time.time() - started,
            "pair_estimates": counts,
            "config": _config_dict(config),
            "model": model_info,
            "threads": {"opencv": 1, "torch": torch.get_num_threads()},
            "memory": {
                k: p.kind
                for k, p in mem.items()
                if any((v.method in NETWORK_METHODS) == (k == "network") for v in variants)
            },
        },
        "sets": sets_out,
    }
    if config.sweep:
        result["sweep"] = _sweep_summary(result)
    result["markdown"] = render_markdown(result)
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        rep.atomic_write_text(out / "results.md", result["markdown"])
        rep.atomic_write_json(out / "results.json", result)
        curves = {}
        for s in sets_out:
            curves[s["name"]] = {
                r["label"]: [max(p["err_R"], p["err_t"]) for p in r["pairs"]] for r in s["variants"] if r["default"]
            }
        rep.plot_curves(curves, out / "curves.png")
    return result


def _check_side_info_sources(sources: Sequence[DataSource], side_info: Sequence[str]) -> None:
    """ValueError when an OANet HDF5 source lacks a group that the side-information model reads
    (its samples would carry placeholder ratios 1 / mutual False instead)."""
    groups = {"ratio": "ratios", "mutual": "mutuals"}
    for src in sources:
        keys = getattr(src.dataset, "keys", None)
        if src.kind != "hdf5" or keys is None:
            continue
        missing = [groups[n] for n in side_info if groups[n] not in keys]
        if missing:
            raise ValueError(
                f"{src.path}: the nacnet model reads side information {list(side_info)}, but the file "
                f"has no {' or '.join(repr(g) for g in missing)} group; use a file with them (the "
                "OANet layout's per-pair Lowe ratios / mutual-NN flags) or a 4-channel model"
            )


def _sample_stats(sample: Mapping[str, Any], ratio: float) -> dict[str, float]:
    n = int(sample["x"].shape[0])
    out = {"num_matches": float(n)}
    keep = _input_mask(sample, "ratio", ratio) if sample.get("ratios") is not None else None
    labels = _np(sample["labels"], bool) if sample.get("labels") is not None else None
    out["num_ratio"] = float(keep.sum()) if keep is not None else None
    out["inlier_ratio_all"] = float(labels.mean()) if labels is not None and n else None
    out["inlier_ratio_ratio"] = (
        float(labels[keep].mean()) if labels is not None and keep is not None and keep.any() else None
    )
    return out


def _mean(vals: Iterable[float | None]) -> float | None:
    v = [x for x in vals if x is not None]
    return float(np.mean(v)) if v else None


def _config_dict(config: BenchmarkConfig) -> dict[str, Any]:
    d = dataclasses.asdict(config)
    d["methods"] = list(config.methods)
    d["thresholds_px"] = dict(config.thresholds_px)
    d["sweep_thresholds_px"] = list(config.sweep_thresholds_px)
    return d


def _sweep_summary(result: Mapping[str, Any]) -> dict[str, Any]:
    """Best threshold per (method, set) by mAP@5 (ties: AUC@5, then the smaller threshold), and the
    mean mAP@5 over sets per (method, threshold)."""
    best: dict[str, dict[str, Any]] = {}
    mean: dict[str, dict[str, float]] = {}
    per: dict[str, dict[float, list[float]]] = {}
    pooled: dict[str, dict[float, list[dict[str, Any]]]] = {}
    for s in result["sets"]:
        rows = [r for r in s["variants"] if r["method"] in CLASSICAL_METHODS]
        for m in dict.fromkeys(r["method"] for r in rows):
            cand = [r for r in rows if r["method"] == m]
            top = max(cand, key=lambda r: (r["summary"]["mAP@5"], r["summary"]["AUC@5"], -r["threshold_px"]))
            best.setdefault(m, {})[s["name"]] = {"threshold_px": top["threshold_px"], "mAP@5": top["summary"]["mAP@5"]}
            for r in cand:
                per.setdefault(m, {}).setdefault(r["threshold_px"], []).append(r["summary"]["mAP@5"])
                pooled.setdefault(m, {}).setdefault(r["threshold_px"], []).extend(r["pairs"])
    for m, d in per.items():
        mean[m] = {f"{th:g}": float(np.mean(v)) for th, v in sorted(d.items())}
    pool = {m: {f"{th:g}": rep.summarize(recs)["mAP@5"] for th, recs in sorted(d.items())} for m, d in pooled.items()}
    return {"best_per_set": best, "mean_mAP@5_over_sets": mean, "pooled_mAP@5": pool}


# ----------------------------------------------------------------------------------------------
# Report text


def _pct(v: float | None) -> str:
    return "n/a" if v is None else f"{100 * v:.1f}"


def render_markdown(result: Mapping[str, Any]) -> str:
    """The Markdown report of a :func:`run_benchmark` result: header (date, machine, versions,
    command, protocol), one table per set (default-threshold rows), notes, and with a sweep the
    sweep tables."""
    meta = result["meta"]
    cfg = meta["config"]
    mach = meta["machine"]
    ver = meta["versions"]
    load = mach.get("load_avg")
    lines = [
        "# nacnet benchmark",
        "",
        f"- Date: {meta['date']}; wall time {meta['wall_time_s']:.0f} s"
        + (
            f" ({meta['pair_estimates']['resumed']} of {sum(meta['pair_estimates'].values())} pair estimates reused "
            "from the resume store)"
            if meta.get("pair_estimates", {}).get("resumed")
            else ""
        ),
        f"- Machine: {mach['cpu']}, {mach['cores']} cores, {mach['system']}"
        + (f", GPU {mach['gpu']}" if mach.get("gpu") else "")
        + (f"; load average at the end {load[0]:.2f} / {load[1]:.2f} / {load[2]:.2f} (1 / 5 / 15 min)" if load else ""),
        "- Versions: " + ", ".join(f"{k} {v}" for k, v in ver.items()),
        f"- Command: `{meta['command']}`",
        f"- Inputs: classical methods get {'ratio-test filtered matches (ratio < %g)' % cfg['ratio'] if cfg['classical_input'] == 'ratio' else 'all matches (unfiltered)'}; "
        f"nacnet gets {'ratio-test filtered matches (ratio < %g)' % cfg['ratio'] if cfg['nacnet_input'] == 'ratio' else 'all matches (unfiltered)'}. "
        "Image folders: SIFT-2000 nearest-neighbour matches (nacnet.data.matching, cached).",
        f"- Protocol: OpenCV findEssentialMat on normalized coordinates (threshold px / mean focal), "
        f"prob {cfg['opencv_prob']:g}, maxIters {cfg['opencv_max_iters']}, 1 thread, then recoverPose; "
        f"PoseLib estimate_relative_pose in pixels (max_iterations {cfg['poselib_max_iters'] or 'default'}); "
        f"seed {cfg['seed']}. MAGSAC++'s threshold is its maximum noise scale.",
        "- Metrics: mAP@T as OANet (mean of the fractions of all pairs with max(err_R, err_t) < 5, 10, .. T deg), "
        "AUC@T as SuperGlue, in %; median errors over all pairs (failures as 180 / 90 deg); "
        "P / R / F1 (%) of the method's inlier mask against the OTM labels (paper Sec. 4.1) over all matches of the pair, "
        "averaged over pairs; time: estimation alone (not SIFT), batch 1; peak MiB: "
        + "; ".join(f"{k}: {v}" for k, v in meta["memory"].items())
        + ".",
    ]
    if meta.get("model"):
        m = meta["model"]
        lines.append(
            f"- nacnet precision: {m.get('precision', 'fp32')} (the network's forward pass; pose and "
            "checks in float64)."
        )
        side = (m.get("model_conf") or {}).get("side_info") or []
        lines.append(
            f"- nacnet weights: `{m.get('weights')}` ({m.get('num_parameters')} parameters"
            + (f"; side information {', '.join(side)} as extra input channels" if side else "")
            + f"), device {cfg['device']}, torch threads {meta['threads']['torch']}."
        )
        if isinstance(m.get("training_data"), dict):
            lines.append(
                "- nacnet training data (from the weights file; sets seen in training are no test sets): "
                + "; ".join(f"{k}: {v}" for k, v in m["training_data"].items())
                + "."
            )
    if cfg.get("max_pairs"):
        lines.append(f"- Only the first {cfg['max_pairs']} pairs of each set.")
    lines.append("")
    for s in result["sets"]:
        lines.append(f"## {s['name']}")
        lines.append("")
        desc = [
            f"{s['num_pairs']} pairs"
            + (f" of {s['num_pairs_total']}" if s["num_pairs"] != s["num_pairs_total"] else "")
        ]
        if s.get("mean_matches") is not None:
            desc.append(
                f"{s['mean_matches']:.0f} matches per pair"
                + (
                    f" ({s['mean_matches_ratio']:.0f} with ratio < {cfg['ratio']:g})"
                    if s.get("mean_matches_ratio") is not None
                    else ""
                )
            )
        if s.get("mean_gt_inlier_ratio_all") is not None:
            desc.append(
                f"mean GT-inlier ratio {s['mean_gt_inlier_ratio_all']:.3f} (all)"
                + (
                    f" / {s['mean_gt_inlier_ratio_ratio']:.3f} (ratio-filtered)"
                    if s.get("mean_gt_inlier_ratio_ratio") is not None
                    else ""
                )
            )
        lines.append(f"`{s['path']}` ({s['kind']}): " + "; ".join(desc) + ".")
        lines.append("")
        lines.append(rep.markdown_table([{**r, "label": r["method"]} for r in s["variants"] if r["default"]]))
        lines.append("")
        lines += _trusted_lines(s)
        for note in s.get("notes", []):
            lines.append(f"- {note}")
        if s.get("notes"):
            lines.append("")
    if "sweep" in result:
        lines += _render_sweep(result)
    return "\n".join(lines).rstrip() + "\n"


def _trusted_lines(s: Mapping[str, Any]) -> list[str]:
    """Under a set's table: each RANSAC-free row on its trusted subset (quality >= QUALITY_MIN),
    beside the full set (never instead of it)."""
    from nacnet.quality import QUALITY_MIN

    out = []
    for r in s["variants"]:
        recs = [p for p in r["pairs"] if p.get("quality") is not None]
        if r["method"] not in RANSAC_FREE_METHODS or not recs:
            continue
        trusted = [p for p in recs if p["success"] and p["quality"] >= QUALITY_MIN]
        err = [max(p["err_R"], p["err_t"]) for p in trusted]
        if trusted:
            sm = rep.summarize(trusted)
            out.append(
                f"- {r['method']}, trusted subset (quality >= {QUALITY_MIN:g}): {len(trusted)} of {len(recs)} "
                f"pairs; on them mAP@5 {_pct(sm['mAP@5'])}, AUC@5 {_pct(sm['AUC@5'])}; "
                f"{100 * np.mean(np.array(err) > 20):.1f} % of them > 20 deg off, "
                f"{100 * np.mean(np.array(err) < 5):.1f} % < 5 deg (full set: table above)."
            )
        else:
            out.append(f"- {r['method']}, trusted subset (quality >= {QUALITY_MIN:g}): 0 of {len(recs)} pairs.")
    return out + ([""] if out else [])


def _render_sweep(result: Mapping[str, Any]) -> list[str]:
    sw = result["sweep"]
    sets = [s["name"] for s in result["sets"]]
    lines = ["## Threshold sweep", ""]
    lines.append("Best threshold per set by mAP@5 (ties: AUC@5, then the smaller threshold): `px (mAP@5 %)`.")
    lines.append("")
    lines.append("| method | " + " | ".join(sets) + " |")
    lines.append("|" + "---|" * (len(sets) + 1))
    for m, d in sw["best_per_set"].items():
        cells = [f"{d[s]['threshold_px']:g} ({_pct(d[s]['mAP@5'])})" if s in d else "n/a" for s in sets]
        lines.append(f"| {m} | " + " | ".join(cells) + " |")
    lines.append("")
    ths = sorted({th for d in sw["mean_mAP@5_over_sets"].values() for th in d}, key=float)
    n_pairs = sum(s["num_pairs"] for s in result["sets"])
    for key, title in (
        ("mean_mAP@5_over_sets", f"Mean mAP@5 (%) over the {len(sets)} set(s)"),
        ("pooled_mAP@5", f"mAP@5 (%) pooled over all {n_pairs} pairs (each pair counts once)"),
    ):
        lines.append(f"{title}, per threshold (px):")
        lines.append("")
        lines.append("| method | " + " | ".join(f"{t} px" for t in ths) + " |")
        lines.append("|" + "---|" * (len(ths) + 1))
        for m, d in sw[key].items():
            lines.append(f"| {m} | " + " | ".join(_pct(d.get(t)) for t in ths) + " |")
        lines.append("")
    for s in result["sets"]:
        rows = [r for r in s["variants"] if r["method"] in CLASSICAL_METHODS]
        lines.append(f"### {s['name']}: all thresholds")
        lines.append("")
        lines.append(rep.markdown_table(rows))
        lines.append("")
    return lines
