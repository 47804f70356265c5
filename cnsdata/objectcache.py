"""A bounded local cache of objects read from a store (shards), shared by the processes of a machine.

Readers of a dataset in an object store (the training loader and its workers, ``inspect``,
``validate --deep``, ``export-usd``) read a shard from a local copy: :meth:`ObjectCache.open`
downloads it once (:meth:`cnsdata.storage.StoreRoot.fetch`, whole or in ranged requests,
with retries), checks that its bytes hash to the sha256 the manifest lists, and keeps it
under that name. An entry is therefore valid by construction: it holds exactly the bytes
the manifest names, whichever dataset or URL they came from, and never needs revalidating.

- Layout: ``DIR/objects/<sha256>`` (entries), ``DIR/tmp/`` (downloads under way, renamed
  into place when complete and checked), ``DIR/locks/<sha256>`` (one process downloads an
  entry while the others wait for it), ``DIR/aux/`` (small derived files, e.g. the loader's
  per-shard split index; not counted, not evicted).
- Size: at most ``max_bytes`` of entries (``$CNSDATA_SHARD_CACHE_GB``, default 10 GiB);
  after each download the least recently used entries (by modification time, which every
  use refreshes) are deleted until the rest fit. An entry that a reader has open stays
  readable after its deletion (POSIX), so eviction never breaks a read in progress; it costs
  a second download if the entry is wanted again. Give the cache room for the shards a
  reader holds at once (the loader: two windows of ``window_shards``) or it downloads
  shards again within an epoch.
- Default folder: ``$CNSDATA_CACHE/shards`` (:func:`cnsdata.fileio.cache_dir`).
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import re
import tempfile
from pathlib import Path
from typing import BinaryIO

from .errors import ShardError
from .fileio import cache_dir

CACHE_GB_ENV = "CNSDATA_SHARD_CACHE_GB"
DEFAULT_GB = 10.0
_SHA = re.compile(r"^[0-9a-f]{64}$")


def default_max_bytes() -> int:
    try:
        gb = float(os.environ.get(CACHE_GB_ENV, DEFAULT_GB))
    except ValueError:
        gb = DEFAULT_GB
    return int(gb * (1 << 30))


class ObjectCache:
    """Verified local copies of store objects, named by their sha256 (see the module)."""

    def __init__(self, directory: str | Path | None = None, max_bytes: int | None = None):
        self.dir = Path(directory) if directory is not None else cache_dir() / "shards"
        self.max_bytes = default_max_bytes() if max_bytes is None else int(max_bytes)
        self.downloads = 0  # objects this instance downloaded (a warm cache: none)

    def __getstate__(self):
        return {"dir": self.dir, "max_bytes": self.max_bytes}

    def __setstate__(self, state):
        self.__init__(state["dir"], state["max_bytes"])

    def entry(self, sha256: str) -> Path:
        if not _SHA.match(sha256):
            raise ValueError(f"not a sha256: {sha256!r}")
        return self.dir / "objects" / sha256

    def aux(self, name: str) -> Path:
        """A small derived file (kept across evictions): ``DIR/aux/<name>``."""
        return self.dir / "aux" / name

    def ensure(self, root, rel: str, sha256: str) -> Path:
        """The entry of ``sha256``, downloaded from ``root``/``rel`` if absent (one process at
        a time per entry); its use time refreshed. The path may be evicted later: readers use
        :meth:`open`."""
        path = self.entry(sha256)
        if self._touch(path):
            return path
        with self._lock(sha256):
            if self._touch(path):  # another process fetched it while we waited
                return path
            tmp_dir = self.dir / "tmp"
            for d in (tmp_dir, path.parent):
                d.mkdir(parents=True, exist_ok=True)
            fd, name = tempfile.mkstemp(prefix=f"{sha256[:16]}.", dir=tmp_dir)
            os.close(fd)
            try:
                try:
                    root.fetch(rel, Path(name), sha256)
                except FileNotFoundError:
                    raise ShardError("the object is missing (listed in the manifest, not in the store)",
                                     root.where(rel)) from None
                os.replace(name, path)
            finally:
                Path(name).unlink(missing_ok=True)
            self.downloads += 1
        self._evict(keep=path)
        return path

    def open(self, root, rel: str, sha256: str) -> BinaryIO:
        """An open binary file of the verified bytes of ``root``/``rel`` (downloaded if need
        be); stays readable whatever is evicted meanwhile."""
        for _ in range(3):
            path = self.ensure(root, rel, sha256)
            try:
                return open(path, "rb")
            except FileNotFoundError:  # evicted between ensure and open by another process
                continue
        return open(self.ensure(root, rel, sha256), "rb")

    def size(self) -> int:
        """Bytes of entries held now."""
        d = self.dir / "objects"
        return sum(p.stat().st_size for p in d.iterdir()) if d.is_dir() else 0

    # ------------------------------------------------------------------ internals

    @staticmethod
    def _touch(path: Path) -> bool:
        try:
            os.utime(path)
            return True
        except FileNotFoundError:
            return False

    @contextlib.contextmanager
    def _lock(self, name: str):
        d = self.dir / "locks"
        d.mkdir(parents=True, exist_ok=True)
        with open(d / name, "a") as f:
            fcntl.flock(f, fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(f, fcntl.LOCK_UN)

    def _evict(self, keep: Path) -> None:
        """Delete the least recently used entries (never ``keep``) until the rest fit."""
        d = self.dir / "objects"
        with self._lock(".evict"):
            entries = []
            for p in d.iterdir():
                try:
                    st = p.stat()
                except FileNotFoundError:
                    continue
                entries.append((st.st_mtime_ns, st.st_size, p))
            total = sum(size for _t, size, _p in entries)
            for _t, size, p in sorted(entries):
                if total <= self.max_bytes:
                    break
                if p == keep:
                    continue
                p.unlink(missing_ok=True)
                (self.dir / "locks" / p.name).unlink(missing_ok=True)
                total -= size
