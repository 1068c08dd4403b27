"""The training and validation data of a run, built from the resolved config: the source mix.

- :func:`build_source`: one data source (``synthetic``, ``image_pairs``, ``rendered``,
  ``hdf5``; :data:`nacnet.config.SOURCE_SCHEMAS`) as a dataset of sample dicts
  (:mod:`nacnet.data.sample`), optionally cached in memory, or (``data.precompute``)
  *precomputed*: every sample computed once up front, stored on disk
  (:class:`nacnet.data.precompute.PrecomputedSource`).
- :class:`TrainTransform`: what happens to each training sample, with the sample's own generator
  (:meth:`nacnet.data.mix.MixSchedule.rng`): augmentation (``data.train.augment``, by
  :class:`nacnet.data.augment.Augment`), a random subset of at most ``max_matches`` matches,
  and for stage 1 (``clean_inliers``, paper Sec. 3.2) the GT inliers of the input replaced by
  ``x_clean``.
- :func:`build_train_loader`: the weighted mix (:class:`nacnet.data.mix.MixedDataset`) and a
  DataLoader over this rank's shard of global batches ``start_step ...``.
- :func:`build_val_batches`: the validation pairs, collated once and kept in memory.
- ``generator: torch`` synthetic sources (:mod:`nacnet.data.synthetic_torch`) are *deferred*:
  the loader yields a placeholder for each of their samples (:data:`DEFERRED`), and the trainer
  makes those pairs on the training device with :func:`complete_batch`, batch ``step *
  world_size + rank`` of the source's stream (a pure function of the source's seed and that
  index: resume-exact), merged into the loaded pairs at their places in the batch.

Batches follow :func:`nacnet.data.sample.collate`: ``x (B, N, 4)`` normalized coordinates,
``mask (B, N)``, ``labels (B, N)``, ``x_clean``, ``E (B, 3, 3)``, ``virtual``, ...
"""

from __future__ import annotations

import dataclasses
import os
import random
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import ConcatDataset, DataLoader, Dataset

from nacnet.data.augment import Augment, subset_matches
from nacnet.data.cache import cache_root
from nacnet.data.image_pairs import ImagePairDataset, list_sets
from nacnet.data.mix import MixBatchSampler, MixedDataset
from nacnet.data.oanet_hdf5 import OANetHDF5Dataset
from nacnet.data.precompute import PRECOMPUTED_NAMESPACE, PrecomputedSource, source_key
from nacnet.data.rendered import build_rendered_source
from nacnet.data.sample import _PER_MATCH, collate
from nacnet.data.synthetic import SyntheticConfig, SyntheticPairs
from nacnet.data.synthetic_torch import TorchSyntheticPairs

# keys a training / validation batch needs (others are dropped before collate)
TRAIN_KEYS = ("name", "source", "x", "x_clean", "labels", "ratios", "mutual", "E", "R", "t", "virtual")

DEFERRED = "deferred"  # key of a placeholder sample / of a batch's deferred-pair positions


class DeferredSynthetic(Dataset):
    """Stand-in of a ``generator: torch`` synthetic source in the mix: one placeholder item
    ``{DEFERRED: True}``; the pairs come from ``stream`` (:class:`TorchSyntheticPairs`) in the
    training loop (:func:`complete_batch`)."""

    def __init__(self, stream: Any) -> None:
        self.stream = stream

    def __len__(self) -> int:
        return 1

    def __getitem__(self, i: int) -> dict[str, Any]:
        return {DEFERRED: True}


class MemoryCache(Dataset):
    """Keeps the items of ``dataset`` in memory after their first use (per process); returns
    copies, so a transform can never alter the cached sample."""

    def __init__(self, dataset: Dataset) -> None:
        self.dataset = dataset
        self._items: dict[int, dict[str, Any]] = {}

    def __len__(self) -> int:
        return len(self.dataset)  # type: ignore[arg-type]

    def __getitem__(self, i: int) -> dict[str, Any]:
        i = int(i)
        if i not in self._items:
            self._items[i] = self.dataset[i]
        return {k: (v.clone() if torch.is_tensor(v) else v) for k, v in self._items[i].items()}


def precomputed_path(src: Mapping[str, Any], data_root: str, cache_dir: str | os.PathLike | None = None) -> Path:
    """Where the precomputed samples of a resolved source config are cached:
    ``<cache root>/train-samples/<key>.pt`` (cache root: ``cache_dir``, else ``$NACNET_CACHE``,
    else ``~/.cache/nacnet``; key: :func:`nacnet.data.precompute.source_key`)."""
    folders = _sets_of(src, data_root) if src["type"] == "image_pairs" else []
    return cache_root(cache_dir) / PRECOMPUTED_NAMESPACE / f"{source_key(src, folders)}.pt"


def _sets_of(src: Mapping[str, Any], data_root: str) -> list[Path]:
    root = Path(os.path.expanduser(src["root"] if src["root"] is not None else data_root))
    if not root.is_dir():
        raise FileNotFoundError(
            f"image-pair data root not found: {root} (set data.root or the source's root, "
            "e.g. NACNET_SHARED_DATA=/path/to/data)"
        )
    found = {p.name: p for p in list_sets(root)}
    names = list(src["sets"]) if src["sets"] else sorted(found)
    missing = [n for n in names if n not in found]
    if missing:
        raise FileNotFoundError(f"set folder(s) {missing} not found under {root} (found: {sorted(found)})")
    excl = set(src["exclude"])
    unknown = excl - set(found)
    if unknown:
        raise ValueError(f"exclude: set(s) {sorted(unknown)} not found under {root} (found: {sorted(found)})")
    out = [found[n] for n in names if n not in excl]
    if not out:
        raise ValueError(f"no image-pair sets left under {root} after excluding {sorted(excl)}")
    return out


def build_source(
    src: Mapping[str, Any],
    data_root: str,
    precompute: bool = False,
    cache_dir: str | os.PathLike | None = None,
    progress: bool = True,
    name: str = "",
    key: str = "",
) -> Dataset:
    """The dataset of one resolved source config (see :data:`nacnet.config.SOURCE_SCHEMAS`).

    With ``precompute`` (``data.precompute``), a ``synthetic`` or ``image_pairs`` source whose
    ``cache`` is true becomes a :class:`nacnet.data.precompute.PrecomputedSource` (all samples
    computed once, disk cache under ``cache_dir``, see :func:`precomputed_path`); ``hdf5`` and
    ``rendered`` sources are never precomputed (too large / their own disk caches).
    ``key`` (e.g. ``data.train.sources.syn``) prefixes config errors so that they name the key
    to fix.

    Raises:
        ValueError: an invalid source config (naming ``key``), or a source without pairs.
        FileNotFoundError: the data root or a named set folder does not exist.
    """
    kind = src["type"]
    if kind == "synthetic":
        try:
            syn_conf = SyntheticConfig.from_dict(src["config"])
        except (ValueError, TypeError) as e:  # name the config key the user has to fix
            where = f"{key}.config" if key else "synthetic source config"
            raise ValueError(f"{where}: {e}") from None
        if src.get("generator", "numpy") == "torch":  # made in the training loop, never cached
            return DeferredSynthetic(TorchSyntheticPairs(syn_conf, seed=src["seed"]))
        ds: Dataset = SyntheticPairs(syn_conf, num_pairs=src["num_pairs"], seed=src["seed"])
        cache = src["cache"]
    elif kind == "image_pairs":
        parts = [
            ImagePairDataset(p, max_keypoints=src["max_keypoints"], cache_dir=src["cache_dir"])
            for p in _sets_of(src, data_root)
        ]
        ds = parts[0] if len(parts) == 1 else ConcatDataset(parts)
        cache = src["cache"]
    elif kind == "rendered":
        try:
            ds = build_rendered_source(src, data_root)
        except (ValueError, TypeError) as e:  # name the config key the user has to fix
            raise ValueError(f"{key or 'rendered source'}: {e}") from None
        cache = False  # its own disk cache (nacnet.data.rendered); never precomputed
        if src["cache"]:
            ds = MemoryCache(ds)
    elif kind == "hdf5":
        if not src["path"]:
            raise ValueError("an 'hdf5' data source needs a path (e.g. ${NACNET_DATA}/yfcc-sift-2000-train.hdf5)")
        ds = OANetHDF5Dataset(
            Path(os.path.expanduser(src["path"])),
            ratio_threshold=src["ratio_threshold"],
            max_matches=src["max_matches"],
            cache_dir=src["cache_dir"],
            mutual_only=src["mutual_only"],
            cache=src["label_cache"],
        )
        cache = False  # too large for memory; its labels are cached on disk
    else:  # the config checks the type already
        raise ValueError(f"unknown data source type {kind!r}")
    if len(ds) == 0:  # type: ignore[arg-type]
        raise ValueError(f"data source {dict(src)} has no pairs")
    if precompute and cache:
        return PrecomputedSource(ds, precomputed_path(src, data_root, cache_dir), desc=name or kind, progress=progress)
    return MemoryCache(ds) if cache else ds


def _random_cap(sample: dict[str, Any], max_matches: int, rng: np.random.Generator) -> dict[str, Any]:
    """At most ``max_matches`` random matches of the sample (kept in their order)."""
    n = int(sample["x"].shape[0])
    if not max_matches or n <= max_matches:
        return sample
    return subset_matches(sample, np.sort(rng.choice(n, size=max_matches, replace=False)))


def _only(sample: dict[str, Any], keys: Sequence[str]) -> dict[str, Any]:
    return {k: sample[k] for k in keys if k in sample}


class TrainTransform:
    """Per-sample training transform (see the module docstring). Picklable.

    Args:
        max_matches: keep a random subset of at most this many matches (0 = all).
        clean_inliers: replace the GT inliers of ``x`` by ``x_clean`` (stage 1).
        augment: ``augment(sample, rng) -> sample`` or None.
    """

    def __init__(
        self,
        max_matches: int = 0,
        clean_inliers: bool = False,
        augment: Callable[[dict[str, Any], np.random.Generator], dict[str, Any]] | None = None,
    ) -> None:
        self.max_matches, self.clean_inliers, self.augment = int(max_matches), bool(clean_inliers), augment

    def __call__(self, sample: dict[str, Any], rng: np.random.Generator) -> dict[str, Any]:
        if sample.get(DEFERRED):  # a generator: torch pair, made (and capped) in the training loop
            return sample
        if self.augment is not None:
            sample = self.augment(sample, rng)
        out = _only(_random_cap(sample, self.max_matches, rng), TRAIN_KEYS)
        if self.clean_inliers:
            out["x"] = torch.where(out["labels"].bool().unsqueeze(-1), out["x_clean"], out["x"])
        return out


def build_augment(conf: Mapping[str, Any] | None) -> Augment | None:
    """:class:`nacnet.data.augment.Augment` ``(**conf)``, or None for ``conf=None``."""
    if conf is None:
        return None
    known = [f.name for f in dataclasses.fields(Augment)]
    unknown = sorted(k for k in conf if k not in known)
    if unknown:  # nacnet.config checks the keys of a resolved config (with close matches)
        raise ValueError(f"unknown config key(s) {unknown} in data.train.augment (known keys: {', '.join(known)})")
    return Augment(**dict(conf))


def _seed_worker(worker_id: int) -> None:
    """DataLoader worker seeding: derived from the torch seed the loader gives each worker.
    (Samples do not depend on it: their randomness comes from (seed, k).)"""
    s = torch.initial_seed() % 2**32
    np.random.seed(s)
    random.seed(s)
    torch.set_num_threads(1)


def build_train_dataset(conf: Mapping[str, Any]) -> MixedDataset:
    """The mixed training stream of a resolved config."""
    d = conf["data"]
    sources = {k: v for k, v in d["train"]["sources"].items() if v["weight"] > 0}
    if not sources:
        raise ValueError("data.train.sources: no source with a positive weight")
    names = sorted(sources)
    datasets = [
        build_source(
            sources[n],
            d["root"],
            d["precompute"],
            d["precompute_cache_dir"],
            conf["train"]["progress"],
            name=n,
            key=f"data.train.sources.{n}",
        )
        for n in names
    ]
    transform = TrainTransform(
        d["train"]["max_matches"], d["train"]["clean_inliers"], build_augment(d["train"]["augment"])
    )
    return MixedDataset(
        datasets, [sources[n]["weight"] for n in names], seed=conf["seed"], transform=transform, names=names
    )


def build_train_loader(
    dataset: MixedDataset,
    batch_size: int,
    num_steps: int,
    start_step: int,
    rank: int = 0,
    world_size: int = 1,
    num_workers: int = 0,
    seed: int = 0,
) -> DataLoader:
    """DataLoader over this rank's shard of global batches ``start_step ... num_steps - 1``."""
    sampler = MixBatchSampler(batch_size, num_steps, start_step, rank, world_size)
    g = torch.Generator()
    g.manual_seed(int(seed) * 1000 + rank)
    return DataLoader(
        dataset,
        batch_sampler=sampler,
        collate_fn=mix_collate,
        num_workers=num_workers,
        worker_init_fn=_seed_worker if num_workers > 0 else None,
        generator=g,
        persistent_workers=False,
    )


def mix_collate(samples: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """:func:`nacnet.data.sample.collate` of the loaded samples; placeholders of deferred
    sources are left out and their places recorded as ``batch[DEFERRED] = {"positions": {source:
    [positions]}, "real": [positions of the collated samples]}`` (only when there are some)."""
    positions: dict[str, list[int]] = {}
    real = []
    for i, s in enumerate(samples):
        if s.get(DEFERRED):
            positions.setdefault(s["source"], []).append(i)
        else:
            real.append(i)
    if not positions:
        return collate(samples)
    batch = collate([samples[i] for i in real]) if real else {}
    batch[DEFERRED] = {"positions": positions, "real": real}
    return batch


def deferred_streams(dataset: MixedDataset) -> dict[str, Any]:
    """Source name -> :class:`TorchSyntheticPairs` of the mix's deferred sources."""
    return {n: s.stream for n, s in zip(dataset.names, dataset.sources) if isinstance(s, DeferredSynthetic)}


def _train_part(b: dict[str, Any], name: str, clean_inliers: bool) -> dict[str, Any]:
    out = {k: b[k] for k in TRAIN_KEYS + ("mask", "num_matches") if k in b}
    out["source"] = [name] * int(b["x"].shape[0])
    if clean_inliers:
        out["x"] = torch.where(out["labels"].unsqueeze(-1), out["x_clean"], out["x"])
    return out


def merge_batches(parts: Sequence[tuple[Sequence[int], dict[str, Any]]]) -> dict[str, Any]:
    """One batch from collated parts ``(positions, batch)``: pair ``j`` of a part goes to place
    ``positions[j]``; per-match tensors are padded to the longest (``mask`` False on padding,
    the collate's padding values); keys missing from some part are dropped."""
    keys = set(parts[0][1])
    for _, b in parts[1:]:
        keys &= set(b)
    n = max(int(b["mask"].shape[1]) for _, b in parts)
    order = torch.tensor([p for pos, _ in parts for p in pos]).argsort()
    pad = dict(_PER_MATCH, mask=False)
    out: dict[str, Any] = {}
    for k in sorted(keys):
        vals = [b[k] for _, b in parts]
        if torch.is_tensor(vals[0]):
            if k in pad:
                vals = [
                    v
                    if v.shape[1] == n
                    else torch.cat(
                        [
                            v,
                            torch.full(
                                (v.shape[0], n - v.shape[1]) + tuple(v.shape[2:]),
                                pad[k],
                                dtype=v.dtype,
                                device=v.device,
                            ),
                        ],
                        1,
                    )
                    for v in vals
                ]
            cat = torch.cat([v.to(vals[0].device) for v in vals])
            out[k] = cat.index_select(0, order.to(cat.device))
        else:
            flat = [u for v in vals for u in v]
            out[k] = [flat[i] for i in order.tolist()]
    return out


def complete_batch(
    batch: dict[str, Any],
    streams: Mapping[str, Any],
    step: int,
    rank: int,
    world_size: int,
    device: torch.device | str,
    max_matches: int = 0,
    clean_inliers: bool = False,
) -> dict[str, Any]:
    """The full training batch: the deferred pairs of ``batch`` (see :func:`mix_collate`) made
    on ``device`` (batch ``step * world_size + rank`` of each source's stream, capped at
    ``max_matches``, stage-1 clean inliers if ``clean_inliers``) and merged with the loaded ones."""
    batch = dict(batch)
    info = batch.pop(DEFERRED)
    parts: list[tuple[Sequence[int], dict[str, Any]]] = []
    if info["real"]:
        parts.append((info["real"], batch))
    for name in sorted(info["positions"]):
        pos = info["positions"][name]
        b = streams[name].batch(len(pos), index=step * world_size + rank, device=device, max_matches=max_matches)
        parts.append((pos, _train_part(b, name, clean_inliers)))
    return parts[0][1] if len(parts) == 1 else merge_batches(parts)


def build_val_batches(conf: Mapping[str, Any]) -> list[dict[str, Any]]:
    """Validation batches (collated, in memory): every source's first ``max_pairs`` pairs, with
    the original (noisy) matches; a fixed random subset of ``max_matches`` if set."""
    d = conf["data"]
    v = d["val"]
    batches: list[dict[str, Any]] = []
    for name in sorted(v["sources"]):
        src = v["sources"][name]
        key = f"data.val.sources.{name}"
        if src["type"] == "synthetic" and src.get("generator", "numpy") == "torch":
            stream = build_source(src, d["root"], key=key).stream  # type: ignore[attr-defined]
            n = src["num_pairs"] if not v["max_pairs"] else min(src["num_pairs"], v["max_pairs"])
            for j in range(0, n, v["batch_size"]):  # on the CPU, kept in memory
                b = stream.batch(
                    min(v["batch_size"], n - j), index=j // v["batch_size"], device="cpu", max_matches=v["max_matches"]
                )
                batches.append(_train_part(b, name, False))
            continue
        if src["type"] == "hdf5":
            ds = build_source(src, d["root"], key=key)
        elif d["precompute"]:  # the same disk cache as training sources (all pairs, computed once)
            ds = build_source(
                dict(src, cache=True),
                d["root"],
                True,
                d["precompute_cache_dir"],
                conf["train"]["progress"],
                name=f"validation {name}",
                key=key,
            )
        else:
            ds = build_source(dict(src, cache=False), d["root"], key=key)
        n = len(ds) if not v["max_pairs"] else min(len(ds), v["max_pairs"])  # type: ignore[arg-type]
        samples = []
        for i in range(n):
            s = _random_cap(ds[i], v["max_matches"], np.random.default_rng([conf["seed"], 7, i]))
            s = _only(s, TRAIN_KEYS)
            s["source"] = name
            samples.append(s)
        for j in range(0, n, v["batch_size"]):
            batches.append(collate(samples[j : j + v["batch_size"]]))
    return batches
