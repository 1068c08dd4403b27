"""Training with a ``generator: torch`` synthetic source: pairs made in the training loop,
mixed with the loaded sources, resume-exact, and a config of the old schema still resumes."""

from __future__ import annotations

import pytest
import torch

from nacnet.config import resolve_config
from nacnet.data.sources import DEFERRED, build_train_dataset, build_train_loader, complete_batch, deferred_streams
from nacnet.training import checkpoint as ckpt
from nacnet.training.trainer import train


def _with_torch_source(raw: dict, weight: float = 1.0) -> dict:
    raw["data"]["train"]["sources"]["gpu"] = {
        "type": "synthetic",
        "generator": "torch",
        "seed": 21,
        "weight": weight,
        "config": {"num_matches": [60, 140]},
    }
    return raw


def test_torch_source_batches_are_mixed_at_their_places_and_reproducible(tiny_config):
    conf = resolve_config(_with_torch_source(tiny_config(batch_size=8)))
    ds = build_train_dataset(conf)
    streams = deferred_streams(ds)
    assert list(streams) == ["gpu"]

    def batches(start: int) -> list[dict]:
        loader = build_train_loader(ds, 8, 4, start, seed=conf["seed"])
        return [
            complete_batch(b, streams, start + i, 0, 1, "cpu", max_matches=100, clean_inliers=True)
            if DEFERRED in b
            else b
            for i, b in enumerate(loader)
        ]

    full, resumed = batches(0), batches(2)
    seen = set()
    for b in full:
        assert b["x"].shape[0] == 8 and b["x"].shape[1] <= 100 and b["mask"].shape == b["labels"].shape
        assert b["x"].dtype == torch.float32 and b["E"].dtype == torch.float64
        seen |= set(b["source"])
        for i, src in enumerate(b["source"]):  # padding is masked, names follow the pairs
            n = int(b["num_matches"][i])
            assert b["mask"][i, :n].all() and not b["mask"][i, n:].any()
            assert b["name"][i].startswith("synthetic-torch/" if src == "gpu" else "synthetic/")
        gpu = torch.tensor([s == "gpu" for s in b["source"]])
        lab = b["labels"] & b["mask"]  # stage 1: the labelled inliers are the clean points
        assert torch.equal(b["x"][lab & gpu[:, None]], b["x_clean"][lab & gpu[:, None]])
    assert seen == {"gpu", "syn"}
    for a, b in zip(full[2:], resumed):  # a resumed run sees the same batches
        assert a["source"] == b["source"] and torch.equal(a["x"], b["x"]) and torch.equal(a["labels"], b["labels"])


def test_training_with_a_torch_source_resumes_exactly(tmp_path, tiny_config):
    def conf(steps: int) -> dict:
        raw = _with_torch_source(tiny_config(steps=steps, checkpoint_every=3))
        raw["data"]["val"]["sources"]["gpuval"] = {
            "type": "synthetic",
            "generator": "torch",
            "seed": 22,
            "num_pairs": 4,
            "config": {"num_matches": [60, 100]},
        }
        return resolve_config(raw)

    full = train(conf(6), out_dir=tmp_path / "full")
    assert full["steps"] == 6 and "gpuval/mAP@5" in full["final_val"]
    train(conf(3), out_dir=tmp_path / "part")
    part = train(conf(6), out_dir=tmp_path / "part", resume=True)
    assert part["start_step"] == 3
    a = ckpt.load_checkpoint(tmp_path / "full" / "last.pt")["model"]
    b = ckpt.load_checkpoint(tmp_path / "part" / "last.pt")["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_a_run_saved_before_the_generator_key_existed_resumes(tmp_path, tiny_config):
    out = tmp_path / "run"
    raw = tiny_config(steps=2, checkpoint_every=2)
    raw["data"]["val"]["sources"] = {}
    train(resolve_config(raw), out_dir=out)
    state = ckpt.load_checkpoint(out / "last.pt")
    del state["config"]["data"]["train"]["sources"]["syn"]["generator"]  # as written by older nacnet
    ckpt.atomic_save(state, out / "last.pt")
    changed = tiny_config(steps=3, checkpoint_every=2)
    changed["data"]["val"]["sources"] = {}
    changed["data"]["train"]["sources"]["syn"]["generator"] = "torch"
    with pytest.raises(ValueError, match="generator"):  # a real change is refused
        train(resolve_config(changed), out_dir=out, resume=True)
    raw3 = tiny_config(steps=3, checkpoint_every=2)
    raw3["data"]["val"]["sources"] = {}
    assert train(resolve_config(raw3), out_dir=out, resume=True)["start_step"] == 2


def test_bad_generator_value_is_a_config_error(tiny_config):
    raw = tiny_config()
    raw["data"]["train"]["sources"]["syn"]["generator"] = "cupy"
    with pytest.raises(ValueError, match=r"data.train.sources.syn.generator.*numpy.*torch"):
        resolve_config(raw)
