"""NACNet: Noise-Aware Consensus Network (Moran et al., NeurIPS 2024).

Architecture (the paper, Sec. 3 "Network architecture"):

- Set layer (Deep Sets, permutation-equivariant):
  ``y_i = LayerNorm(Softplus(A x_i + B mean_j x_j))``; the mean runs over the real matches of
  the same pair only (padding and other pairs of a batch never enter it).
- Set encoder: an input set layer (4 -> d), then ``num_res_blocks`` residual blocks of two set
  layers (d -> d -> d) with the identity added after the second.
- NAC block: set encoder + classification head (Linear-Softplus-Linear -> 2: outlier logit,
  weight logit) + noise head (Linear-LeakyReLU(0.1)-Linear -> 4, times ``noise_scale``) giving
  the displacement ``delta``; ``x_hat = x_in - delta``. Block k+1 takes block k's ``x_hat`` and
  adds block k's latent to the output of its input set layer (denoising is cumulative).
- Confidence (paper eq. 2): ``C_i = Yhat_i exp(W_i) / sum_j Yhat_j exp(W_j)`` with ``Yhat`` the
  inlier probability, computed as a masked softmax of ``log Yhat + W``.
- Weighted eight-point on ``(x_hat, C)`` gives each block's E; the last block's is the output.

Precision (:meth:`NACNet.set_precision`): ``"fp32"`` runs everything in float32. ``"bf16"`` runs
the d x d set layers and the heads' hidden layers under ``torch.autocast(dtype=bfloat16)`` (the
CPU's AMX / the GPU's tensor cores), and keeps in float32 what carries geometry: the input
coordinates and the input set layer (4 -> d, whose inputs differ at 1e-3 of values of order 1,
below bf16's 3 significant digits), the residual stream ``h`` (a float32 tensor plus a bf16
update is float32), the heads' output layers (d -> 2, d -> 4), ``delta``, ``x - delta``, the
confidences' softmax; the weighted eight-point runs in float64 either way. Parameters stay
float32 (autocast casts copies), so weights and checkpoints do not depend on the precision.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn
from torch.nn import functional as F

from nacnet.geometry import weighted_eight_point
from nacnet.timing import stage

default_conf: dict[str, Any] = {
    "dim": 512,  # width d of every set layer and head
    "num_res_blocks": 6,  # residual blocks (two set layers each) after the input set layer
    "num_nac_blocks": 3,  # NAC blocks, weights not shared; only the last one is used at inference
    "input_dim": 4,  # (p, q, p~, q~) normalized matches
    "noise_scale": 3e-3,  # noise-head output scale: the inlier threshold in normalized units
    "leaky_slope": 0.1,  # LeakyReLU slope of the noise head
    "layer_norm_eps": 1e-5,  # LayerNorm epsilon of the set layers
    "mute_noise": False,  # force delta = 0 (noise-free stage 1, or a no-denoising ablation)
    "side_info": [],  # extra input channels per match (beyond the paper): any of SIDE_INFO_KEYS
}

# side-information channels: name -> key of the sample / batch dict it is read from
SIDE_INFO_KEYS: dict[str, str] = {"ratio": "ratios", "mutual": "mutual"}


@stage("side features")
def side_info_features(
    data: dict[str, Any],
    names: list[str] | tuple[str, ...],
    shape: tuple[int, int],
    dtype: torch.dtype,
    device: torch.device,
) -> torch.Tensor | None:
    """The side-information channels ``(B, N, len(names))`` of a batch dict (``ratios (B, N)``
    Lowe ratios in (0, 1]; ``mutual (B, N)`` bool), or None when ``names`` is empty.

    Raises:
        ValueError: a channel's tensor is missing or has the wrong shape, or ratios are not finite.
    """
    if not names:
        return None
    cols = []
    for name in names:
        key = SIDE_INFO_KEYS[name]
        v = data.get(key)
        if v is None:
            raise ValueError(
                f"NACNet: this model reads the side information {list(names)} and needs "
                f"data[{key!r}] of shape {tuple(shape)} (from nacnet.match_images or the sample dict)"
            )
        if not torch.is_tensor(v):
            v = torch.as_tensor(v)
        if tuple(v.shape) != tuple(shape):
            raise ValueError(f"NACNet: data[{key!r}] must have shape {tuple(shape)}, got {tuple(v.shape)}")
        v = v.to(device=device, dtype=dtype)
        if name == "ratio" and not bool(torch.isfinite(v).all()):
            raise ValueError("NACNet: data['ratios'] has non-finite values (expected Lowe ratios in (0, 1])")
        cols.append(v)
    return torch.stack(cols, -1)


PRECISIONS = ("fp32", "bf16")


def check_precision(precision: str, where: str = "precision") -> str:
    """``precision`` if it is one of :data:`PRECISIONS`, else a ``ValueError`` naming ``where``."""
    if not isinstance(precision, str) or precision.lower() not in PRECISIONS:
        raise ValueError(f"{where}: expected one of {list(PRECISIONS)}, got {precision!r}")
    return precision.lower()


def bf16_supported(device: torch.device | str) -> bool:
    """Whether bf16 autocast is supported and fast on ``device``: a CUDA GPU with native bf16
    (``torch.cuda.is_bf16_supported``), or a CPU with bf16 matrix instructions (AMX or
    AVX512-BF16, as listed in ``/proc/cpuinfo``; elsewhere bf16 is emulated and slower)."""
    device = torch.device(device)
    if device.type == "cuda":
        return bool(torch.cuda.is_available() and torch.cuda.is_bf16_supported())
    if device.type != "cpu":
        return False
    return _cpu_has_bf16()


AUTO_BF16_MIN_DIM = 256  # "auto" picks bf16 for eager models at least this wide (measured)


def resolve_precision(
    precision: str | None, device: torch.device | str, dim: int | None = None, compiled: bool = False
) -> str:
    """``"fp32"`` or ``"bf16"`` for ``device``. ``None`` or ``"auto"``: ``"bf16"`` where
    :func:`bf16_supported` and the model gains from it, else ``"fp32"``. Measured on an AMX CPU
    (``benchmarks/RESULTS.md``, "bf16, torch.compile and threads"): bf16 gains for compiled
    models (dim 128: 1.16-1.65x end to end) and for eager models of width ``dim >=``
    :data:`AUTO_BF16_MIN_DIM` (dim 512: 1.22-1.43x; dim 256 training: 1.58x), while an eager
    dim-128 model (the shipped one) ran 0.83-1.05x, so it stays fp32; ``dim=None`` (model unknown) counts as wide. An explicit
    ``"fp32"`` / ``"bf16"`` is returned as is (bf16 on a CPU without bf16 instructions is
    emulated: correct, slower). Other values: ``ValueError``."""
    if precision is None or (isinstance(precision, str) and precision.lower() == "auto"):
        wide = dim is None or int(dim) >= AUTO_BF16_MIN_DIM
        return "bf16" if bf16_supported(device) and (compiled or wide) else "fp32"
    return check_precision(precision, "precision (fp32, bf16 or auto)")


def with_precision(model: NACNet, precision: str | None) -> NACNet:
    """``model`` itself when ``precision`` is None or already its precision, else a shallow copy
    that shares its parameters and buffers and runs in ``precision`` (the caller's model is not
    changed)."""
    if precision is None:
        return model
    dev = next(model.parameters()).device
    p = resolve_precision(precision, dev, model.conf["dim"], model.compiled)
    if p == model.precision:
        return model
    import copy

    out = copy.copy(model)  # shares _parameters / _modules: no weight copy
    out.precision = p
    return out


_CPU_BF16: bool | None = None


def _cpu_has_bf16() -> bool:
    global _CPU_BF16
    if _CPU_BF16 is None:
        flags: set[str] = set()
        try:
            with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
                for line in f:
                    if line.startswith("flags"):
                        flags = set(line.split(":", 1)[1].split())
                        break
        except OSError:
            pass
        _CPU_BF16 = bool(flags & {"amx_bf16", "avx512_bf16"})
    return _CPU_BF16


def _linear_fp32(layer: nn.Linear, h: torch.Tensor) -> torch.Tensor:
    """``layer(h)`` in the layer's dtype (float32, float64 for a ``.double()`` model) whatever
    autocast is in force (a small output layer)."""
    with torch.autocast(h.device.type, enabled=False):
        return F.linear(h.to(layer.weight.dtype), layer.weight, layer.bias)


# ----------------------------------------------------------------------------------------------
# torch.compile of the NAC blocks (NACNet.set_compile)

_COMPILED_FN: Any = None  # the compiled block function, shared by every block and model
_COMPILE_SEEN: set[tuple] = set()  # call signatures compiled so far (their time is logged once)
_COMPILE_FAILED: str | None = None  # why compilation is unavailable in this process


def _block_call(block: NACBlock, *args: Any) -> dict[str, torch.Tensor]:
    return NACBlock.forward(block, *args)


def _compiled_forward(
    block: NACBlock,
    x: torch.Tensor,
    mask: torch.Tensor | None,
    count: torch.Tensor | None,
    latent: torch.Tensor | None,
    *rest: Any,
) -> dict[str, torch.Tensor]:
    """``NACBlock.forward`` through the compiled function (installed as a block's ``forward`` by
    :meth:`NACNet.set_compile`). The first block's missing latent becomes zeros and a missing
    mask all-True, so every block and every call, masked or not, shares one compiled graph per
    (training / inference, precision, noise muting, batch of one / several); shapes are dynamic,
    so a new number of matches does not recompile. Falls back to eager on a compile failure."""
    global _COMPILED_FN, _COMPILE_FAILED
    import logging
    import time

    if _COMPILE_FAILED is not None or torch.compiler.is_compiling():
        return NACBlock.forward(block, x, mask, count, latent, *rest)
    B, N = x.shape[:2]
    if mask is None:
        mask = torch.ones(B, N, dtype=torch.bool, device=x.device)
        count = torch.full((B, 1), float(N), dtype=x.dtype, device=x.device)
    if latent is None:
        latent = torch.zeros(B, N, block.input_layer.A.out_features, dtype=x.dtype, device=x.device)
    if torch.is_inference_mode_enabled():  # one graph whether the inputs were made inside or not
        x, mask, count, latent = (t if t.is_inference() else t.clone() for t in (x, mask, count, latent))
    key = (torch.is_grad_enabled(), x.device.type, B == 1, *(r for r in rest if isinstance(r, bool)))
    if _COMPILED_FN is None:  # NACNET_COMPILE_BACKEND: a torch.compile backend other than inductor
        import os  # (the tests use aot_eager: the same graph capture and autograd, no C++ build)

        _COMPILED_FN = torch.compile(
            _block_call, dynamic=True, backend=os.environ.get("NACNET_COMPILE_BACKEND") or "inductor"
        )
    t0 = time.perf_counter()
    try:
        out = _COMPILED_FN(block, x, mask, count, latent, *rest)
    except Exception as exc:  # no C++ compiler, unsupported platform, an inductor bug, ...
        _COMPILE_FAILED = f"{type(exc).__name__}: {' '.join(str(exc).split())[:200]}"
        logging.getLogger("nacnet").warning(
            "nacnet: torch.compile of the set layers failed, running eager (%s)", _COMPILE_FAILED
        )
        return NACBlock.forward(block, x, mask, count, latent, *rest)
    if key not in _COMPILE_SEEN:
        _COMPILE_SEEN.add(key)
        logging.getLogger("nacnet").info(
            "nacnet: compiled the NAC blocks for %s on %s (%s, %s) in %.1f s (once per process)",
            "training" if key[0] else "inference",
            key[1],
            "batch of 1" if key[2] else "batch > 1",
            "bf16" if len(key) > 4 and key[4] else "fp32",
            time.perf_counter() - t0,
        )
    return out


def compile_available() -> tuple[bool, str]:
    """Whether :meth:`NACNet.set_compile` can compile here: (True, "") or (False, why). A
    failure found at a first compiled call also makes this (False, why) afterwards."""
    if _COMPILE_FAILED is not None:
        return False, _COMPILE_FAILED
    try:
        import torch._dynamo  # noqa: F401
    except Exception as exc:  # pragma: no cover - platform without dynamo
        return False, f"torch._dynamo unavailable ({exc})"
    import shutil

    cxx = shutil.which("g++") or shutil.which("c++") or shutil.which("clang++")
    if cxx is None:
        return False, "no C++ compiler (g++ / clang++) on PATH for inductor's CPU kernels"
    return True, ""


@stage("weighted eight-point")  # timed apart from the network
def _eight_point(x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """:func:`nacnet.geometry.weighted_eight_point`, looked up at call time (so it can be patched)."""
    return weighted_eight_point(x, w)


# ----------------------------------------------------------------------------------------------
# softplus off the slow path

SOFTPLUS_THRESHOLD = 20.0  # F.softplus's default: above it the output is the input


def _softplus_cpu(x: torch.Tensor) -> torch.Tensor:
    """``F.softplus(x)`` (beta 1, threshold 20) from vectorized element-wise kernels, no autograd.

    ``softplus(x) = -log(sigmoid(-x))``; the argument is clamped at the threshold (where
    ``sigmoid`` would underflow and ``log`` return ``-inf``) and ``max(., x)`` restores the
    identity above it (softplus(x) > x everywhere, so the maximum only acts there). float16 /
    bfloat16 inputs are computed in float32 and rounded once, as ATen's kernel does."""
    half = x.dtype in (torch.float16, torch.bfloat16)
    xf = x.float() if half else x
    y = torch.neg(xf).clamp_min_(-SOFTPLUS_THRESHOLD).sigmoid_().log_().neg_()
    y = torch.maximum(y, xf, out=y) if not half else torch.maximum(y, xf)
    return y.to(x.dtype) if half else y


class _FastSoftplus(torch.autograd.Function):
    """:func:`_softplus_cpu` forward, ATen's own ``softplus_backward`` (the gradient of
    ``F.softplus``, bit for bit)."""

    @staticmethod
    def forward(ctx: Any, x: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        ctx.save_for_backward(x)
        return _softplus_cpu(x)

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        (x,) = ctx.saved_tensors
        return torch.ops.aten.softplus_backward(grad, x, 1.0, SOFTPLUS_THRESHOLD)


def softplus(x: torch.Tensor) -> torch.Tensor:
    """``torch.nn.functional.softplus(x)`` (beta 1, threshold 20): the set layers' activation
    (the paper, Sec. 3 "Network architecture"), any shape, same dtype and device as ``x``.

    On the CPU, ATen's softplus kernel evaluates ``log1p(exp(x))`` one element at a time (no
    SIMD ``log1p``): it took 69 % of the shipped model's forward on an AVX-512 EPYC. This runs the
    same function through vectorized kernels (``sigmoid``, ``log``, ``maximum``): values within
    one float32 rounding of ``F.softplus`` (< 1e-6 absolute over the whole float range; may be
    0 or -0.0 where ``F.softplus`` gives a positive value below 6.2e-8, x < -16.6), gradient
    ``F.softplus``'s own (ATen's ``softplus_backward``). On CUDA and other devices, inside
    ``torch.compile`` (whose generated kernels are vectorized anyway) and while tracing (the
    ONNX export's TorchScript tracer: the graph keeps one ``Softplus`` op) it is ``F.softplus``
    itself."""
    if x.device.type != "cpu" or not x.is_floating_point() or torch.compiler.is_compiling() or torch.jit.is_tracing():
        return F.softplus(x)
    if torch.is_grad_enabled() and x.requires_grad:
        return _FastSoftplus.apply(x)
    return _softplus_cpu(x)


def masked_mean(h: torch.Tensor, mask: torch.Tensor | None, count: torch.Tensor | None) -> torch.Tensor:
    """Mean of ``h (B, N, C)`` over the real matches: ``(B, C)``."""
    if mask is None:
        return h.mean(1)
    return (h * mask.unsqueeze(-1).to(h.dtype)).sum(1) / count


class SetLayer(nn.Module):
    """Permutation-equivariant Deep Sets layer ``LN(Softplus(A x_i + B mean_j x_j))``."""

    def __init__(self, in_dim: int, out_dim: int, eps: float = 1e-5):
        super().__init__()
        self.A = nn.Linear(in_dim, out_dim)
        self.B = nn.Linear(in_dim, out_dim)
        self.norm = nn.LayerNorm(out_dim, eps=eps)

    def forward(self, h: torch.Tensor, mask: torch.Tensor | None, count: torch.Tensor | None) -> torch.Tensor:
        g = self.B(masked_mean(h, mask, count)) + self.A.bias  # (B, d): per-pair bias
        y = F.linear(h, self.A.weight)
        y = y + g.unsqueeze(1)
        return self.norm(softplus(y))


class ResidualSetBlock(nn.Module):
    """Two set layers (d -> d -> d) with the identity added after the second."""

    def __init__(self, dim: int, eps: float = 1e-5):
        super().__init__()
        self.layer1 = SetLayer(dim, dim, eps)
        self.layer2 = SetLayer(dim, dim, eps)

    def forward(self, h: torch.Tensor, mask: torch.Tensor | None, count: torch.Tensor | None) -> torch.Tensor:
        return h + self.layer2(self.layer1(h, mask, count), mask, count)


class NACBlock(nn.Module):
    """Set encoder + classification head + noise head (one noise-aware consensus block)."""

    bf16_input_layer = False  # run the input set layer under bf16 autocast too (measured: no)

    def __init__(self, conf: dict[str, Any]):
        super().__init__()
        d, eps = conf["dim"], conf["layer_norm_eps"]
        self.noise_scale = float(conf["noise_scale"])
        self.input_layer = SetLayer(conf["input_dim"] + len(conf["side_info"]), d, eps)
        self.res_blocks = nn.ModuleList([ResidualSetBlock(d, eps) for _ in range(conf["num_res_blocks"])])
        self.cls_head = nn.Sequential(nn.Linear(d, d), nn.Softplus(), nn.Linear(d, 2))
        self.noise_head = nn.Sequential(
            nn.Linear(d, d), nn.LeakyReLU(conf["leaky_slope"]), nn.Linear(d, conf["input_dim"])
        )

    def forward(
        self,
        x: torch.Tensor,
        mask: torch.Tensor | None,
        count: torch.Tensor | None,
        latent: torch.Tensor | None,
        mute_noise: bool,
        bf16: bool = False,
        side: torch.Tensor | None = None,
    ) -> dict[str, torch.Tensor]:
        dev = x.device.type
        with torch.autocast(dev, dtype=torch.bfloat16, enabled=bf16 and self.bf16_input_layer):
            h = self.input_layer(x if side is None else torch.cat([x, side], -1), mask, count)
        if latent is not None:
            h = h + latent
        with torch.autocast(dev, dtype=torch.bfloat16, enabled=bf16):
            for block in self.res_blocks:
                h = block(h, mask, count)
            c_hidden = softplus(self.cls_head[0](h))  # cls_head[1] is nn.Softplus: the same function
            n_hidden = None if mute_noise else self.noise_head[1](self.noise_head[0](h))
        c = _linear_fp32(self.cls_head[2], c_hidden)
        logit_out, w = c[..., 0], c[..., 1]
        if n_hidden is None:
            delta = torch.zeros_like(x)
        else:
            delta = _linear_fp32(self.noise_head[2], n_hidden) * self.noise_scale
        x_hat = x - delta
        score = F.logsigmoid(-logit_out) + w  # log(Yhat exp(W))
        if mask is not None:
            score = score.masked_fill(~mask, float("-inf"))
        conf = torch.softmax(score, dim=-1)
        if mask is not None:  # all-padding rows: softmax of all -inf is NaN
            conf = torch.where(mask, conf, torch.zeros_like(conf))
        return {
            "latent": h,
            "logits": logit_out,
            "weight_logits": w,
            "delta": delta,
            "x_denoised": x_hat,
            "confidence": conf,
        }


class NACNet(nn.Module):
    """The NACNet model. ``NACNet(**conf)``; see :data:`default_conf` for the keys.

    ``forward(data)`` takes a dict with

    - ``x``: ``(B, N, 4)`` normalized matches ``(p, q, p~, q~)`` (view 0 first);
    - ``mask`` (optional): ``(B, N)`` bool, True for real matches, False for padding;
    - ``mute_noise`` (optional): bool overriding the model's setting for this call;
    - for a model with ``side_info``: ``ratios (B, N)`` (float) and / or ``mutual (B, N)``
      (bool), the channels it reads (see :func:`side_info_features`).

    and returns a dict with the last block's outputs and ``blocks``, a list with one such dict
    per NAC block:

    - ``logits (B, N)``: logit of the *outlier* probability;
    - ``prob_outlier``, ``prob_inlier`` ``(B, N)``: sigmoid of ``logits`` / one minus it;
    - ``weight_logits (B, N)``: W of the classification head;
    - ``confidence (B, N)``: weights of the weighted DLT (sum to 1 per pair; 0 on padding);
    - ``delta (B, N, 4)``: predicted noise; ``x_denoised (B, N, 4)``: ``x_in - delta``;
    - ``E (B, 3, 3)``: weighted eight-point on ``(x_denoised, confidence)``, unit norm.

    Outputs at padded positions are zero. A pair's outputs do not depend on the other pairs of
    its batch or on padding.
    """

    default_conf = default_conf

    def __init__(self, **conf: Any):
        super().__init__()
        unknown = set(conf) - set(default_conf)
        if unknown:
            raise ValueError(f"NACNet: unknown config keys {sorted(unknown)}; known: {sorted(default_conf)}")
        self.conf = {**default_conf, **conf}
        for key in ("dim", "num_nac_blocks", "input_dim"):
            if int(self.conf[key]) < 1:
                raise ValueError(f"NACNet: {key} must be >= 1, got {self.conf[key]}")
        side = self.conf["side_info"]
        if (
            isinstance(side, str)
            or not isinstance(side, (list, tuple))
            or any(n not in SIDE_INFO_KEYS for n in side)
            or len(set(side)) != len(side)
        ):
            raise ValueError(
                f"NACNet: side_info must be a list of distinct names from {sorted(SIDE_INFO_KEYS)}, got {side!r}"
            )
        self.conf["side_info"] = list(side)
        if int(self.conf["num_res_blocks"]) < 0:
            raise ValueError(f"NACNet: num_res_blocks must be >= 0, got {self.conf['num_res_blocks']}")
        self.blocks = nn.ModuleList([NACBlock(self.conf) for _ in range(self.conf["num_nac_blocks"])])
        self.precision = "fp32"

    def set_precision(self, precision: str) -> NACNet:
        """``"fp32"`` or ``"bf16"`` (see the module docstring for what runs in bf16); returns
        the model. Not part of the weights: a runtime setting, like ``train()``/``eval()``."""
        self.precision = check_precision(precision, "NACNet.set_precision")
        return self

    @property
    def compiled(self) -> bool:
        """Whether the NAC blocks run through ``torch.compile`` (:meth:`set_compile`)."""
        return "forward" in self.blocks[0].__dict__

    def set_compile(self, enabled: bool = True) -> NACNet:
        """Run the NAC blocks (set encoder, heads, confidences: everything but the float64
        eight-point) through ``torch.compile`` (inductor; CPU and CUDA), or back to eager.

        Shapes are dynamic: any number of matches runs without a recompile. One graph is built
        per (training / inference, device, precision, noise muting, batch of one / several), the
        first call of each pays the compile time (tens of seconds on a CPU; logged once on the
        ``nacnet`` logger). Where compilation is unavailable (no C++ compiler, a failure at the
        first call) the model stays eager and one warning says why. Returns the model."""
        import types

        if enabled:
            ok, why = compile_available()
            if not ok:
                import logging

                logging.getLogger("nacnet").warning("nacnet: torch.compile unavailable, running eager (%s)", why)
                enabled = False
        for block in self.blocks:
            if enabled:
                block.forward = types.MethodType(_compiled_forward, block)
            else:
                block.__dict__.pop("forward", None)
        return self

    @property
    def mute_noise(self) -> bool:
        return bool(self.conf["mute_noise"])

    def set_mute_noise(self, mute: bool) -> None:
        """Stage switch: ``True`` forces every noise head's output to zero (noise-free stage)."""
        self.conf["mute_noise"] = bool(mute)

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())

    @stage("network")
    def forward(self, data: dict[str, Any]) -> dict[str, Any]:
        x = data["x"]
        if not torch.is_tensor(x) or x.dim() != 3 or x.shape[-1] != self.conf["input_dim"]:
            shape = tuple(x.shape) if torch.is_tensor(x) else type(x).__name__
            raise ValueError(f"NACNet: data['x'] must be a (B, N, {self.conf['input_dim']}) tensor, got {shape}")
        mask = data.get("mask")
        if mask is not None:
            if mask.shape != x.shape[:2]:
                raise ValueError(f"NACNet: data['mask'] must have shape {tuple(x.shape[:2])}, got {tuple(mask.shape)}")
            mask = mask.bool()
            count = mask.sum(1, keepdim=True).clamp_min(1).to(x.dtype)
            x = torch.where(mask.unsqueeze(-1), x, torch.zeros_like(x))
        else:
            count = None
        side = side_info_features(data, self.conf["side_info"], tuple(x.shape[:2]), x.dtype, x.device)
        if side is not None and mask is not None:
            side = torch.where(mask.unsqueeze(-1), side, torch.zeros_like(side))
        mute = bool(data.get("mute_noise", self.conf["mute_noise"]))
        bf16 = self.precision == "bf16"
        if x.dtype != torch.float32 and bf16:
            raise ValueError(f"NACNet: precision bf16 expects float32 input matches, got {x.dtype}")
        outs = []
        latent = None
        h = x
        for block in self.blocks:
            o = block(h, mask, count, latent, mute, bf16, side)
            latent, h = o["latent"], o["x_denoised"]
            if mask is not None:
                m = mask.to(x.dtype)
                o["logits"] = o["logits"] * m
                o["weight_logits"] = o["weight_logits"] * m
                o["delta"] = o["delta"] * m.unsqueeze(-1)
                o["x_denoised"] = o["x_denoised"] * m.unsqueeze(-1)
            o["prob_outlier"] = torch.sigmoid(o["logits"])
            o["prob_inlier"] = torch.sigmoid(-o["logits"])
            o["E"] = _eight_point(o["x_denoised"], o["confidence"])
            outs.append(o)
        last = {k: v for k, v in outs[-1].items() if k != "latent"}
        for o in outs:
            o.pop("latent")
        return {**last, "blocks": outs}
