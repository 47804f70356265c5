"""``dataset.json``: the manifest of a dataset directory.

It lists finished shards only, each with its sample count and sha256, beside the resolved
recipe, its hash, the versions that built it and the renderer. It is rewritten atomically
(temporary file, fsync, rename) under an exclusive lock after each finished shard, so readers
(a training run following a live DAgger dataset) always see a complete manifest, and several
writers never lose each other's shards. No wall-clock time is recorded, so rebuilding a
dataset gives the same manifest.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

from ..errors import UserError
from ..fileio import atomic_write_text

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
    return Path(dataset_dir) / MANIFEST


def read_manifest(dataset_dir: str | Path) -> Manifest:
    """Read and check a dataset manifest; problems are one-line user errors."""
    path = manifest_path(dataset_dir)
    if not Path(dataset_dir).is_dir():
        raise UserError("no such dataset directory", dataset_dir)
    if not path.is_file():
        raise UserError(f"no {MANIFEST}: not a dataset directory (or nothing finished yet)", dataset_dir)
    try:
        d = json.loads(path.read_text())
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


def write_manifest(dataset_dir: str | Path, manifest: Manifest) -> None:
    """Atomically replace ``dataset.json``."""
    atomic_write_text(manifest_path(dataset_dir), manifest.to_json())


@contextlib.contextmanager
def locked(dataset_dir: str | Path):
    """Exclusive lock for read-modify-write of the manifest across processes."""
    Path(dataset_dir).mkdir(parents=True, exist_ok=True)
    with open(Path(dataset_dir) / ".manifest.lock", "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def add_shard(dataset_dir: str | Path, entry: ShardEntry, new_manifest: Manifest | None = None) -> Manifest:
    """Record a finished shard (replacing an entry of the same name), under the lock."""
    with locked(dataset_dir):
        if manifest_path(dataset_dir).exists():
            m = read_manifest(dataset_dir)
        elif new_manifest is not None:
            m = new_manifest
        else:
            raise UserError("no manifest to add a shard to", dataset_dir)
        m.shards = [s for s in m.shards if s.name != entry.name] + [entry]
        m.shards.sort(key=lambda s: (s.first_index, s.name))
        write_manifest(dataset_dir, m)
        return m
