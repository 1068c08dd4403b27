"""Benchmark of relative-pose estimators on real pairs: nacnet against the classical baselines.

::

    from nacnet.eval.benchmark import BenchmarkConfig, run_benchmark
    result = run_benchmark(["../shared/data/lund_door"], BenchmarkConfig(methods=("opencv-ransac",
                           "poselib")), out_dir="out/")   # writes results.md/.json, curves.png

Every method is a small wrapper (:class:`ClassicalEstimator`, :class:`NACNetEstimator`) called
on one sample dict (:mod:`nacnet.data.sample`) that returns the same :class:`PairEstimate` dict;
:func:`evaluate_pair` turns it into a per-pair record (pose errors, inlier-mask scores, time,
memory), :func:`nacnet.eval.report.summarize` into a table row.

This module runs the benchmark (:func:`run_benchmark`); its parts live by job, and every name
below is importable from here too:

- :mod:`nacnet.eval.bench_config`: the method names, :class:`BenchmarkConfig`, the rows
  (:class:`Variant`, :func:`build_variants`);
- :mod:`nacnet.eval.sources`: the data sources (:func:`resolve_sources`, :func:`pixel_inputs`);
- :mod:`nacnet.eval.estimators`: the per-method estimators and :func:`evaluate_pair`;
- :mod:`nacnet.eval.memory`: the peak-memory probe;
- :mod:`nacnet.eval.store`: the per-pair resume store;
- :mod:`nacnet.eval.bench_report`: the metadata, the sweep summary and the Markdown
  (:func:`render_markdown`).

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

Every network method goes through :func:`nacnet.eval.estimators.network_estimate` (the
estimation core with ``checks=False`` and ``max_matches=None``: the lineage's protocol, the
network sees every match).
A side-information model (``NACNet(side_info=[...])``, beyond the paper) also gets each sample's
``ratios`` / ``mutual`` (image folders: from the matcher; OANet HDF5 files: their ``ratios`` /
``mutuals`` groups, and a file without a group the model reads is refused before any work).

Inputs (:mod:`nacnet.eval.sources`): an image-pair folder (``pairs.txt`` + images, the format of the shared development sets;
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
single-threaded, ``torch_threads=1``): on a loaded machine torch's intra-op threads can be far
slower than one (measurements: ``benchmarks/RESULTS.md``). Peak memory (:mod:`nacnet.eval.memory`): on Linux the *resident set size* high-water mark above the RSS before the call
(``/proc/self/status`` ``VmHWM - VmRSS``, reset per pair through ``/proc/self/clear_refs``), which
sees OpenCV, PoseLib and torch CPU allocations alike (tracemalloc sees none of them); memory the
allocator reuses from earlier pairs is not counted, so it is a lower bound. nacnet on CUDA reports
``torch.cuda.max_memory_allocated`` above the allocation before the call. The report names which.

Determinism: OpenCV's estimators use fixed internal seeds, PoseLib gets ``seed``, the network is
deterministic in eval mode on CPU; two runs give identical errors (times and memory differ).

Resume (:mod:`nacnet.eval.store`): every pair's record is appended to ``<out>/pairs/<set>/<method>-<key>.jsonl`` as soon as
it is computed (the key hashes the data and every setting that changes the result), so an
interrupted benchmark continues where it stopped; ``resume=False`` recomputes everything.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from nacnet.eval import report as rep
from nacnet.eval.bench_config import (
    CLASSICAL_METHODS,
    INPUTS,
    METHODS,
    NETWORK_METHODS,
    RANSAC_FREE_METHODS,  # noqa: F401 (re-exported: lived here before the split)
    BenchmarkConfig,
    Variant,
    build_variants,
    input_text,
    parse_methods,
    parse_thresholds,
)
from nacnet.eval.bench_report import build_meta, identical_notes, render_markdown, sweep_summary, write_results
from nacnet.eval.estimators import (
    ClassicalEstimator,
    NACNetEstimator,
    PairEstimate,
    build_estimators,
    evaluate_pair,
    load_model,
    prepare_model,
)
from nacnet.eval.memory import PeakMemory
from nacnet.eval.protocol import MIN_INLIERS  # noqa: F401 (re-exported: lived here before the split)
from nacnet.eval.sources import (
    HDF5_SUFFIXES,  # noqa: F401 (re-exported: lived here before the split)
    DataSource,
    check_ratio_groups,
    check_side_info_sources,
    pixel_inputs,
    resolve_sources,
    sample_stats,
)
from nacnet.eval.store import PairStore, store_path, variant_key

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

# Names that lived here before the split, kept importable (the test suite uses ``_load_model``).
_load_model = load_model

_Estimator = Callable[[Mapping[str, Any]], PairEstimate]
_STAT_KEYS = ("num_matches", "num_ratio", "inlier_ratio_all", "inlier_ratio_ratio")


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

    Raises:
        ValueError: a config that is not a :class:`BenchmarkConfig`, data the rows cannot use
            (no ratios for the ratio-test input, no side-information group the model reads).
        FileNotFoundError: missing data or weights.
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
    check_ratio_groups(sources, variants)
    model, model_info = _setup_model(variants, config, model)
    if model is not None:
        check_side_info_sources(sources, list(model.conf.get("side_info", [])))
    estimators = build_estimators(variants, model, config)

    out = Path(out_dir) if out_dir is not None else None
    weights_digest = model_info.get("weights_digest") if model_info else None
    precision = str(getattr(model, "precision", "fp32")) if model_info else "fp32"
    if model_info:
        model_info["precision"] = precision
    keys = {v.label: variant_key(v, config, weights_digest, precision) for v in variants} if out else {}
    mem = {"classical": PeakMemory("cpu"), "network": PeakMemory(config.device)}
    started = time.time()
    counts = {"computed": 0, "resumed": 0}
    sets_out = [_run_set(source, variants, estimators, mem, config, out, keys, counts) for source in sources]

    meta = build_meta(
        config, command=command, started=started, counts=counts, model_info=model_info, mem=mem, variants=variants
    )
    result: dict[str, Any] = {"meta": meta, "sets": sets_out}
    if config.sweep:
        result["sweep"] = sweep_summary(result)
    result["markdown"] = render_markdown(result)
    if out is not None:
        write_results(out, result)
    return result


def _setup_model(
    variants: Sequence[Variant], config: BenchmarkConfig, model: torch.nn.Module | None
) -> tuple[torch.nn.Module | None, dict[str, Any] | None]:
    """The network of the run and its description: None, None without network rows (a given
    model is returned as it is); else ``model`` prepared, or the weights of ``config`` loaded."""
    if not any(v.method in NETWORK_METHODS for v in variants):
        return model, None
    if model is None:
        return load_model(config)
    return prepare_model(model, config)


def _run_set(
    source: DataSource,
    variants: Sequence[Variant],
    estimators: Mapping[str, _Estimator],
    mem: Mapping[str, PeakMemory],
    config: BenchmarkConfig,
    out: Path | None,
    keys: Mapping[str, str],
    counts: dict[str, int],
) -> dict[str, Any]:
    """Every row on the first ``config.max_pairs`` pairs of one set (resumed from the store where
    it has them): the set's part of the result (info, rows with summary and per-pair records,
    notes)."""
    n = len(source) if config.max_pairs is None else min(len(source), config.max_pairs)
    stores: dict[str, PairStore | None] = {
        v.label: None
        if out is None
        else PairStore(store_path(out, source.name, source.key, v.label, keys[v.label]), config.resume)
        for v in variants
    }
    try:
        records, stats = _run_pairs(source, n, variants, estimators, stores, mem, config, counts)
    finally:
        for s in stores.values():
            if s is not None:
                s.close()
    rows = []
    per_variant_records = {}
    for v in variants:
        recs = [records[v.label][i] for i in range(n)]
        for r in recs:
            r.pop("_set_stats", None)
        per_variant_records[v.label] = recs
        rows.append(
            {
                "label": v.label,
                "method": v.method,
                "input": input_text(v.input, config.ratio),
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
    return {**info, "variants": rows, "notes": identical_notes(list(variants), per_variant_records)}


def _run_pairs(
    source: DataSource,
    n: int,
    variants: Sequence[Variant],
    estimators: Mapping[str, _Estimator],
    stores: Mapping[str, PairStore | None],
    mem: Mapping[str, PeakMemory],
    config: BenchmarkConfig,
    counts: dict[str, int],
) -> tuple[dict[str, dict[int, dict[str, Any]]], dict[str, list[float | None]]]:
    """The per-pair records of every row on pairs ``0 .. n-1`` (``{label: {index: record}}``),
    computed or read back from the stores, and the per-pair set statistics. A pair every row has
    in its store is not loaded at all (its statistics come from the stored ``_set_stats``)."""
    records: dict[str, dict[int, dict[str, Any]]] = {v.label: {} for v in variants}
    stats: dict[str, list[float | None]] = {k: [] for k in _STAT_KEYS}
    for i in tqdm(
        range(n), desc=f"benchmark {source.name}", disable=not config.progress, unit="pair", dynamic_ncols=True
    ):
        todo = [v for v in variants if not (stores[v.label] is not None and i in stores[v.label].records)]
        if not todo:
            for v in variants:
                records[v.label][i] = stores[v.label].records[i]
            counts["resumed"] += len(variants)
            rec0 = records[variants[0].label][i]
            if "_set_stats" in rec0:
                for k, val in rec0["_set_stats"].items():
                    stats[k].append(val)
            continue
        sample = source.dataset[i]
        st = sample_stats(sample, config.ratio)
        for k, val in st.items():
            stats[k].append(val)
        for v in variants:
            store = stores[v.label]
            if store is not None and i in store.records:
                records[v.label][i] = store.records[i]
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
            records[v.label][i] = rec
            if store is not None:
                store.add(i, rec)
    return records, stats


def _mean(vals: Iterable[float | None]) -> float | None:
    v = [x for x in vals if x is not None]
    return float(np.mean(v)) if v else None
