"""The shards an epoch reads: a snapshot of one or more ``dataset.json`` manifests.

A snapshot is taken at an epoch's start, in the main process, and travels to the DataLoader
workers with the dataset; so every worker of an epoch sees the same shard list however the
manifests change meanwhile (a live DAgger dataset), and the epoch's length does not depend on
the number of workers. Only shards listed in a manifest are read, and a manifest lists only
finished shards.

Splits live in each sample's record, not in the manifest, so filtering by split reads the
``/sample`` records of every shard once (zstd decompression and the CRC check, no image
decoding); the result is cached per (file, sha256) for the life of the process. For a dataset
in an object store the shard is read from the shard cache (:mod:`cnsdata.objectcache`; the
shards missing from it are downloaded 8 at a time), and the split of each sample is kept on
disk beside the cache (``aux/<sha256>.splits``, one byte a sample), so a later epoch or run
needs no shard to take its snapshot.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cnsdata.dataset.manifest import SHARD_DIR, read_manifest, shard_rel
from cnsdata.errors import ShardError, UserError
from cnsdata.fileio import atomic_write_bytes


@dataclass
class ShardRef:
    """One listed shard: ``offsets`` are the file-order positions of its samples of the split.
    ``path`` is the file of a local dataset, the object's URL (a string) in a store, whose
    ``root`` (a :class:`cnsdata.storage.StoreRoot`) then reads it; None for a local one."""

    name: str
    path: Path | str
    samples: int
    sha256: str
    offsets: np.ndarray
    root: object = None

    @property
    def rel(self) -> str:
        return shard_rel(self.name)


@dataclass
class Snapshot:
    """Per source (dataset directory, in the order given), the shards of one epoch."""

    roots: list  # cnsdata.storage roots (LocalRoot or StoreRoot)
    shards: list[list[ShardRef]]
    corrupt: dict[str, str] = field(default_factory=dict)  # shard path -> reason (skip mode)

    def sizes(self) -> np.ndarray:
        return np.array([sum(len(r.offsets) for r in refs) for refs in self.shards], dtype=np.int64)

    def describe(self) -> list[list[list]]:
        """The small, JSON-able identity of the snapshot: per source, [name, samples] pairs."""
        return [[[r.name, r.samples] for r in refs] for refs in self.shards]


_SPLIT_CACHE: dict[tuple[str, str, str], np.ndarray] = {}


def split_offsets(path: Path | str, sha256: str, samples: int, split: str | None, validate_crcs: bool,
                  store: tuple | None = None) -> np.ndarray:
    """File-order positions of the samples of ``split`` in one shard (all when ``split`` is
    None). Raises :class:`ShardError` naming the shard if it does not read, or if its sample
    count differs from the manifest's. A shard in a store, ``store = (root, rel, cache)``, is
    read through the cache (an :class:`~cnsdata.objectcache.ObjectCache`), its splits kept
    beside it."""
    if split is None:
        return np.arange(samples, dtype=np.int64)
    key = (str(path), sha256, split)
    if key not in _SPLIT_CACHE:
        splits = _read_splits(path, validate_crcs) if store is None else _store_splits(path, sha256, validate_crcs, *store)
        if len(splits) != samples:
            raise ShardError(f"holds {len(splits)} samples but the manifest lists {samples}", path)
        _SPLIT_CACHE[key] = np.array([i for i, s in enumerate(splits) if s == split], dtype=np.int64)
    return _SPLIT_CACHE[key]


def _read_splits(path: Path | str, validate_crcs: bool, file=None) -> list[str]:
    from .mcap_read import read_pairs

    found, count = read_pairs(path, None, validate_crcs, images=False, file=file)
    try:
        return [found[i][0]["split"] for i in range(count)]
    except KeyError as exc:
        raise ShardError(f"a /sample record has no {exc.args[0]!r}", path) from None


_SPLIT_CODES = {"train": "t", "val": "v", "test": "e"}


def _store_splits(url: str, sha256: str, validate_crcs: bool, root, rel: str, cache) -> list[str]:
    """The splits of a store shard's samples: from the cache's aux file when a run on this
    machine read them before, else from the shard (then written there)."""
    aux = cache.aux(f"{sha256}.splits")
    names = {c: n for n, c in _SPLIT_CODES.items()}
    try:
        return [names[c] for c in aux.read_text()]
    except (FileNotFoundError, KeyError, UnicodeDecodeError):
        pass
    with cache.open(root, rel, sha256) as f:
        splits = _read_splits(url, validate_crcs, file=f)
    if all(s in _SPLIT_CODES for s in splits):
        atomic_write_bytes(aux, "".join(_SPLIT_CODES[s] for s in splits).encode(), durable=False)
    return splits


def _fetch_missing(entries: list, root, cache, split: str | None) -> None:
    """Download, 8 at a time, the store shards that the split pass will read and that are
    neither indexed in this process nor on disk (errors are left to the pass itself)."""
    if split is None or root is None:
        return
    todo = [e for e in entries if (root.where(shard_rel(e.name)), e.sha256, split) not in _SPLIT_CACHE
            and not cache.aux(f"{e.sha256}.splits").exists()]
    if len(todo) < 2:
        return
    from concurrent.futures import ThreadPoolExecutor

    def fetch(e):
        try:
            cache.ensure(root, shard_rel(e.name), e.sha256)
        except Exception:  # noqa: BLE001 (the split pass reports it, one line, or skips the shard)
            pass

    with ThreadPoolExecutor(8) as pool:
        list(pool.map(fetch, todo))


def take_snapshot(
    roots: list,
    split: str | None,
    validate_crcs: bool = True,
    skip_corrupt: bool = False,
    only: list[list[list]] | None = None,
    cache=None,
) -> Snapshot:
    """Read the manifests now. ``roots``: dataset locations (paths, URLs or roots of
    :func:`cnsdata.storage.open_root`). ``only`` (a :meth:`Snapshot.describe` from a
    checkpoint) restricts each source to exactly those shards, in that order, to rebuild an
    epoch. ``cache``: the :class:`~cnsdata.objectcache.ObjectCache` of store shards."""
    from cnsdata.storage import open_root

    roots = [open_root(r) for r in roots]
    if cache is None and not all(r.is_local for r in roots):
        from cnsdata.objectcache import ObjectCache

        cache = ObjectCache()
    shards, corrupt = [], {}
    manifests: dict[str, object] = {}  # a location listed twice is read once (one store request)
    for s, root in enumerate(roots):
        if root.url not in manifests:
            manifests[root.url] = read_manifest(root)
        manifest = manifests[root.url]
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
        store = None if root.is_local else root
        _fetch_missing(entries, store, cache, split)
        refs = []
        for e in entries:
            path = root.path / SHARD_DIR / e.name if root.is_local else root.where(shard_rel(e.name))
            try:
                offsets = split_offsets(path, e.sha256, e.samples, split, validate_crcs,
                                        None if store is None else (store, shard_rel(e.name), cache))
            except ShardError as exc:
                if not skip_corrupt:
                    raise
                corrupt[str(path)] = str(exc)
                offsets = np.zeros(0, dtype=np.int64)
            refs.append(ShardRef(e.name, path, e.samples, e.sha256, offsets, store))
        shards.append(refs)
    return Snapshot(roots, shards, corrupt)
