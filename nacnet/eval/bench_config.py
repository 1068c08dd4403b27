"""Settings of a benchmark run: the method names, :class:`BenchmarkConfig` and its table rows
(:class:`Variant`).

Methods (:data:`METHODS`): the classical estimators of :mod:`nacnet.eval.baselines`
(:data:`CLASSICAL_METHODS`) and the network's (:data:`NETWORK_METHODS`); ``nacnet`` and
``nacnet+refine`` are RANSAC-free (:data:`RANSAC_FREE_METHODS`: no threshold, no sampling). See
:mod:`nacnet.eval.benchmark` for what each method runs. Thresholds are in pixels.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from nacnet.eval import baselines
from nacnet.hybrid import HybridOptions
from nacnet.models.nacnet import check_precision

__all__ = [
    "CLASSICAL_METHODS",
    "NETWORK_METHODS",
    "RANSAC_FREE_METHODS",
    "METHODS",
    "INPUTS",
    "BenchmarkConfig",
    "Variant",
    "parse_methods",
    "parse_thresholds",
    "build_variants",
    "input_text",
]

CLASSICAL_METHODS: tuple[str, ...] = baselines.METHODS
NETWORK_METHODS: tuple[str, ...] = ("nacnet", "nacnet+refine", "nacnet+ransac", "nacnet+poselib")
RANSAC_FREE_METHODS: tuple[str, ...] = ("nacnet", "nacnet+refine")  # no threshold, no sampling
METHODS: tuple[str, ...] = CLASSICAL_METHODS + NETWORK_METHODS
INPUTS: tuple[str, ...] = ("ratio", "all")  # ratio-test filtered matches, or all of them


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
      :func:`~nacnet.eval.benchmark.run_benchmark` keeps its own unless this is ``"fp32"`` / ``"bf16"``).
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


def input_text(input_: str, ratio: float) -> str:
    """The table's input column: ``"ratio<0.8"`` (ratio-test filtered) or ``"all"``."""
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
