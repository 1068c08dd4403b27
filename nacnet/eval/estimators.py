"""The benchmark's estimators: one wrapper per method, called on one sample dict
(:mod:`nacnet.data.sample`), each returning the same :class:`PairEstimate`; :func:`evaluate_pair`
turns it into a per-pair record (pose errors, inlier-mask scores, time).

- :class:`ClassicalEstimator`: a method of :mod:`nacnet.eval.baselines` on the sample's pixel
  matches (:func:`nacnet.eval.sources.pixel_inputs`), ratio-test filtered or all of them.
- :class:`NACNetEstimator`: the network rows ``nacnet``, ``nacnet+refine``, ``nacnet+ransac``,
  ``nacnet+poselib``, all through :func:`network_estimate` (the estimation core with the
  lineage's protocol: no degeneracy checks, every match seen by the network).

``time_s`` is the wall time of the estimation alone (not SIFT, not data loading, not the ratio
filter), at batch size 1; on CUDA the device is synchronized around it.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any, TypedDict

import numpy as np
import torch

from nacnet.data.cache import file_digest, hash_key
from nacnet.eval import baselines
from nacnet.eval.bench_config import CLASSICAL_METHODS, NETWORK_METHODS, BenchmarkConfig, Variant
from nacnet.eval.metrics import classification_scores
from nacnet.eval.protocol import MIN_INLIERS
from nacnet.eval.sources import as_numpy, input_mask, pixel_inputs
from nacnet.geometry import pose_errors
from nacnet.hybrid import HybridOptions, estimate_from_scores
from nacnet.inference import InferenceOptions, estimate_normalized
from nacnet.models.nacnet import SIDE_INFO_KEYS, with_precision
from nacnet.pretrained import DEFAULT_WEIGHTS, load_pretrained, resolve_weights

__all__ = [
    "PairEstimate",
    "ClassicalEstimator",
    "NACNetEstimator",
    "network_estimate",
    "network_options",
    "evaluate_pair",
    "load_model",
    "prepare_model",
    "build_estimators",
]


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


def network_options(config: BenchmarkConfig, method: str) -> InferenceOptions:
    """The benchmark's :class:`~nacnet.inference.InferenceOptions` for a network row: the lineage's
    protocol (paper Sec. 4.1): every match seen by the network (``max_matches=None``), no
    degeneracy checks, fewer than :data:`~nacnet.eval.protocol.MIN_INLIERS` predicted inliers =
    failure; ``nacnet+refine`` and ``nacnet+poselib`` (whose fallback is the API's default
    RANSAC-free pose) refine the pose. Resolved once per estimator."""
    return InferenceOptions.resolve(
        max_matches=None,
        seed=config.seed,
        min_inliers=MIN_INLIERS,
        checks=False,
        refine=method in ("nacnet+refine", "nacnet+poselib"),
    )


def network_estimate(
    x: torch.Tensor,
    model: torch.nn.Module,
    options: InferenceOptions,
    *,
    focal: torch.Tensor | None,
    side: Mapping[str, torch.Tensor] | None = None,
) -> dict[str, Any]:
    """The estimation core (:func:`nacnet.inference.estimate_normalized`) on ``x (1, N, 4)``
    normalized matches with ``options`` (:func:`network_options`): inliers = outlier probability
    < 0.5, pose from the last block's E on the original coordinates, then (``options.refine``) that
    pose refined (``focal (1,)``: the pair's mean focal length in pixels, the refinement's pixel
    scale). ``side``: ``ratios`` / ``mutual (1, N)`` for a side-information model. Returns the
    batched result dict of the core (``R``, ``t``, ``inliers``, ``scores``, ``success``,
    ``reason``, ``quality``, each with the batch dimension first)."""
    return estimate_normalized(x, model, options, focal=focal, **(side or {}))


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
        keep = input_mask(sample, self.variant.input, self.ratio)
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
    """A network row; ``__call__(sample) -> PairEstimate``.

    ``nacnet`` (pose from the network's E, no RANSAC), ``nacnet+refine`` (that pose refined,
    :mod:`nacnet.refine`), ``nacnet+ransac`` (OpenCV RANSAC on the network's predicted inliers) or
    ``nacnet+poselib`` (the hybrid mode, :mod:`nacnet.hybrid`).

    Args:
        variant: the row (a method of :data:`NETWORK_METHODS`, input, RANSAC threshold).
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
        self.options = network_options(config, variant.method)

    def _hybrid(
        self, out: Mapping[str, Any], sample: Mapping[str, Any], kp: tuple[np.ndarray, ...], idx: np.ndarray
    ) -> dict[str, Any]:
        """``nacnet+poselib``: :func:`nacnet.hybrid.estimate_from_scores` on the network's scores of
        the kept matches; the RANSAC-free pose of ``out`` where PoseLib finds no model."""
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
            ratios=None if ratios is None else as_numpy(ratios)[idx],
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
        """:func:`network_estimate` on ``x (1, N, 4)`` (and ``side``: ``ratios`` / ``mutual (1, N)``
        for a side-information model); ``nacnet+refine`` and ``nacnet+poselib`` (whose fallback is
        the API's default RANSAC-free pose) refine the pose, with ``focal`` (the pair's mean focal
        length in pixels) as the refinement's pixel scale."""
        f = None if focal is None else torch.tensor([float(focal)], dtype=torch.float64, device=x.device)
        return network_estimate(x, self.model, self.options, focal=f, side=side)

    def _side(self, sample: Mapping[str, Any], keep: np.ndarray) -> dict[str, torch.Tensor]:
        """The sample's side information that the model reads, ``(1, n)`` tensors of the kept matches."""
        out = {}
        for name in self.side_info:
            key = SIDE_INFO_KEYS[name]
            v = sample.get(key)
            if v is None:
                raise ValueError(
                    f"sample {sample.get('name', '')!r} has no {key!r}, which this side-information "
                    f"model (side_info={self.side_info}) reads"
                )
            v = as_numpy(v, bool if key == "mutual" else np.float32)[keep]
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
        keep = input_mask(sample, self.variant.input, self.ratio)
        idx = np.flatnonzero(keep)
        x = torch.as_tensor(as_numpy(sample["x"], np.float32)[keep]).to(self.device)[None]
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
            K0, K1 = as_numpy(sample["K0"]).reshape(3, 3), as_numpy(sample["K1"]).reshape(3, 3)
            return 0.25 * float(K0[0, 0] + K0[1, 1] + K1[0, 0] + K1[1, 1])
        return self.focal


def evaluate_pair(estimate: PairEstimate, sample: Mapping[str, Any]) -> dict[str, Any]:
    """Per-pair record (see :mod:`nacnet.eval.report`) of an estimate against the sample's GT.

    ``err_R`` = angle of ``R R_gt^T``, ``err_t`` = angle between ``t`` and ``t_gt`` folded to
    [0, 90] deg (:func:`nacnet.geometry.pose_errors`); failures get 180 / 90. Precision, recall
    and F1 of ``estimate["inliers"]`` against the OTM labels (paper Sec. 4.1) over *all* N matches (0 when fewer
    than 4 predicted inliers), None without labels.
    """
    R_gt = torch.as_tensor(as_numpy(sample["R"]))
    t_gt = torch.as_tensor(as_numpy(sample["t"]).reshape(3))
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
        rec.update(classification_scores(estimate["inliers"], as_numpy(labels, bool)))
    return rec


def load_model(config: BenchmarkConfig) -> tuple[torch.nn.Module, dict[str, Any]]:
    """The network of ``config.weights`` (name or path; default the shipped weights) on
    ``config.device`` at ``config.precision`` (compiled with ``config.compile``), and its
    description for the report (weights name, path and digest, model config, parameters,
    training data); FileNotFoundError naming ``--weights`` where no weights are found."""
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


def prepare_model(model: torch.nn.Module, config: BenchmarkConfig) -> tuple[torch.nn.Module, dict[str, Any]]:
    """A model object given to the benchmark: on ``config.device`` in eval mode, at
    ``config.precision`` unless that is ``"auto"`` (then it keeps its own), compiled with
    ``config.compile``; and its description for the report (its digest hashes the state dict)."""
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
    info = {
        "weights": "(model object)",
        "weights_digest": digest,
        "model_conf": dict(model.conf),
        "num_parameters": int(model.num_parameters()),
    }
    return model, info


def build_estimators(
    variants: Sequence[Variant], model: torch.nn.Module | None, config: BenchmarkConfig
) -> dict[str, Callable[[Mapping[str, Any]], PairEstimate]]:
    """One estimator per row label; the network ones run their untimed warm-up here. ImportError
    before any work where a PoseLib row is asked for and PoseLib is missing."""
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
    return estimators
