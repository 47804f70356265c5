"""The shards an epoch reads: a snapshot of one or more ``dataset.json`` manifests.

A snapshot is taken at an epoch's start, in the main process, and travels to the DataLoader
workers with the dataset; so every worker of an epoch sees the same shard list however the
manifests change meanwhile (a live DAgger dataset), and the epoch's length does not depend on
the number of workers. Only shards listed in a manifest are read, and a manifest lists only
finished shards.

Splits live in each sample's record, not in the manifest, so filtering by split reads the
``/sample`` records of every shard once (zstd decompression and the CRC check, no image
decoding); the result is cached per (file, sha256) for the life of the process.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cnsdata.dataset.manifest import SHARD_DIR, read_manifest
from cnsdata.errors import ShardError, UserError


@dataclass
class ShardRef:
    """One listed shard: ``offsets`` are the file-order positions of its samples of the split."""

    name: str
    path: Path
    samples: int
    sha256: str
    offsets: np.ndarray


@dataclass
class Snapshot:
    """Per source (dataset directory, in the order given), the shards of one epoch."""

    roots: list[Path]
    shards: list[list[ShardRef]]
    corrupt: dict[str, str] = field(default_factory=dict)  # shard path -> reason (skip mode)

    def sizes(self) -> np.ndarray:
        return np.array([sum(len(r.offsets) for r in refs) for refs in self.shards], dtype=np.int64)

    def describe(self) -> list[list[list]]:
        """The small, JSON-able identity of the snapshot: per source, [name, samples] pairs."""
        return [[[r.name, r.samples] for r in refs] for refs in self.shards]


_SPLIT_CACHE: dict[tuple[str, str, str], np.ndarray] = {}


def split_offsets(path: Path, sha256: str, samples: int, split: str | None, validate_crcs: bool) -> np.ndarray:
    """File-order positions of the samples of ``split`` in one shard (all when ``split`` is
    None). Raises :class:`ShardError` naming the shard if it does not read, or if its sample
    count differs from the manifest's."""
    if split is None:
        return np.arange(samples, dtype=np.int64)
    key = (str(path), sha256, split)
    if key not in _SPLIT_CACHE:
        splits = _read_splits(path, validate_crcs)
        if len(splits) != samples:
            raise ShardError(f"holds {len(splits)} samples but the manifest lists {samples}", path)
        _SPLIT_CACHE[key] = np.array([i for i, s in enumerate(splits) if s == split], dtype=np.int64)
    return _SPLIT_CACHE[key]


def _read_splits(path: Path, validate_crcs: bool) -> list[str]:
    from .mcap_read import read_pairs

    found, count = read_pairs(path, None, validate_crcs, images=False)
    try:
        return [found[i][0]["split"] for i in range(count)]
    except KeyError as exc:
        raise ShardError(f"a /sample record has no {exc.args[0]!r}", path) from None


def take_snapshot(
    roots: list[Path],
    split: str | None,
    validate_crcs: bool = True,
    skip_corrupt: bool = False,
    only: list[list[list]] | None = None,
) -> Snapshot:
    """Read the manifests now. ``only`` (a :meth:`Snapshot.describe` from a checkpoint)
    restricts each source to exactly those shards, in that order, to rebuild an epoch."""
    shards, corrupt = [], {}
    for s, root in enumerate(roots):
        manifest = read_manifest(root)
        listed = {e.name: e for e in manifest.shards}
        if only is None:
            entries = list(manifest.shards)
        else:
            entries = []
            for name, samples in only[s]:
                e = listed.get(name)
                if e is None:
                    raise UserError(f"shard {name} of the checkpointed epoch is no longer listed", root)
                if e.samples != samples:
                    raise UserError(f"shard {name} now lists {e.samples} samples, the checkpoint {samples}", root)
                entries.append(e)
        refs = []
        for e in entries:
            path = Path(root) / SHARD_DIR / e.name
            try:
                offsets = split_offsets(path, e.sha256, e.samples, split, validate_crcs)
            except ShardError as exc:
                if not skip_corrupt:
                    raise
                corrupt[str(path)] = str(exc)
                offsets = np.zeros(0, dtype=np.int64)
            refs.append(ShardRef(e.name, path, e.samples, e.sha256, offsets))
        shards.append(refs)
    return Snapshot([Path(r) for r in roots], shards, corrupt)
