"""NACNet's line-fitting demonstration (paper Fig. 2): Deep Sets denoising and classification.

Each set holds 100 noisy points on a random line plus 900 uniform outliers in [-1, 1]^2 (90 %
outliers). A small NAC-style Deep Sets network predicts per point an inlier logit and a
displacement; the denoised points are ``x_hat = x - delta``. Each of its three blocks is a
kernel set layer (:class:`KernelSetLayer`: a weighted kernel density of the set along random
directions, evaluated at each point) followed by nacnet's ``SetLayer`` (Softplus + LayerNorm with
a per-set mean term) and NACNet's two heads; block k+1 denoises block k's output further and
pools with block k's inlier probabilities. It is trained on freshly sampled sets with a weighted binary
cross-entropy plus the L2 distance of the denoised inliers to their noise-free positions (the
orthogonal projection of each noisy inlier onto the true line, the analogue of the OTM in the
two-view case), as in NACNet's L_cls + a_ns L_ns.

Run (CPU, seeded)::

    python examples/line_fitting.py                # about 3 minutes of one CPU core
    python examples/line_fitting.py --quick        # about 30 s, for tests
    python examples/line_fitting.py --out fig.png --steps 4000

It prints the mean absolute distance of the inliers to the true line before and after
denoising, and the inlier classification precision / recall / F1, on held-out sets, and saves a
figure (input points vs denoised points) to ``--out``.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

try:
    from nacnet.models.nacnet import SetLayer
except ImportError:  # running from a source checkout without installing
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from nacnet.models.nacnet import SetLayer

NUM_INLIERS = 100
NUM_OUTLIERS = 900
NOISE_SIGMA = 0.02  # inlier noise (isotropic Gaussian), in units of the [-1, 1] square


# --------------------------------------------------------------------------------------------
# data


def sample_sets(
    rng: np.random.Generator, batch: int, n_in: int = NUM_INLIERS, n_out: int = NUM_OUTLIERS, sigma: float = NOISE_SIGMA
) -> dict[str, np.ndarray]:
    """``batch`` sets of ``n_in`` noisy points on a random line plus ``n_out`` outliers.

    A line is ``n . p = rho`` with unit normal ``n = (cos phi, sin phi)``, ``phi ~ U[0, pi)``,
    ``rho ~ U[-0.6, 0.6]``; inliers are uniform on its chord inside ``[-1, 1]^2`` plus
    ``N(0, sigma^2 I)`` noise; outliers are uniform in ``[-1, 1]^2``. Points are shuffled.

    Returns ``x (B, N, 2)`` float32, ``inlier (B, N)`` bool, ``clean (B, N, 2)`` float32 (the
    orthogonal projection onto the true line for inliers, the point itself for outliers),
    ``normal (B, 2)`` and ``rho (B,)`` float64.
    """
    phi = rng.uniform(0.0, math.pi, batch)
    rho = rng.uniform(-0.6, 0.6, batch)
    nrm = np.stack([np.cos(phi), np.sin(phi)], -1)
    d = np.stack([-np.sin(phi), np.cos(phi)], -1)
    base = rho[:, None] * nrm
    # chord of the line inside the square: s with |base + s d|_inf <= 1
    with np.errstate(divide="ignore"):
        a = (-1.0 - base) / d
        b = (1.0 - base) / d
    lo = np.where(np.abs(d) > 1e-12, np.minimum(a, b), -np.inf).max(-1)
    hi = np.where(np.abs(d) > 1e-12, np.maximum(a, b), np.inf).min(-1)
    s = rng.uniform(lo[:, None], hi[:, None], (batch, n_in))
    on_line = base[:, None] + s[..., None] * d[:, None]
    noisy = on_line + sigma * rng.normal(size=on_line.shape)
    # noise-free position: orthogonal projection of the noisy point onto the line
    clean_in = noisy - ((noisy * nrm[:, None]).sum(-1) - rho[:, None])[..., None] * nrm[:, None]
    outl = rng.uniform(-1.0, 1.0, (batch, n_out, 2))
    x = np.concatenate([noisy, outl], 1)
    clean = np.concatenate([clean_in, outl], 1)
    inl = np.concatenate([np.ones((batch, n_in), bool), np.zeros((batch, n_out), bool)], 1)
    perm = np.argsort(rng.random((batch, n_in + n_out)), axis=1)
    take = lambda v: np.take_along_axis(v, perm[..., None] if v.ndim == 3 else perm, axis=1)  # noqa: E731
    return {
        "x": take(x).astype(np.float32),
        "inlier": take(inl),
        "clean": take(clean).astype(np.float32),
        "normal": nrm,
        "rho": rho,
    }


def line_residual(x: np.ndarray, normal: np.ndarray, rho: np.ndarray) -> np.ndarray:
    """Absolute distance of points ``x (B, N, 2)`` to the lines ``n . p = rho``: ``(B, N)``."""
    return np.abs((x * normal[:, None]).sum(-1) - rho[:, None])


# --------------------------------------------------------------------------------------------
# model: NAC blocks on 2-d points


class KernelSetLayer(nn.Module):
    """Deep Sets input layer for 2-d points: a weighted kernel density of the set, evaluated at
    each point, along ``num_freq`` fixed random directions.

    With Fourier features ``phi(x) = exp(i W^T x)`` (frequencies ``W (2, K)``: random directions,
    lengths drawn from ``scales``), the pooled term is ``m = sum_j w_j phi(x_j) / sum_j w_j`` and
    the output for point i is ``[Re, Im](phi(x_i) conj(m))``, i.e. ``mean_j w_j cos(w.(x_i - x_j))``
    and ``mean_j w_j sin(w.(x_i - x_j))``: ``(B, N, 2K)``. It is a permutation-equivariant
    Deep Sets layer (a per-point term combined with a set mean, by a product instead of a sum);
    the product lets a small network see "how many points share my offset along w" after a few
    hundred steps, where additive set layers alone need far longer training on 90 % outliers.
    """

    def __init__(self, num_freq: int = 128, scales: tuple[float, ...] = (4.0, 8.0, 16.0, 32.0), seed: int = 0):
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        ang = torch.rand(num_freq, generator=g) * math.pi
        k = torch.tensor(scales)[torch.randint(0, len(scales), (num_freq,), generator=g)]
        self.register_buffer("W", torch.stack([torch.cos(ang), torch.sin(ang)]) * k)

    def forward(self, x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        z = x @ self.W
        c, s = torch.cos(z), torch.sin(z)
        wn = (w / w.sum(1, keepdim=True)).unsqueeze(-1)
        mc, ms = (wn * c).sum(1, keepdim=True), (wn * s).sum(1, keepdim=True)
        return torch.cat([c * mc + s * ms, s * mc - c * ms], -1)


class NACBlock2D(nn.Module):
    """Kernel set layer + set encoder (nacnet ``SetLayer``: input layer and ``num_res``
    residual pairs) + classification head (one inlier logit) + noise head (2-d displacement,
    times ``noise_scale``), as in a NACNet NAC block."""

    def __init__(self, dim: int, num_res: int, noise_scale: float, num_freq: int):
        super().__init__()
        self.kernel = KernelSetLayer(num_freq)
        self.inp = SetLayer(2 * num_freq, dim)
        self.res = nn.ModuleList(nn.ModuleList([SetLayer(dim, dim), SetLayer(dim, dim)]) for _ in range(num_res))
        self.cls = nn.Sequential(nn.Linear(dim, dim), nn.Softplus(), nn.Linear(dim, 1))
        self.noise = nn.Sequential(nn.Linear(dim, dim), nn.LeakyReLU(0.1), nn.Linear(dim, 2))
        self.noise_scale = noise_scale

    def forward(
        self, x: torch.Tensor, w: torch.Tensor, prev: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        h = self.inp(10.0 * self.kernel(x, w), None, None)
        if prev is not None:
            h = h + prev
        for a, b in self.res:
            h = h + b(a(h, None, None), None, None)
        logit = self.cls(h).squeeze(-1)
        x_hat = x - self.noise_scale * self.noise(h)
        return logit, x_hat, h


class LineNAC(nn.Module):
    """``num_blocks`` NAC blocks. Block k+1 takes block k's denoised points (cumulative
    denoising), adds block k's latent, and pools with block k's inlier probabilities as weights
    (as NACNet's confidences weight its DLT); block 1 pools uniformly. ``forward(x (B, N, 2))``
    returns per block ``(inlier logit (B, N), x_hat (B, N, 2))``."""

    def __init__(
        self, dim: int = 64, num_res: int = 1, num_blocks: int = 3, noise_scale: float = 0.05, num_freq: int = 96
    ):
        super().__init__()
        self.blocks = nn.ModuleList(NACBlock2D(dim, num_res, noise_scale, num_freq) for _ in range(num_blocks))

    def forward(self, x: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        outs, prev, cur = [], None, x
        w = torch.ones(x.shape[:2], dtype=x.dtype)
        for blk in self.blocks:
            logit, cur, prev = blk(cur, w, prev)
            w = torch.sigmoid(logit).detach() + 1e-3
            outs.append((logit, cur))
        return outs


def loss_fn(
    outs: list[tuple[torch.Tensor, torch.Tensor]], inlier: torch.Tensor, clean: torch.Tensor, w_noise: float
) -> torch.Tensor:
    """Sum over blocks of class-balanced BCE + ``w_noise`` x mean L2 distance of the denoised
    inliers to their noise-free positions."""
    y = inlier.float()
    pos = y.mean().clamp_min(1e-6)
    weight = torch.where(inlier, 0.5 / pos, 0.5 / (1 - pos))  # balance 10 % inliers vs 90 % outliers
    total = torch.zeros((), dtype=clean.dtype)
    for logit, x_hat in outs:
        total = total + (F.binary_cross_entropy_with_logits(logit, y, reduction="none") * weight).mean()
        err = (x_hat - clean).norm(dim=-1)
        total = total + w_noise * (err * y).sum() / y.sum()
    return total


# --------------------------------------------------------------------------------------------
# training, evaluation, figure


def train(model: LineNAC, steps: int, batch: int, seed: int, lr: float, w_noise: float, log_every: int) -> None:
    rng = np.random.default_rng(seed)
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=steps, pct_start=0.1)
    t0 = time.time()
    for step in range(1, steps + 1):
        d = sample_sets(rng, batch)
        x, inl, clean = (torch.from_numpy(d[k]) for k in ("x", "inlier", "clean"))
        loss = loss_fn(model(x), inl, clean, w_noise)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        sched.step()
        if log_every and (step % log_every == 0 or step == steps):
            print(f"step {step:5d}/{steps}  loss {loss.item():.4f}  ({time.time() - t0:.0f} s)", flush=True)


@torch.no_grad()
def evaluate(model: LineNAC, data: dict[str, np.ndarray]) -> dict[str, float | np.ndarray]:
    """Residuals of the GT inliers to the true line before/after denoising (last block) and the
    per-set inlier classification precision / recall / F1 (probability > 0.5), averaged."""
    model.eval()
    logit, x_hat = model(torch.from_numpy(data["x"]))[-1]
    x_hat = x_hat.numpy().astype(np.float64)
    pred = torch.sigmoid(logit).numpy() > 0.5
    inl = data["inlier"]
    before = line_residual(data["x"].astype(np.float64), data["normal"], data["rho"])[inl]
    after = line_residual(x_hat, data["normal"], data["rho"])[inl]
    tp = (pred & inl).sum(1)
    prec = tp / np.maximum(pred.sum(1), 1)
    rec = tp / inl.sum(1)
    f1 = np.where(prec + rec > 0, 2 * prec * rec / np.maximum(prec + rec, 1e-12), 0.0)
    return {
        "before": float(before.mean()),
        "after": float(after.mean()),
        "median_before": float(np.median(before)),
        "median_after": float(np.median(after)),
        "precision": float(prec.mean()),
        "recall": float(rec.mean()),
        "f1": float(f1.mean()),
        "x_hat": x_hat,
        "pred": pred,
    }


def save_figure(path: Path, data: dict[str, np.ndarray], x_hat: np.ndarray, pred: np.ndarray, index: int = 0) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x, inl = data["x"][index], data["inlier"][index]
    nrm, rho = data["normal"][index], data["rho"][index]
    d = np.array([-nrm[1], nrm[0]])
    line = rho * nrm[None] + np.linspace(-2, 2, 2)[:, None] * d[None]
    fig, axes = plt.subplots(1, 2, figsize=(10, 5), sharex=True, sharey=True)
    ax = axes[0]
    ax.scatter(*x[~inl].T, s=4, c="0.7", label=f"outliers ({(~inl).sum()})")
    ax.scatter(*x[inl].T, s=8, c="tab:red", label=f"noisy inliers ({inl.sum()})")
    ax.set_title("input X")
    ax = axes[1]
    ax.scatter(*x_hat[index][~inl].T, s=4, c="0.85", label="outliers, denoised")
    ax.scatter(*x_hat[index][inl].T, s=8, c="tab:purple", label="inliers, denoised")
    ax.set_title(r"denoised $\hat{X}$")
    for ax in axes:
        ax.plot(*line.T, "k--", lw=0.8, label="true line")
        ax.set_xlim(-1.05, 1.05)
        ax.set_ylim(-1.05, 1.05)
        ax.set_aspect("equal")
        ax.legend(loc="lower left", fontsize=7)
    fig.suptitle(
        f"Deep Sets line fitting: {inl.sum()} inliers + {(~inl).sum()} outliers "
        f"(sigma = {NOISE_SIGMA}); predicted inliers in this set: {int(pred[index].sum())}"
    )
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp.png")
    fig.savefig(tmp, dpi=120)
    plt.close(fig)
    os.replace(tmp, path)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="short training (about 20 s), for tests")
    p.add_argument("--steps", type=int, default=None, help="training steps (default: 1100, --quick: 150)")
    p.add_argument("--batch", type=int, default=8, help="sets per step (default: %(default)s)")
    p.add_argument("--lr", type=float, default=3e-3, help="peak learning rate (default: %(default)s)")
    p.add_argument(
        "--noise-weight", type=float, default=20.0, help="weight of the denoising loss (default: %(default)s)"
    )
    p.add_argument("--eval-sets", type=int, default=50, help="held-out sets for the numbers (default: %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="seed of weights, training and test sets")
    p.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch CPU threads (default: %(default)s; small matrices gain little from more)",
    )
    p.add_argument("--out", type=Path, default=Path("line_fitting.png"), help="figure path (default: %(default)s)")
    args = p.parse_args(argv)
    steps = args.steps if args.steps is not None else (150 if args.quick else 1100)
    if steps < 1 or args.batch < 1 or args.eval_sets < 1:
        p.error("--steps, --batch and --eval-sets must be positive")
    if args.threads < 1:
        p.error("--threads must be positive")
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    model = LineNAC()
    print(
        f"LineNAC: {sum(p.numel() for p in model.parameters()) / 1e3:.0f}k parameters, {steps} steps of "
        f"{args.batch} sets ({NUM_INLIERS} inliers + {NUM_OUTLIERS} outliers, sigma {NOISE_SIGMA})",
        flush=True,
    )
    t0, c0 = time.time(), time.process_time()
    train(model, steps, args.batch, args.seed, args.lr, args.noise_weight, log_every=max(steps // 10, 1))
    test = sample_sets(np.random.default_rng([args.seed, 1]), args.eval_sets)
    r = evaluate(model, test)
    save_figure(args.out, test, r["x_hat"], r["pred"])
    print(f"trained and evaluated in {time.time() - t0:.0f} s wall, {time.process_time() - c0:.0f} s CPU")
    print(
        f"inlier residual to the true line (mean |distance|, {args.eval_sets} held-out sets): "
        f"before {r['before']:.5f}  after {r['after']:.5f}  ({r['before'] / max(r['after'], 1e-12):.1f}x lower); "
        f"median before {r['median_before']:.5f}  after {r['median_after']:.5f}"
    )
    print(f"inlier classification: precision {r['precision']:.3f}  recall {r['recall']:.3f}  F1 {r['f1']:.3f}")
    print(f"figure: {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
