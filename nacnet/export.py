"""ONNX export of NACNet, and the numpy solver step for users of the exported file.

``torch.linalg.eigh`` (the weighted eight-point's 9x9 eigen-solve) has no ONNX operator, so the
exported graph stops before it: it maps normalized matches to the last NAC block's outputs

- input ``x``: ``(B, N, 4)`` float32 normalized matches ``(p, q, p~, q~)`` (``K^-1 [u, v, 1]``,
  view 0 first); ``B`` and ``N`` are dynamic axes (every match of a pair is real: no mask, so
  run pairs of different N as separate calls or as batches of equal N);
- a side-information model (``NACNet(side_info=[...])``) has one more input per channel it
  reads, in its ``side_info`` order (:func:`input_names`): ``ratios (B, N)`` float32 Lowe ratios
  in ``[0, 1]`` and / or ``mutual (B, N)`` bool mutual-nearest-neighbour flags;
- outputs ``logits (B, N)`` (logit of the *outlier* probability: inlier iff ``logits < 0``,
  i.e. outlier probability < 0.5), ``confidence (B, N)`` (weights of the weighted eight-point,
  summing to 1 per pair) and ``x_denoised (B, N, 4)``.

The solver step then runs outside the graph: :func:`weighted_eight_point_numpy` (the same
algorithm as :func:`nacnet.geometry.weighted_eight_point`, in float64 numpy) and
:func:`pose_numpy` (``cv2.recoverPose`` on the inliers, the lineage's protocol). See
``docs/usage.md`` for a copy-paste example.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from nacnet.inference.validation import RATIO_TOL
from nacnet.io import atomic_path
from nacnet.models.nacnet import SIDE_INFO_KEYS, NACNet

INPUT_NAME = "x"
OUTPUT_NAMES = ("logits", "confidence", "x_denoised")
DEFAULT_OPSET = 17


def input_names(model: NACNet) -> list[str]:
    """The exported graph's inputs for ``model``: ``["x"]``, then one per side-information
    channel in ``model.conf["side_info"]`` order (``"ratios"``, ``"mutual"``)."""
    return [INPUT_NAME] + [SIDE_INFO_KEYS[n] for n in model.conf.get("side_info", [])]


class NACNetExport(nn.Module):
    """NACNet up to the last block's outlier logits, confidences and denoised matches (no mask,
    no eigen-solve): the part of :meth:`NACNet.forward` that ONNX can express. ``forward(x,
    *side)``: ``x (B, N, 4)``, then the ``(B, N)`` side-information tensors of a side-information
    model in :func:`input_names` order (Lowe ratios float, mutual flags bool)."""

    def __init__(self, model: NACNet):
        super().__init__()
        self.model = model

    def forward(self, x: torch.Tensor, *side: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        mute = self.model.mute_noise
        latent = None
        h = x
        n_side = len(self.model.conf.get("side_info", []))
        if len(side) != n_side:
            raise ValueError(
                f"NACNetExport: the model reads {n_side} side-information input(s) "
                f"{input_names(self.model)[1:]}, got {len(side)}"
            )
        feats = torch.stack([s.to(x.dtype) for s in side], -1) if side else None
        out: dict[str, torch.Tensor] = {}
        for block in self.model.blocks:
            out = (
                block(h, None, None, latent, mute, side=feats)
                if feats is not None
                else block(h, None, None, latent, mute)
            )
            latent, h = out["latent"], out["x_denoised"]
        return out["logits"], out["confidence"], out["x_denoised"]


def export_onnx(
    model: NACNet,
    path: str | os.PathLike,
    *,
    opset: int = DEFAULT_OPSET,
    example_matches: int = 256,
) -> Path:
    """Export ``model`` to an ONNX file with dynamic batch and match axes (written atomically).

    Args:
        model: a :class:`nacnet.NACNet` (any device; exported from a CPU float32 copy).
        path: the ``.onnx`` file to write.
        opset: ONNX opset version.
        example_matches: N of the tracing input (any value works; the N axis is dynamic).
    Returns:
        the path written.
    """
    model = getattr(model, "module", model)
    if not isinstance(model, NACNet):
        raise ValueError(f"export_onnx: expected a NACNet, got {type(model).__name__}")
    if isinstance(opset, bool) or not isinstance(opset, int) or opset < 13:
        raise ValueError(f"opset: expected an integer >= 13, got {opset!r}")
    p = Path(path)
    if p.is_dir():
        raise IsADirectoryError(f"expected an .onnx file name, got a directory: {p}")
    p.parent.mkdir(parents=True, exist_ok=True)
    import copy

    cpu_model = copy.deepcopy(model).float().cpu().eval()
    wrapper = NACNetExport(cpu_model).eval()
    g = torch.Generator().manual_seed(0)
    n = int(example_matches)
    x = torch.rand(1, n, 4, generator=g) - 0.5
    names = input_names(cpu_model)
    example = {"ratios": torch.rand(1, n, generator=g), "mutual": torch.rand(1, n, generator=g) < 0.5}
    args = (x,) + tuple(example[k] for k in names[1:])
    axes = {0: "batch", 1: "num_matches"}
    dyn = {**{k: axes for k in names}, **{k: axes for k in OUTPUT_NAMES}}
    with atomic_path(p) as tmp, warnings.catch_warnings(), torch.no_grad():
        # the TorchScript-based exporter (dynamo=False): needs no extra package (the dynamo
        # exporter needs onnxscript); its deprecation warning is not for our users
        warnings.simplefilter("ignore", DeprecationWarning)
        warnings.simplefilter("ignore", UserWarning)
        torch.onnx.export(
            wrapper,
            args,
            str(tmp),
            dynamo=False,
            input_names=names,
            output_names=list(OUTPUT_NAMES),
            dynamic_axes=dyn,
            opset_version=opset,
            do_constant_folding=True,
        )
    return p


def onnx_session(path: str | os.PathLike) -> Any:
    """An ``onnxruntime.InferenceSession`` on the CPU for an exported file."""
    try:
        import onnxruntime as ort
    except ImportError as exc:  # pragma: no cover - optional dependency
        raise ImportError('running the ONNX file needs onnxruntime: pip install "nacnet[onnx]"') from exc
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"ONNX file not found: {p}")
    return ort.InferenceSession(str(p), providers=["CPUExecutionProvider"])


def run_onnx(
    session: Any, x: np.ndarray, ratios: np.ndarray | None = None, mutual: np.ndarray | None = None
) -> dict[str, np.ndarray]:
    """Run an exported model: ``x (B, N, 4)`` or ``(N, 4)`` normalized matches -> dict of
    ``logits``, ``confidence``, ``x_denoised`` (numpy float32, batch axis kept as given).

    A side-information model's file (inputs ``ratios`` / ``mutual``, see :func:`input_names`)
    also needs ``ratios (B, N)`` / ``(N,)`` Lowe ratios in ``[0, 1]`` and / or ``mutual`` bool
    flags of the same shape (``nacnet.match_images`` returns both); a file without them ignores
    them. Raises ``ValueError`` for a missing input, wrong shapes or out-of-range values."""
    x = np.asarray(x, dtype=np.float32)
    single = x.ndim == 2
    if single:
        x = x[None]
    if x.ndim != 3 or x.shape[-1] != 4:
        raise ValueError(f"x: expected normalized matches of shape (B, N, 4) or (N, 4), got {x.shape}")
    feeds: dict[str, np.ndarray] = {INPUT_NAME: x}
    wanted = [i.name for i in session.get_inputs()] if hasattr(session, "get_inputs") else [INPUT_NAME]
    given = {"ratios": ratios, "mutual": mutual}
    for name in wanted[1:]:
        if name not in given:
            raise ValueError(f"the ONNX file has an input {name!r} that this nacnet does not know")
        v = given[name]
        if v is None:
            raise ValueError(
                f"this ONNX file's model reads side information (inputs {wanted}) and needs "
                f"{name}= {'(N,)' if single else '(B, N)'} (Lowe ratios d1 / d2 / mutual-NN flags of the "
                "matches; nacnet.match_images returns them: m['ratios'], m['mutual'])"
            )
        v = np.asarray(v)
        if single:
            v = v[None]
        if v.shape != x.shape[:2]:
            raise ValueError(
                f"{name}: expected shape {x.shape[:2] if not single else x.shape[1:2]} like x's "
                f"matches, got {v.shape if not single else v.shape[1:]}"
            )
        if name == "ratios":
            v = v.astype(np.float32)
            if not (np.isfinite(v).all() and (v >= 0).all() and (v <= 1 + RATIO_TOL).all()):
                raise ValueError("ratios: expected finite Lowe ratios in [0, 1]")
            v = np.clip(v, 0.0, 1.0)
        else:
            if v.dtype != bool and not np.isin(v, (0, 1)).all():
                raise ValueError("mutual: expected bool flags (True / False or 0 / 1)")
            v = v.astype(bool)
        feeds[name] = v
    outs = session.run(list(OUTPUT_NAMES), feeds)
    res = dict(zip(OUTPUT_NAMES, outs))
    return {k: v[0] for k, v in res.items()} if single else res


def weighted_eight_point_numpy(x: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Weighted eight-point in numpy float64 (as :func:`nacnet.geometry.weighted_eight_point`).

    Args:
        x: ``(N, 4)`` normalized matches; weights: ``(N,)`` non-negative.
    Returns:
        ``(3, 3)`` E (row-major smallest eigenvector of ``sum_i w_i r_i r_i^T``), unit norm,
        largest-magnitude entry positive; ``x1^T E x0 ~ 0``.
    """
    x = np.asarray(x, dtype=np.float64)
    w = np.asarray(weights, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 4 or w.shape != (x.shape[0],):
        raise ValueError(f"expected x (N, 4) and weights (N,), got {x.shape} and {w.shape}")
    w = w / max(w.sum(), 1e-12)
    p, q, pt, qt = x.T
    rows = np.stack([pt * p, pt * q, pt, qt * p, qt * q, qt, p, q, np.ones_like(p)], axis=1)
    M = (rows * w[:, None]).T @ rows
    v = np.linalg.eigh(0.5 * (M + M.T))[1][:, 0]
    v = v * (1.0 if v[np.argmax(np.abs(v))] >= 0 else -1.0)
    return (v / np.linalg.norm(v)).reshape(3, 3)


def pose_numpy(E: np.ndarray, x: np.ndarray, inliers: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """``cv2.recoverPose`` on the inliers of the *original* normalized matches (identity camera):
    ``R (3, 3)``, unit ``t (3,)`` (X1 = R X0 + t) and the number of inliers in front of both cameras."""
    import cv2

    x = np.asarray(x, dtype=np.float64)
    mask = np.asarray(inliers, dtype=np.uint8).reshape(-1, 1)
    n, R, t, _ = cv2.recoverPose(
        np.asarray(E, np.float64),
        np.ascontiguousarray(x[:, :2]),
        np.ascontiguousarray(x[:, 2:]),
        np.eye(3),
        mask=mask.copy(),
    )
    t = t.reshape(3)
    return R, t / np.linalg.norm(t), int(n)
