"""The trainer's rules one by one (issue 27): best.pt selection, learning-rate milestones,
gradient clipping, a non-finite step on one rank skipped on all ranks, and a DDP run resumed.

References: torch's own ``MultiStepLR`` (the schedule the official code uses) for the learning
rates; a plain autograd step with SGD (the update is the learning rate times the gradient, so the
clipping shows in the weights; Adam would hide it) for the clipping; a scripted metric sequence
for best.pt; an uninterrupted single-process run for the DDP resume.
"""

from __future__ import annotations

import copy
import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import torch
from helpers import essential_np, rotation_np

from nacnet.config import resolve_config
from nacnet.losses import NACNetLoss
from nacnet.models.nacnet import NACNet
from nacnet.training import checkpoint as ckpt
from nacnet.training import train
from nacnet.training import trainer as trainer_mod
from nacnet.training.distributed import DistInfo

SINGLE = DistInfo(rank=0, world_size=1, local_rank=0, device=torch.device("cpu"))
VAL_KEYS = ("mAP@10", "mAP@20", "precision", "recall", "f1", "outlier_confidence")


def _weights(path) -> dict[str, torch.Tensor]:
    obj = torch.load(path, weights_only=True)
    return obj["state_dict"] if "state_dict" in obj else obj["model"]


# ----------------------------------------------------------------------------------------------
# best.pt


def test_best_pt_holds_the_best_validation_not_the_last(tmp_path, tiny_config, monkeypatch):
    """Validations at steps 2, 4, 6, 8 score 0.1, 0.5, 0.3, 0.5 (scripted): best.pt is step 4
    (a tie does not replace it), with step 4's weights (the snapshot of that step), not the last
    (before, the tests validated once, so best = last)."""
    scores = iter([0.1, 0.5, 0.3, 0.5])

    def fake_validate(model, batches, device):
        return {"mAP@5": next(scores), **dict.fromkeys(VAL_KEYS, 0.0), "num_pairs": 8}

    monkeypatch.setattr(trainer_mod, "validate", fake_validate)
    conf = resolve_config(tiny_config(steps=8, val_every=2, checkpoint_every=4, snapshots=True))
    summary = train(conf, out_dir=tmp_path / "run")
    assert summary["best"] == {"metric": "mAP@5", "value": 0.5, "step": 4}
    best = ckpt.load_checkpoint(tmp_path / "run" / "best.pt")
    assert best["step"] == 4 and best["best"] == {"metric": "mAP@5", "value": 0.5, "step": 4}
    at4 = _weights(tmp_path / "run" / "snapshots" / "step-0000004.pt")
    last = _weights(tmp_path / "run" / "weights.pt")
    assert set(best["model"]) == set(at4)
    # (the snapshot zeroes the muted noise heads' output layers, trainer.export_model)
    shared = [k for k in at4 if "noise_head" not in k]
    assert len(shared) > 10 and all(torch.equal(best["model"][k], at4[k]) for k in shared)
    assert any(not torch.equal(best["model"][k], last[k]) for k in shared)  # training moved on after step 4
    rows = [json.loads(r) for r in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [(r["step"], r["mAP@5"]) for r in rows if r["type"] == "val"] == [(2, 0.1), (4, 0.5), (6, 0.3), (8, 0.5)]


# ----------------------------------------------------------------------------------------------
# learning-rate milestones


def _multisteplr(lr: float, milestones: list[int], gamma: float, steps: int) -> list[float]:
    """The learning rate of each of ``steps`` optimizer steps under torch's MultiStepLR."""
    opt = torch.optim.SGD([torch.zeros(1, requires_grad=True)], lr=lr)
    sched = torch.optim.lr_scheduler.MultiStepLR(opt, milestones=milestones, gamma=gamma)
    out = []
    for _ in range(steps):
        out.append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()
    return out


def test_lr_milestones_follow_multisteplr_and_survive_a_resume(tmp_path, tiny_config, monkeypatch):
    seen: list[float] = []
    real_step = trainer_mod.train_step

    def spy(net, batch, loss_fn, optimizer, *args, **kwargs):
        seen.append(optimizer.param_groups[0]["lr"])
        return real_step(net, batch, loss_fn, optimizer, *args, **kwargs)

    monkeypatch.setattr(trainer_mod, "train_step", spy)
    raw = {"lr": 1e-3, "lr_milestones": [2, 5], "lr_gamma": 0.1, "checkpoint_every": 3}
    expected = _multisteplr(1e-3, [2, 5], 0.1, 7)
    assert np.allclose(expected, [1e-3, 1e-3, 1e-4, 1e-4, 1e-4, 1e-5, 1e-5], rtol=1e-12)
    train(resolve_config(tiny_config(steps=7, **raw)), out_dir=tmp_path / "full")
    np.testing.assert_allclose(seen, expected, rtol=1e-12)
    # 3 steps, then resumed to 7: steps 4..7 continue the schedule from the checkpoint
    seen.clear()
    train(resolve_config(tiny_config(steps=3, **raw)), out_dir=tmp_path / "part")
    train(resolve_config(tiny_config(steps=7, **raw)), out_dir=tmp_path / "part", resume=True)
    np.testing.assert_allclose(seen, expected, rtol=1e-12)


# ----------------------------------------------------------------------------------------------
# gradient clipping


def _batch(seed: int = 1) -> dict[str, torch.Tensor]:
    rng = np.random.default_rng(seed)
    g = torch.Generator().manual_seed(seed)
    E = torch.tensor(
        np.stack([essential_np(rotation_np(rng), rng.normal(size=3)) for _ in range(2)]), dtype=torch.float32
    )
    x = torch.rand(2, 40, 4, generator=g) - 0.5
    return {
        "x": x,
        "x_clean": x + 1e-3,
        "labels": torch.rand(2, 40, generator=g) > 0.5,
        "mask": torch.ones(2, 40, dtype=torch.bool),
        "E": E,
    }


def _reference_grads(model: NACNet, batch, loss_fn) -> tuple[dict[str, torch.Tensor], float]:
    ref = copy.deepcopy(model)
    ref.zero_grad(set_to_none=True)
    loss_fn(ref(batch), batch)["total"].backward()
    grads = {n: p.grad.detach().double().clone() for n, p in ref.named_parameters() if p.grad is not None}
    return grads, float(np.sqrt(sum(float((g**2).sum()) for g in grads.values())))


@pytest.mark.parametrize("clip_fraction", [0.25, 0.0, 4.0])
def test_grad_clip_scales_the_global_norm(clip_fraction):
    """grad_clip = c: every gradient is scaled by min(1, c / |g|) with |g| the global 2-norm over
    all parameters (one factor for all, not per tensor); 0 does not clip. With SGD (lr 0.1) the
    weights after the step show it: w' = w - 0.1 g min(1, c / |g|)."""
    torch.manual_seed(0)
    model = NACNet(dim=16, num_res_blocks=1, num_nac_blocks=2).train()
    batch, loss_fn = _batch(), NACNetLoss(blocks="all", noise=False)
    grads, gnorm = _reference_grads(model, batch, loss_fn)
    clip = clip_fraction * gnorm
    before = {n: p.detach().double().clone() for n, p in model.named_parameters()}
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.SGD(params, lr=0.1)
    _, got_norm, finite = trainer_mod.train_step(model, batch, loss_fn, opt, params, clip, SINGLE)
    assert finite and float(got_norm) == pytest.approx(gnorm, rel=1e-5)  # the norm before clipping
    scale = min(1.0, clip / gnorm) if clip > 0 else 1.0
    for n, p in model.named_parameters():
        exp = before[n] - 0.1 * scale * grads.get(n, torch.zeros_like(before[n]))
        assert torch.allclose(p.detach().double(), exp, atol=1e-6, rtol=0), n


# ----------------------------------------------------------------------------------------------
# a non-finite step on one rank is skipped on every rank (gloo, CPU, 2 processes)


RANK_SCRIPT = textwrap.dedent("""
    import json, sys
    import torch, torch.distributed as dist
    sys.path.insert(0, sys.argv[4])
    from test_trainer_rules import _batch
    from nacnet.losses import NACNetLoss
    from nacnet.models.nacnet import NACNet
    from nacnet.training.distributed import DistInfo
    from nacnet.training.trainer import train_step
    rank, init, nan_rank = int(sys.argv[1]), sys.argv[2], int(sys.argv[3])
    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=init, rank=rank, world_size=2)
    info = DistInfo(rank=rank, world_size=2, local_rank=rank, device=torch.device("cpu"))
    out = []
    for step, bad in enumerate((False, True, False)):
        torch.manual_seed(0)
        model = NACNet(dim=16, num_res_blocks=1, num_nac_blocks=2).train()
        base = NACNetLoss(blocks="all", noise=False)
        def loss_fn(pred, batch, bad=bad):
            d = base(pred, batch)
            if bad and rank == nan_rank:  # a non-finite loss whose gradient is finite: only this rank sees it
                d = dict(d, total=d["total"] + float("nan"))
            return d
        before = [p.detach().clone() for p in model.parameters()]
        params = list(model.parameters())
        opt = torch.optim.Adam(params, lr=1e-3)
        _, gnorm, finite = train_step(model, _batch(seed=1 + rank), loss_fn, opt, params, 0.5, info)
        moved = any(not torch.equal(a, p.detach()) for a, p in zip(before, model.parameters()))
        out.append({"finite": finite, "moved": moved, "gnorm_finite": bool(torch.isfinite(gnorm))})
    print(json.dumps(out))
    dist.destroy_process_group()
""")


def test_nan_on_one_rank_skips_the_step_on_every_rank(tmp_path):
    script = tmp_path / "rank.py"
    script.write_text(RANK_SCRIPT)
    init = f"file://{tmp_path / 'store'}"
    here = os.path.dirname(os.path.abspath(__file__))
    tests_dir = os.path.dirname(here)
    env = dict(
        os.environ, OMP_NUM_THREADS="1", PYTHONPATH=os.pathsep.join([here, tests_dir, os.path.dirname(tests_dir)])
    )
    procs = [
        subprocess.Popen(
            [sys.executable, str(script), str(r), init, "1", here],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
        )
        for r in range(2)
    ]
    outs = [p.communicate(timeout=300) for p in procs]
    for p, (_, err) in zip(procs, outs):
        assert p.returncode == 0, err[-3000:]
    r0, r1 = (json.loads(o.strip().splitlines()[-1]) for o, _ in outs)
    # step 0 and 2: both ranks step; step 1: rank 1's loss is NaN, rank 0's is finite (and its
    # gradient too), yet rank 0 skips as well
    assert [s["finite"] for s in r0] == [s["finite"] for s in r1] == [True, False, True]
    assert [s["moved"] for s in r0] == [s["moved"] for s in r1] == [True, False, True]
    assert r0[1]["gnorm_finite"] and r1[1]["gnorm_finite"]


# ----------------------------------------------------------------------------------------------
# DDP resume


@pytest.mark.slow
def test_ddp_run_resumed_matches_an_uninterrupted_run(tmp_path, tiny_config, write_yaml, child_env, python):
    """torchrun (2 processes, gloo): 2 steps, then resumed to 4 steps; the weights equal those
    of one uninterrupted process with the same global batch (DDP averages the two halves'
    gradients: equal up to float32 summation order, the tolerance of test_ddp.py)."""
    cfg = write_yaml(tmp_path / "tiny.yaml", tiny_config(steps=2, batch_size=8, checkpoint_every=2, val_every=0))
    out = tmp_path / "ddp"
    run = [python, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2", "-m", "nacnet", "train"]
    res = subprocess.run(
        run + ["--config", str(cfg), "--out", str(out)],
        env=child_env,
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    assert ckpt.load_checkpoint(out / "last.pt")["step"] == 2
    res = subprocess.run(
        run + ["--resume", "--out", str(out), "train.steps=4"],
        env=child_env,
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["world_size"] == 2 and summary["start_step"] == 2 and summary["steps"] == 4
    single = train(
        resolve_config(tiny_config(steps=4, batch_size=8, checkpoint_every=2, val_every=0)), out_dir=tmp_path / "single"
    )
    assert single["world_size"] == 1
    a, b = _weights(out / "weights.pt"), _weights(tmp_path / "single" / "weights.pt")
    assert all(torch.allclose(a[k], b[k], rtol=1e-4, atol=1e-5) for k in a)


# ----------------------------------------------------------------------------------------------
# data loading workers; the batch / world-size rule


def test_loader_workers_give_the_same_run(tmp_path, tiny_config):
    """num_workers = 2 (worker processes build the batches) trains exactly like num_workers = 0:
    the batch order comes from the seeded sampler. (The tiny synthetic source builds pair i from
    its own seed, so this does not exercise the per-worker seeding of random augmentation.)"""
    a = train(resolve_config(tiny_config(steps=4, num_workers=0)), out_dir=tmp_path / "w0")
    b = train(resolve_config(tiny_config(steps=4, num_workers=2)), out_dir=tmp_path / "w2")
    assert a["steps"] == b["steps"] == 4
    wa, wb = _weights(tmp_path / "w0" / "weights.pt"), _weights(tmp_path / "w2" / "weights.pt")
    assert all(torch.equal(wa[k], wb[k]) for k in wa)


def test_batch_size_must_divide_among_the_processes(tmp_path, tiny_config):
    conf = resolve_config(tiny_config(steps=2, batch_size=4))
    three = DistInfo(rank=0, world_size=3, local_rank=0, device=torch.device("cpu"))
    with pytest.raises(ValueError) as info:
        trainer_mod._train(conf, tmp_path, False, three)
    assert str(info.value) == "train.batch_size=4 is not divisible by the number of processes (3)"
