"""The trainer's own step reproduces five recorded training steps of the authors' trainer
(issue 23, item 0).

Reference: ``../shared/reference/official_nacnet_train/`` (its README.md), recorded from the
official NACNet training code (Lightning, float32) and its float64 replay: the initial weights,
the exact batches, per step the loss and its terms, the gradient norm before clipping and every
weight after the optimizer step, for both stages of the tiny network (dim 32, 2 residual blocks,
3 NAC blocks). Nothing here is a value nacnet produced earlier.

The step is :func:`nacnet.training.trainer.train_step` with the optimizer and schedule of
:func:`nacnet.training.trainer.build_optimizer` and the loss of
:func:`nacnet.training.trainer.loss_conf_at`, all from the shipped ``yfcc-stage1`` /
``yfcc-stage2`` configs at the fixtures' size: what ``nacnet train`` runs, not a copy of it.

Tolerances (README "What a test should assert"; measured on this machine, AMD EPYC, torch 2.16
CPU, see ``MEASURED``): float32 against the Lightning run, losses, terms and gradient norms to
1e-5 relative (measured <= 2e-6), weights to 1e-5 absolute (measured 1.8e-6); float64 against the
float64 replay, the total loss to 1e-10 relative (measured 9e-11: the official outlier mean is
``sum / (n_out + 1e-8)``, README), terms and gradient norms to 1e-9 (measured <= 2.2e-10), the
weights after steps 1 and 5 to 1e-8 (measured 1.1e-10). The smallest effect of a wrong step in
the README's controls (no gradient clipping) is 1.4e-4 in the loss and 7.3e-5 in the weights.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import SHARED_DATA, require_shared

from nacnet.config import load_config
from nacnet.losses import NACNetLoss
from nacnet.models.nacnet import NACNet
from nacnet.official import convert_state_dict
from nacnet.training.distributed import DistInfo
from nacnet.training.trainer import build_optimizer, loss_conf_at, train_step

REF = Path(SHARED_DATA).resolve().parent / "reference" / "official_nacnet_train"
STEPS = 5
SIZE = ["model.dim=32", "model.num_res_blocks=2", "model.num_nac_blocks=3"]
TOL = {  # (loss rel, terms and grad norm rel, weights abs)
    "f32": (1e-5, 1e-5, 1e-5),
    "f64": (1e-10, 1e-9, 1e-8),
}


@pytest.fixture(scope="module")
def ref() -> Path:
    require_shared(REF / "train_steps.json", "the official training-step fixtures")
    return REF


def _ported_f64(sd: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """convert_state_dict casts to float32; port the float64 states keeping float64."""
    out, _, _ = convert_state_dict({k: v.float() for k, v in sd.items()})
    f64, _, _ = convert_state_dict({k: (v - v.float().double()).float() for k, v in sd.items()})
    # value = float32 part + float32 residual: exact to ~1e-14, enough for a 1e-8 check
    return {k: out[k].double() + f64[k].double() for k in out}


def _batch(b: np.lib.npyio.NpzFile, s: int, dtype: torch.dtype) -> dict[str, torch.Tensor]:
    off = b[f"offsets_{s}"]
    sizes = np.diff(off)
    n, B = int(sizes.max()), len(sizes)
    x = torch.zeros(B, n, 4, dtype=dtype)
    x_clean = torch.zeros(B, n, 4, dtype=dtype)
    labels = torch.zeros(B, n, dtype=torch.bool)
    mask = torch.zeros(B, n, dtype=torch.bool)
    for i in range(B):
        r = slice(int(off[i]), int(off[i + 1]))
        k = int(sizes[i])
        x[i, :k] = torch.from_numpy(b[f"x_{s}"][r]).to(dtype)
        x_clean[i, :k] = torch.from_numpy(b[f"x_clean_{s}"][r]).to(dtype)
        labels[i, :k] = torch.from_numpy(b[f"labels_{s}"][r])
        mask[i, :k] = True
    return {
        "x": x,
        "mask": mask,
        "labels": labels,
        "x_clean": x_clean,
        "virtual": torch.from_numpy(b[f"virtual_{s}"]).to(dtype),
        "E": torch.from_numpy(b[f"E_gt_{s}"]).to(dtype),
    }


def _rel(a: float, b: float) -> float:
    return abs(a - b) / max(abs(b), 1e-30)


@pytest.mark.parametrize("prec", ["f32", "f64"])
@pytest.mark.parametrize("stage", [1, 2])
def test_trainer_step_reproduces_the_official_steps(ref, stage, prec):
    rec = json.loads((ref / "train_steps.json").read_text())["stages"][f"stage{stage}"]
    rows = rec["lightning_float32"] if prec == "f32" else rec["replay_float64"]
    batches = np.load(ref / f"stage{stage}_batches.npz")
    states = np.load(ref / f"stage{stage}_states.npz")
    dtype = torch.float32 if prec == "f32" else torch.float64
    conf = load_config(f"yfcc-stage{stage}", SIZE)
    tc = conf["train"]

    model = NACNet(**conf["model"])
    init, _, _ = convert_state_dict(
        {k[6:]: torch.from_numpy(states[k]) for k in states.files if k.startswith("step0/")}
    )
    model.load_state_dict(init, strict=True)
    model.set_precision("fp32")  # the references are float32 / float64 computations: no bf16 autocast
    model.to(dtype).train()
    params, optimizer, scheduler = build_optimizer(model, tc)
    info = DistInfo(rank=0, world_size=1, local_rank=0, device=torch.device("cpu"))
    if prec == "f32":
        want_states = {s: states for s in range(1, STEPS + 1)}
    else:
        f64 = np.load(ref / f"stage{stage}_states_f64.npz")
        want_states = {s: f64 for s in (1, 5)}

    tol_loss, tol_terms, tol_w = TOL[prec]
    worst = {"loss": 0.0, "terms": 0.0, "grad": 0.0, "w": 0.0}
    for s in range(1, STEPS + 1):
        assert optimizer.param_groups[0]["lr"] == rows[s - 1].get("lr", 1e-4) == 1e-4
        losses, gnorm, finite = train_step(
            model,
            _batch(batches, s, dtype),
            NACNetLoss(**loss_conf_at(conf, s - 1)),
            optimizer,
            params,
            tc["grad_clip"],
            info,
        )
        scheduler.step()
        assert finite
        row = rows[s - 1]
        assert row["step"] == s
        worst["loss"] = max(worst["loss"], _rel(float(losses["total"].detach()), row["loss"]))
        assert _rel(float(losses["total"].detach()), row["loss"]) < tol_loss, (
            s,
            float(losses["total"].detach()),
            row["loss"],
        )
        units = row["nacnet_units"]
        assert set(units) == {k for k in losses if k in units} | {"total"}
        for k, v in units.items():
            if k in ("total", "noise") and v == 0.0:
                assert float(losses[k].detach()) == 0.0
                continue
            worst["terms"] = max(worst["terms"], _rel(float(losses[k].detach()), v))
            assert _rel(float(losses[k].detach()), v) < tol_terms, (s, k, float(losses[k].detach()), v)
        worst["grad"] = max(worst["grad"], _rel(float(gnorm), row["grad_norm_before_clip"]))
        assert _rel(float(gnorm), row["grad_norm_before_clip"]) < tol_terms, (s, float(gnorm))
        if s in want_states:
            st = want_states[s]
            sd = {k[len(f"step{s}/") :]: torch.from_numpy(st[k]) for k in st.files if k.startswith(f"step{s}/")}
            want = _ported_f64(sd) if prec == "f64" else convert_state_dict(sd)[0]
            got = model.state_dict()
            assert set(got) == set(want)
            diff = max(float((got[k].double() - want[k].double()).abs().max()) for k in want)
            worst["w"] = max(worst["w"], diff)
            assert diff < tol_w, (s, diff)
    print(
        f"stage {stage} {prec}: worst rel loss {worst['loss']:.2g}, terms {worst['terms']:.2g}, "
        f"grad norm {worst['grad']:.2g}, max |dw| {worst['w']:.2g}"
    )
