"""Weighted mix of data sources with a deterministic schedule.

The training stream is indexed by the *global sample number* ``k = 0, 1, 2, ...`` (global batch
``b`` holds ``k = b * B ... (b + 1) * B - 1``). Which source and which item of it sample ``k``
is, is a pure function of ``(seed, k)`` (:class:`MixSchedule`), so

- a resumed run continues with exactly the samples an uninterrupted run would have seen (the
  data position is just the step number);
- DDP ranks take disjoint, contiguous shards of every global batch (:class:`MixBatchSampler`)
  and together see the same samples as one process with the same global batch;
- the samples do not depend on the number of DataLoader workers.

How: samples are assigned to sources in chunks of :data:`CHUNK` global samples; chunk ``c``'s
source choices are drawn (with probabilities proportional to the weights) from a NumPy
generator seeded with ``(seed, c)``. The ``j``-th sample drawn from source ``s`` is item
``perm_{s,e}[j mod n_s]`` with ``e = j // n_s`` and ``perm_{s,e}`` a permutation of the
source's ``n_s`` items seeded with ``(seed, s, e)``: every item of a source is seen once per
pass over it ("epoch" of that source), in an order that changes with each pass.

Per-sample randomness (augmentation, match subsets) must come from :meth:`MixSchedule.rng`
``(k)``, a generator seeded with ``(seed, k)`` alone, for the same reasons.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import numpy as np
from torch.utils.data import Dataset, Sampler

CHUNK = 4096  # global samples per chunk of source choices
_RNG_SOURCE, _RNG_PERM, _RNG_SAMPLE = 0, 1, 2  # stream tags mixed into the seeds


class MixSchedule:
    """Deterministic map from the global sample number ``k`` to ``(source, item)``.

    Args:
        sizes: number of items of each source (each >= 1).
        weights: relative share of each source (>= 0, not all 0); a source of weight 0 is never
            drawn.
        seed: non-negative integer.
    """

    def __init__(self, sizes: Sequence[int], weights: Sequence[float], seed: int = 0) -> None:
        if len(sizes) == 0 or len(sizes) != len(weights):
            raise ValueError(
                f"MixSchedule: need one weight per source, got {len(sizes)} sizes and {len(weights)} weights"
            )
        sizes = [int(n) for n in sizes]
        w = np.asarray(weights, dtype=np.float64)
        if any(n < 1 for n, wi in zip(sizes, w) if wi > 0):
            raise ValueError(f"MixSchedule: every source with a positive weight needs items, got sizes {sizes}")
        if not np.isfinite(w).all() or (w < 0).any() or w.sum() <= 0:
            raise ValueError(f"MixSchedule: weights must be finite, >= 0 and not all 0, got {list(weights)}")
        if isinstance(seed, bool) or int(seed) != seed or seed < 0:
            raise ValueError(f"MixSchedule: seed must be a non-negative integer, got {seed!r}")
        self.sizes, self.probs, self.seed = sizes, w / w.sum(), int(seed)
        self._chunks: OrderedDict[int, tuple[np.ndarray, np.ndarray]] = OrderedDict()  # recent chunks:
        # (source of each sample, its ordinal among that source's draws)
        self._counts = [np.zeros(len(sizes), dtype=np.int64)]  # draws per source before chunk c
        self._perms: OrderedDict[tuple[int, int], np.ndarray] = OrderedDict()

    def _choices(self, c: int) -> np.ndarray:
        rng = np.random.default_rng([self.seed, _RNG_SOURCE, c])
        return rng.choice(len(self.sizes), size=CHUNK, p=self.probs)

    def _chunk(self, c: int) -> tuple[np.ndarray, np.ndarray]:
        if c in self._chunks:
            self._chunks.move_to_end(c)
            return self._chunks[c]
        while len(self._counts) <= c:  # per-source counts of the chunks before c (cheap)
            i = len(self._counts) - 1
            self._counts.append(self._counts[i] + np.bincount(self._choices(i), minlength=len(self.sizes)))
        src = self._choices(c)
        ordinal = np.empty(CHUNK, dtype=np.int64)
        for s in range(len(self.sizes)):
            sel = src == s
            ordinal[sel] = self._counts[c][s] + np.arange(int(sel.sum()))
        self._chunks[c] = (src, ordinal)
        if len(self._chunks) > 4:
            self._chunks.popitem(last=False)
        return src, ordinal

    def _perm(self, s: int, e: int) -> np.ndarray:
        key = (s, e)
        if key not in self._perms:
            self._perms[key] = np.random.default_rng([self.seed, _RNG_PERM, s, e]).permutation(self.sizes[s])
            if len(self._perms) > 2 * len(self.sizes) + 2:
                self._perms.popitem(last=False)
        return self._perms[key]

    def locate(self, k: int) -> tuple[int, int]:
        """``(source, item)`` of global sample ``k`` (>= 0)."""
        if isinstance(k, bool) or int(k) != k or k < 0:
            raise ValueError(f"MixSchedule.locate: k must be a non-negative integer, got {k!r}")
        k = int(k)
        src, ordinal = self._chunk(k // CHUNK)
        s, j = int(src[k % CHUNK]), int(ordinal[k % CHUNK])
        n = self.sizes[s]
        return s, int(self._perm(s, j // n)[j % n])

    def rng(self, k: int) -> np.random.Generator:
        """The generator for sample ``k``'s own randomness (seeded with ``(seed, k)`` alone)."""
        return np.random.default_rng([self.seed, _RNG_SAMPLE, int(k)])


class MixedDataset(Dataset):
    """Map-style dataset over global sample numbers: item ``k`` is sample ``k`` of the mix.

    Args:
        sources: the datasets (items are sample dicts).
        weights: relative share of each source.
        seed: schedule seed.
        transform: optional ``transform(sample, rng) -> sample`` applied to each sample with
            :meth:`MixSchedule.rng` ``(k)`` (augmentation, match subsets, stage-1 inputs).
        names: optional source names, stored in each sample as ``source``.
        length: ``len()`` of the dataset (the stream is unbounded; a sampler picks the ks).
    """

    def __init__(
        self,
        sources: Sequence[Dataset],
        weights: Sequence[float],
        seed: int = 0,
        transform: Callable[[dict[str, Any], np.random.Generator], dict[str, Any]] | None = None,
        names: Sequence[str] | None = None,
        length: int = 2**62,
    ) -> None:
        self.sources = list(sources)
        self.schedule = MixSchedule([len(s) for s in self.sources], weights, seed)
        self.transform = transform
        self.names = list(names) if names is not None else [str(i) for i in range(len(self.sources))]
        if len(self.names) != len(self.sources):
            raise ValueError("MixedDataset: need one name per source")
        self.length = int(length)

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, k: int) -> dict[str, Any]:
        s, i = self.schedule.locate(k)
        sample = dict(self.sources[s][i])
        sample["source"] = self.names[s]
        if self.transform is not None:
            sample = self.transform(sample, self.schedule.rng(k))
        return sample


class MixBatchSampler(Sampler[list[int]]):
    """This rank's share of global batches ``start_step ... num_steps - 1``.

    Global batch ``b`` is samples ``b * batch_size ... (b + 1) * batch_size - 1``; rank ``r`` of
    ``world_size`` takes the contiguous shard ``[b * B + r * B / W, b * B + (r + 1) * B / W)``.

    Args:
        batch_size: the *global* batch size (divisible by ``world_size``).
        num_steps: total number of global batches.
        start_step: first batch to yield (a resumed run's step).
        rank, world_size: DDP rank and number of processes.
    """

    def __init__(
        self, batch_size: int, num_steps: int, start_step: int = 0, rank: int = 0, world_size: int = 1
    ) -> None:
        if batch_size < 1 or world_size < 1 or batch_size % world_size:
            raise ValueError(
                f"MixBatchSampler: the global batch size ({batch_size}) must be a positive "
                f"multiple of the number of processes ({world_size})"
            )
        if not 0 <= rank < world_size:
            raise ValueError(f"MixBatchSampler: rank {rank} not in [0, {world_size})")
        if not 0 <= start_step <= num_steps:
            raise ValueError(f"MixBatchSampler: start_step {start_step} not in [0, {num_steps}]")
        self.batch_size, self.num_steps, self.start_step = int(batch_size), int(num_steps), int(start_step)
        self.rank, self.world_size = int(rank), int(world_size)

    def __len__(self) -> int:
        return self.num_steps - self.start_step

    def __iter__(self) -> Iterator[list[int]]:
        per = self.batch_size // self.world_size
        for b in range(self.start_step, self.num_steps):
            first = b * self.batch_size + self.rank * per
            yield list(range(first, first + per))
