"""``dataset.json``: the manifest of a dataset directory.

It lists finished shards only, each with its sample count and sha256, beside the resolved
recipe, its hash, the versions that built it and the renderer. It is rewritten atomically
(temporary file, fsync, rename) under an exclusive lock after each finished shard, so readers
(a training run following a live DAgger dataset) always see a complete manifest, and several
writers never lose each other's shards. No wall-clock time is recorded, so rebuilding a
dataset gives the same manifest.

A dataset may also live under a prefix of an object store (``s3://bucket/prefix``): there the
manifest is replaced by compare-and-swap instead of under a lock, and shards are uploaded
whole before they are listed (:mod:`cnsdata.storage`); every function here takes a path, a
URL or a root (:func:`cnsdata.storage.open_root`).
"""

from __future__ import annotations

import copy
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

from ..errors import UserError
from ..storage import open_root

FORMAT = "cnsv2-dataset"
FORMAT_VERSION = 1
MANIFEST = "dataset.json"
SHARD_DIR = "shards"


@dataclass
class ShardEntry:
    name: str  # file name under shards/
    samples: int
    sha256: str
    first_index: int  # dataset index of the shard's first sample
    extra: dict = field(default_factory=dict)  # e.g. DAgger: checkpoint step, collector worker


@dataclass
class Manifest:
    kind: str  # "offline" or "dagger"
    recipe: dict
    recipe_hash: str
    versions: dict
    git_revision: str
    renderer: str
    shards: list[ShardEntry] = field(default_factory=list)
    planned_shards: int | None = None
    format: str = FORMAT
    format_version: int = FORMAT_VERSION

    @property
    def num_samples(self) -> int:
        return sum(s.samples for s in self.shards)

    @property
    def complete(self) -> bool:
        return self.planned_shards is not None and len(self.shards) >= self.planned_shards

    def shard(self, name: str) -> ShardEntry | None:
        return next((s for s in self.shards if s.name == name), None)

    def to_json(self) -> str:
        d = asdict(self)
        d["num_samples"] = self.num_samples
        d["complete"] = self.complete
        return json.dumps(d, indent=1, sort_keys=True) + "\n"


def manifest_path(dataset_dir: str | Path) -> Path:
    """The manifest's path in a local dataset folder."""
    return Path(dataset_dir) / MANIFEST


LOCK = ".manifest.lock"
"""The lock file of a local dataset's read-modify-writes (a store uses compare-and-swap)."""


def shard_rel(name: str) -> str:
    """A shard's path relative to the dataset root."""
    return f"{SHARD_DIR}/{name}"


def read_manifest(dataset_dir) -> Manifest:
    """Read and check a dataset manifest; problems are one-line user errors."""
    root = open_root(dataset_dir)
    if root.is_local:
        path = root.path / MANIFEST
        if not root.path.is_dir():
            raise UserError("no such dataset directory", dataset_dir)
        if not path.is_file():
            raise UserError(f"no {MANIFEST}: not a dataset directory (or nothing finished yet)", dataset_dir)
        return parse_manifest(path.read_text(), path)
    try:
        data = root.read_bytes(MANIFEST)
    except FileNotFoundError:
        raise UserError(f"no {MANIFEST}: not a dataset (or nothing finished yet)", root) from None
    return parse_manifest(data.decode("utf-8", errors="replace"), root.where(MANIFEST))


def parse_manifest(text: str, path) -> Manifest:
    """A manifest from its JSON text (``path`` names it in errors)."""
    try:
        d = json.loads(text)
    except json.JSONDecodeError as exc:
        raise UserError(f"manifest is not valid JSON ({exc})", path) from None
    if not isinstance(d, dict) or d.get("format") != FORMAT:
        raise UserError(f"not a {FORMAT} manifest", path)
    if d.get("format_version") != FORMAT_VERSION:
        raise UserError(f"manifest format version {d.get('format_version')} is not {FORMAT_VERSION}", path)
    try:
        shards = [ShardEntry(**s) for s in d["shards"]]
        return Manifest(
            kind=d["kind"],
            recipe=d["recipe"],
            recipe_hash=d["recipe_hash"],
            versions=d["versions"],
            git_revision=d["git_revision"],
            renderer=d["renderer"],
            shards=shards,
            planned_shards=d.get("planned_shards"),
        )
    except (KeyError, TypeError) as exc:
        raise UserError(f"manifest is missing or has malformed fields ({exc})", path) from None


def write_manifest(dataset_dir, manifest: Manifest) -> None:
    """Atomically replace ``dataset.json`` (a local folder: temporary file, fsync, rename;
    a store: one whole object)."""
    open_root(dataset_dir).write_bytes(MANIFEST, manifest.to_json().encode("utf-8"))


def create_manifest(dataset_dir, manifest: Manifest) -> Manifest:
    """Write ``manifest`` unless the dataset has one (under the lock, or by a conditional
    create); returns the one it holds afterwards."""
    root = open_root(dataset_dir)
    out = root.update(MANIFEST, lambda old: manifest.to_json().encode("utf-8") if old is None else None, LOCK)
    return parse_manifest(out.decode("utf-8"), root.where(MANIFEST))


def locked(dataset_dir: str | Path):
    """Exclusive lock for read-modify-write of a local dataset's manifest across processes."""
    return open_root(dataset_dir).locked(LOCK)


def add_shard(dataset_dir, entry: ShardEntry, new_manifest: Manifest | None = None) -> Manifest:
    """Record a finished shard (replacing an entry of the same name): under the lock in a
    folder, by compare-and-swap in a store (applied again if another writer came first)."""
    root = open_root(dataset_dir)
    where = root.where(MANIFEST)

    def change(old: bytes | None) -> bytes:
        if old is not None:
            m = parse_manifest(old.decode("utf-8", errors="replace"), where)
        elif new_manifest is not None:
            m = copy.deepcopy(new_manifest)
        else:
            raise UserError("no manifest to add a shard to", dataset_dir)
        m.shards = [s for s in m.shards if s.name != entry.name] + [entry]
        m.shards.sort(key=lambda s: (s.first_index, s.name))
        return m.to_json().encode("utf-8")

    return parse_manifest(root.update(MANIFEST, change, LOCK).decode("utf-8"), where)


def shard_file(dataset_dir, entry: ShardEntry, cache=None) -> Path:
    """A local file holding the bytes of a listed shard: the file itself in a folder; in a
    store, a copy in the shard cache (:class:`cnsdata.objectcache.ObjectCache`, downloaded if
    need be and checked against the entry's sha256)."""
    root = open_root(dataset_dir)
    if root.is_local:
        return root.path / SHARD_DIR / entry.name
    from ..objectcache import ObjectCache

    return (cache or ObjectCache()).ensure(root, shard_rel(entry.name), entry.sha256)
