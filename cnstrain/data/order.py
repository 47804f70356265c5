"""The order of an epoch: a pure function of (seed, epoch, shard snapshot).

An epoch is a fixed global sequence of samples, each named by (unit, file offset), where a
*unit* is one occurrence of one shard in the epoch. It is built in three steps:

1. quotas: how many samples each source (dataset directory) contributes, from the weights;
2. units: per source, every shard once per full pass, plus whole shards of one more
   permuted pass (the last one cut short) for the remainder; then all units of all sources
   are permuted together (the shard permutation);
3. windows: consecutive groups of ``window_shards`` units; the samples of a window are
   permuted together (a bounded shuffle buffer: a reader holds one or two windows and reads
   each shard of a window sequentially, once).

Nothing here depends on the number of ranks or workers: the loader cuts this one sequence
into per-rank and per-worker pieces (:func:`slot_positions`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterator

import numpy as np

PURPOSE_UNITS = 101
PURPOSE_WINDOW = 102


@dataclass(frozen=True)
class Unit:
    """One occurrence of one shard in an epoch.

    ``offsets`` are the positions, in file order, of the samples this occurrence contributes
    (sorted, int64); ``occurrence`` counts full passes over the source before this one, so a
    sample repeated by oversampling is told apart (its augmentation differs).
    """

    source: int
    shard: int
    occurrence: int
    offsets: np.ndarray


def apportion(total: int, weights: np.ndarray) -> np.ndarray:
    """Split ``total`` into integers proportional to ``weights`` (largest remainder; ties go
    to the lower index), summing exactly to ``total``."""
    w = np.asarray(weights, dtype=np.float64)
    if total == 0 or w.sum() <= 0:
        return np.zeros(len(w), dtype=np.int64)
    exact = total * w / w.sum()
    base = np.floor(exact).astype(np.int64)
    rest = total - int(base.sum())
    order = np.argsort(-(exact - base), kind="stable")
    base[order[:rest]] += 1
    return base


def _rng(seed: int, *key: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=tuple(int(k) for k in key)))


class EpochPlan:
    """The global sample sequence of one epoch.

    ``sources[s]`` is the list of per-shard offset arrays of source s (the samples of the
    requested split, in file order). ``quotas[s]`` is how many samples source s contributes.
    With ``shuffle`` false, units keep manifest order and windows are not permuted.
    """

    def __init__(
        self,
        sources: list[list[np.ndarray]],
        quotas: np.ndarray,
        seed: int,
        epoch: int,
        window_shards: int,
        shuffle: bool = True,
    ):
        self.seed, self.epoch, self.shuffle = int(seed), int(epoch), bool(shuffle)
        units: list[Unit] = []
        for s, shards in enumerate(sources):
            units += _source_units(s, shards, int(quotas[s]), _rng(seed, PURPOSE_UNITS, epoch, s) if shuffle else None)
        if shuffle:
            perm = _rng(seed, PURPOSE_UNITS, epoch, len(sources)).permutation(len(units))
            units = [units[i] for i in perm]
        self.units = units
        counts = np.array([len(u.offsets) for u in units], dtype=np.int64)
        self.window_units = [list(range(a, min(a + window_shards, len(units)))) for a in range(0, len(units), window_shards)]
        sizes = np.array([counts[w].sum() for w in self.window_units], dtype=np.int64)
        self.window_starts = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
        self._cache: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def __len__(self) -> int:
        return int(self.window_starts[-1])

    @property
    def num_windows(self) -> int:
        return len(self.window_units)

    def window_of(self, positions: np.ndarray) -> np.ndarray:
        """Window index of each global position."""
        return np.searchsorted(self.window_starts, positions, side="right") - 1

    def window(self, w: int) -> tuple[np.ndarray, np.ndarray]:
        """(unit index, file offset) of every sample of window w, in epoch order: [n], [n]."""
        if w not in self._cache:
            us = self.window_units[w]
            unit = np.concatenate([np.full(len(self.units[u].offsets), u, dtype=np.int64) for u in us])
            off = np.concatenate([self.units[u].offsets for u in us]).astype(np.int64)
            if self.shuffle:
                perm = _rng(self.seed, PURPOSE_WINDOW, self.epoch, w).permutation(len(unit))
                unit, off = unit[perm], off[perm]
            if len(self._cache) >= 4:  # readers move forward: keep the few latest windows
                self._cache.pop(next(iter(self._cache)))
            self._cache[w] = (unit, off)
        return self._cache[w]

    def locate(self, positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(unit index, file offset) of each global position: [n], [n]."""
        positions = np.asarray(positions, dtype=np.int64)
        units = np.empty(len(positions), dtype=np.int64)
        offs = np.empty(len(positions), dtype=np.int64)
        wins = self.window_of(positions)
        for w in np.unique(wins):
            m = wins == w
            unit, off = self.window(int(w))
            local = positions[m] - self.window_starts[w]
            units[m], offs[m] = unit[local], off[local]
        return units, offs


def _source_units(s: int, shards: list[np.ndarray], quota: int, rng: np.random.Generator | None) -> list[Unit]:
    size = sum(len(o) for o in shards)
    if quota == 0 or size == 0:
        return []
    units = []
    full, rest = divmod(quota, size)
    for q in range(full + (1 if rest else 0)):
        order = rng.permutation(len(shards)) if rng is not None else np.arange(len(shards))
        need = size if q < full else rest
        for k in order:
            if need <= 0:
                break
            offs = shards[k]
            if len(offs) == 0:
                continue
            if len(offs) > need:  # the last shard of a partial pass: a subset of its samples
                pick = rng.choice(len(offs), need, replace=False) if rng is not None else np.arange(need)
                offs = offs[np.sort(pick)]
            units.append(Unit(s, int(k), q, offs))
            need -= len(offs)
    return units


def rank_length(epoch_length: int, world_size: int) -> int:
    """Samples per rank: the global tail of ``epoch_length % world_size`` samples is dropped
    so every rank gets the same count (and so the same number of batches)."""
    return epoch_length // world_size


def epoch_end(length: int, batch_size: int, drop_last: bool) -> int:
    """The local position at which a rank's epoch ends."""
    return (length // batch_size) * batch_size if drop_last else length


def slot_blocks(start: int, end: int, batch_size: int, worker: int, num_workers: int) -> Iterator[tuple[int, int]]:
    """The batches of one DataLoader worker, as local [begin, end) ranges, in order.

    Local positions are cut into blocks ``[k B, (k + 1) B)`` aligned at 0 (clipped to
    ``[start, end)``); block k goes to worker ``(k - start // B) % num_workers``. The
    DataLoader asks workers for batches round-robin, so the main process receives the blocks
    in order: the same sequence of batches for any number of workers.
    """
    for k in range(start // batch_size + worker, -(-end // batch_size), num_workers):
        yield max(k * batch_size, start), min((k + 1) * batch_size, end)


def num_blocks(start: int, end: int, batch_size: int) -> int:
    """Batches left between local positions ``start`` and ``end``."""
    return max(0, -(-end // batch_size) - start // batch_size) if start < end else 0


def slot_positions(lo: int, hi: int, start: int, end: int, batch_size: int, worker: int, num_workers: int, rank: int, world_size: int) -> np.ndarray:
    """The global positions in ``[lo, hi)`` (one window, say) that belong to this rank and
    worker, in increasing order: the inverse of :func:`slot_blocks` + :func:`local_to_global`,
    computed without listing the whole epoch."""
    l0 = max(start, -(-(lo - rank) // world_size))
    l1 = min(end, -(-(hi - rank) // world_size))
    local = np.arange(l0, max(l0, l1), dtype=np.int64)
    mine = (local // batch_size - start // batch_size) % num_workers == worker
    return local_to_global(local[mine], rank, world_size)


def local_to_global(local: np.ndarray, rank: int, world_size: int) -> np.ndarray:
    """Rank r owns global positions r, r + R, r + 2R, ...: local l is global ``l R + r``."""
    return np.asarray(local, dtype=np.int64) * world_size + rank
