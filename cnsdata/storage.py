"""Where a dataset lives: a local folder or a prefix of an object store, behind one interface.

A *location* is a local path (``data/tiny``) or a URL (``s3://bucket/prefix``, or any other
protocol fsspec serves: ``gs://``, ``az://``, ...). :func:`open_root` makes it a
:class:`LocalRoot` or a :class:`StoreRoot`, and every command that reads or writes a dataset
(generate, validate, inspect, export-usd, dagger, the training loader) goes through them with
paths relative to the root (``dataset.json``, ``shards/shard-00000.mcap``).

A local root keeps what a folder gives: temporary file, fsync, rename, and ``flock`` around a
read-modify-write. An object store has no rename and no lock, so a :class:`StoreRoot` does:

- **whole objects.** An object is uploaded in one request once its bytes are complete
  (a shard is written to an unnamed local temporary file first); the store makes it visible
  all at once, so a reader finds the whole object or none (also past 100 MB, where the upload
  is multipart: the object exists only once the upload completes);
- **compare-and-swap** for the manifest (:meth:`StoreRoot.update`): the new version is put
  with ``If-Match`` on the ETag that was read (``If-None-Match: *`` when creating it) and, when
  another writer got there first, read and applied again. This needs S3's conditional writes
  (AWS since 2024, SeaweedFS, MinIO); other protocols get a plain overwrite, so there one
  writer at a time must own a dataset.

Credentials and endpoint come the client's standard way (for S3: ``AWS_ACCESS_KEY_ID`` /
``AWS_SECRET_ACCESS_KEY``, ``AWS_PROFILE``, ``~/.aws/config`` and ``credentials``,
``AWS_ENDPOINT_URL``), plus *storage options* given explicitly: ``--storage-option KEY=VALUE``
on the command line, ``data.storage_options`` in a training recipe
(:func:`parse_storage_options`), handed to ``fsspec.filesystem(protocol, **options)``.

Transient failures (connection refused or dropped, time-outs, HTTP 5xx, 429) are retried with
exponential back-off, up to ``$CNSDATA_STORE_RETRY_S`` seconds (default 60) once the store has
answered this process (or the process that handed the root over) at least once, and up to
``$CNSDATA_STORE_CONNECT_S`` (default 5) before that, so that a wrong endpoint fails fast. Every
other failure is a :class:`~cnsdata.errors.UserError` of one line naming the URL: a missing
bucket, a refused key, an endpoint that never answers. fsspec and its drivers are imported only
when a URL is used; without them a URL is one line naming the extra to install.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import fcntl
import hashlib
import os
import re
import time
from pathlib import Path
from typing import BinaryIO, Callable, Iterable, Union

from .errors import ShardError, UserError
from .fileio import atomic_write_bytes, name_failed_write

STORE_EXTRA = "pip install 'cnsv2-pipeline[store]'"
"""What a URL needs installed (fsspec and s3fs)."""
RETRY_S_ENV, CONNECT_S_ENV = "CNSDATA_STORE_RETRY_S", "CNSDATA_STORE_CONNECT_S"
PART_BYTES = 8 << 20
"""Objects larger than this are downloaded in ranged requests of this size, 4 at a time."""

_URL = re.compile(r"^([A-Za-z][A-Za-z0-9+.-]*)://")
_retried = 0  # transient failures retried by this process (see retries())


def is_url(location) -> bool:
    """True for an object-store URL (``s3://...``); ``file://`` and plain paths are local.
    Only strings can be URLs: a ``pathlib.Path`` has already folded the ``//``."""
    m = _URL.match(location) if isinstance(location, str) else None
    return bool(m) and m.group(1).lower() != "file"


def retries() -> int:
    """How many transient store failures this process has retried so far."""
    return _retried


def parse_storage_options(items: Iterable[str], source=None) -> dict:
    """``["endpoint_url=http://host:8333", "client_kwargs.region_name=eu-west-1"]`` -> the
    keyword arguments of ``fsspec.filesystem``: dotted keys nest, values are read as TOML
    (``anon=true`` is a bool) and otherwise kept as strings."""
    from .config import apply_override, parse_override

    out: dict = {}
    for text in items:
        if "=" not in text or not text.split("=", 1)[0].strip():
            raise UserError(f"storage option {text!r} is not of the form KEY=VALUE", source)
        apply_override(out, *parse_override(text))
    return out


def add_storage_argument(parser) -> None:
    """``--storage-option KEY=VALUE`` (repeatable) of every command that takes a location."""
    parser.add_argument(
        "--storage-option", action="append", default=[], metavar="KEY=VALUE",
        help="option of the object-store client for URL locations, e.g. endpoint_url=http://host:8333 "
             "(an fsspec keyword; the value read as TOML); repeatable")


# ------------------------------------------------------------------------------ local


class LocalRoot:
    """A dataset folder on a local (or mounted) file system."""

    is_local = True

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.url = str(self.path)

    def __str__(self) -> str:
        return self.url

    def __repr__(self) -> str:
        return f"LocalRoot({self.url!r})"

    def where(self, rel: str) -> Path:
        """The path of ``rel`` (what messages name)."""
        return self.path / rel

    def exists(self, rel: str) -> bool:
        return (self.path / rel).exists()

    def read_bytes(self, rel: str) -> bytes:
        """The bytes of ``rel``; FileNotFoundError if there is none."""
        return (self.path / rel).read_bytes()

    def list_files(self, rel_dir: str) -> dict[str, int]:
        """Names and sizes of the files directly in ``rel_dir`` (empty if it does not exist)."""
        d = self.path / rel_dir
        return {p.name: p.stat().st_size for p in d.iterdir() if p.is_file()} if d.is_dir() else {}

    def write_bytes(self, rel: str, data: bytes) -> None:
        """Replace ``rel`` atomically and durably (temporary file, fsync, rename)."""
        atomic_write_bytes(self.path / rel, data)

    def delete(self, rel: str) -> None:
        (self.path / rel).unlink(missing_ok=True)

    @contextlib.contextmanager
    def locked(self, lock_name: str):
        """An exclusive ``flock`` on ``lock_name`` in the folder, across processes."""
        self.path.mkdir(parents=True, exist_ok=True)
        with open(self.path / lock_name, "a") as f:
            fcntl.flock(f, fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(f, fcntl.LOCK_UN)

    def update(self, rel: str, change: Callable[[bytes | None], bytes | None], lock_name: str) -> bytes | None:
        """Read-modify-write of ``rel`` under the lock ``lock_name``: ``change`` gets the
        current bytes (None: no such file) and returns the new ones (None: leave it). Returns
        what ``rel`` holds afterwards."""
        with self.locked(lock_name):
            path = self.path / rel
            old = path.read_bytes() if path.exists() else None
            new = change(old)
            if new is None:
                return old
            self.write_bytes(rel, new)
            return new


# ------------------------------------------------------------------------------ object store


_FILESYSTEMS: dict = {}  # (pid, protocol, options) -> filesystem: one client per process


def _options_key(options: dict) -> str:
    """The options, and the environment the client reads its credentials and endpoint from."""
    import json

    env = {k: v for k, v in os.environ.items() if k.startswith("AWS_")}
    return json.dumps([options, env], sort_keys=True, default=str)


class StoreRoot:
    """A dataset under a prefix of an object store, e.g. ``s3://bucket/datasets/tiny``.

    Picklable (process pools, Ray, DataLoader workers): the client is made again in each
    process, from the URL and the storage options; whether the store has answered travels
    along (it sets the retry budget, see the module's docstring)."""

    is_local = False

    def __init__(self, url: str, options: dict | None = None):
        m = _URL.match(url)
        if not m:
            raise UserError("not an object-store URL", url)
        self.protocol = m.group(1).lower()
        self.url = url.rstrip("/")
        self.prefix = self.url[m.end():]
        self.options = dict(options or {})
        self.reached = False
        if not self.prefix.strip("/"):
            raise UserError("an object-store location needs a bucket (and a prefix): e.g. s3://bucket/datasets/tiny", url)

    def __str__(self) -> str:
        return self.url

    def __repr__(self) -> str:
        return f"StoreRoot({self.url!r})"

    def __getstate__(self):
        return {"url": self.url, "options": self.options, "reached": self.reached}

    def __setstate__(self, state):
        self.__init__(state["url"], state["options"])
        self.reached = state["reached"]

    # ------------------------------------------------------------------ the client

    @property
    def fs(self):
        """This process's fsspec filesystem for the root (made on first use)."""
        key = (os.getpid(), self.protocol, _options_key(self.options))
        fs = _FILESYSTEMS.get(key)
        if fs is None:
            fs = _FILESYSTEMS[key] = self._make_fs()
        return fs

    def _make_fs(self):
        try:
            import fsspec
        except ImportError:
            raise UserError(f"an object-store location needs fsspec: {STORE_EXTRA}", self.url) from None
        try:
            cls = fsspec.get_filesystem_class(self.protocol)
        except ImportError as exc:
            raise UserError(f"{self.protocol}:// needs {exc.name or 'its fsspec driver'}: {STORE_EXTRA}", self.url) from None
        except ValueError:
            raise UserError(f"unknown storage protocol {self.protocol}://", self.url) from None
        opts = dict(self.options)
        if self.protocol in ("s3", "s3a"):
            # One retry layer, ours (timed as the module says), and a connect time-out that
            # lets an unreachable endpoint fail within the first-contact budget.
            cfg = {"retries": {"max_attempts": 1, "mode": "standard"}, "connect_timeout": 5, "read_timeout": 60}
            cfg.update(opts.pop("config_kwargs", {}) or {})
            opts["config_kwargs"] = cfg
            # No cached listings: a size or an existence must be what the store says now
            # (other writers change the prefix while this process runs).
            opts.setdefault("use_listings_cache", False)
        try:
            fs = cls(skip_instance_cache=True, **opts)
        except TypeError as exc:
            raise UserError(f"bad storage option ({exc})", self.url) from None
        if hasattr(fs, "retries"):
            fs.retries = 1
        return fs

    def key(self, rel: str) -> str:
        """The store path (``bucket/prefix/rel``) of ``rel``."""
        return f"{self.prefix}/{rel}" if rel else self.prefix

    def where(self, rel: str) -> str:
        """The URL of ``rel`` (what messages name)."""
        return f"{self.url}/{rel}" if rel else self.url

    def endpoint(self) -> str:
        o = self.options
        return (o.get("endpoint_url") or (o.get("client_kwargs") or {}).get("endpoint_url")
                or os.environ.get("AWS_ENDPOINT_URL_S3") or os.environ.get("AWS_ENDPOINT_URL") or "the default endpoint")

    def _call(self, what: str, rel: str, fn: Callable, missing_ok: bool = False):
        """``fn()`` with the retries of the module's docstring; a failure that is not
        transient, or the last one, becomes a UserError naming the URL of ``rel``. A missing
        object is FileNotFoundError (None with ``missing_ok``); a missing bucket is not."""
        global _retried
        start, delay = time.monotonic(), 0.25
        while True:
            try:
                out = fn()
                self.reached = True
                return out
            except Exception as exc:  # noqa: BLE001 (every client error is classified here)
                if _is_conflict(exc):
                    raise
                if isinstance(exc, FileNotFoundError) and not _no_bucket(exc):
                    if missing_ok:
                        return None
                    raise FileNotFoundError(self.where(rel)) from None
                budget = _budget(self.reached)
                if not _transient(exc) or time.monotonic() - start + delay > budget:
                    raise self._user_error(exc, what, rel, time.monotonic() - start) from None
                _retried += 1
                time.sleep(delay)
                delay = min(2 * delay, 5.0)

    def _user_error(self, exc: Exception, what: str, rel: str, spent: float) -> UserError:
        detail = _detail(exc)
        bucket = self.prefix.split("/", 1)[0]
        if _no_bucket(exc):
            return UserError(f"bucket {bucket!r} does not exist (at {self.endpoint()})", self.where(rel))
        if type(exc).__name__ == "NoCredentialsError":
            return UserError("no credentials for the store: set AWS_ACCESS_KEY_ID and AWS_SECRET_ACCESS_KEY, "
                             "AWS_PROFILE or ~/.aws/credentials (or --storage-option anon=true for a public bucket)",
                             self.where(rel))
        if isinstance(exc, PermissionError):
            return UserError(f"access denied while trying to {what} ({detail}); check the credentials "
                             "(AWS_ACCESS_KEY_ID / AWS_SECRET_ACCESS_KEY, AWS_PROFILE, ~/.aws) and the bucket's policy",
                             self.where(rel))
        if _transient(exc):
            return UserError(f"cannot {what}: the store at {self.endpoint()} did not answer ({detail}; "
                             f"retried for {spent:.0f} s)", self.where(rel))
        return UserError(f"cannot {what} ({detail})", self.where(rel))

    # ------------------------------------------------------------------ operations

    def exists(self, rel: str) -> bool:
        return self._call("look for the object", rel, lambda: self.fs.info(self.key(rel)), missing_ok=True) is not None

    def read_bytes(self, rel: str) -> bytes:
        """The whole object; FileNotFoundError (naming its URL) if there is none."""
        return self._call("read the object", rel, lambda: self.fs.cat_file(self.key(rel)))

    def read_versioned(self, rel: str) -> tuple[bytes | None, str | None]:
        """(bytes, version) of ``rel`` read in one request, for :meth:`update`; (None, None)
        when there is no such object. The version is the ETag where the store has
        conditional writes, else None."""
        if self.protocol not in ("s3", "s3a"):
            data = self._call("read the object", rel, lambda: self.fs.cat_file(self.key(rel)), missing_ok=True)
            return data, None
        from fsspec.asyn import sync

        bucket, key = self.key(rel).split("/", 1)

        async def get():
            resp = await self.fs._call_s3("get_object", Bucket=bucket, Key=key)
            body = resp["Body"]
            try:
                return await body.read(), resp["ETag"]
            finally:
                body.close()

        out = self._call("read the object", rel, lambda: sync(self.fs.loop, get), missing_ok=True)
        return (None, None) if out is None else out

    def list_files(self, rel_dir: str) -> dict[str, int]:
        """Names and sizes of the objects directly under ``rel_dir/`` (empty if none)."""
        def ls():
            try:
                entries = self.fs.ls(self.key(rel_dir), detail=True, refresh=True)
            except FileNotFoundError as exc:
                if _no_bucket(exc):
                    raise
                return []
            return entries

        entries = self._call("list the objects", rel_dir, ls)
        return {e["name"].rstrip("/").rsplit("/", 1)[-1]: int(e.get("size") or 0)
                for e in entries if e.get("type") == "file"}

    def find(self, rel_dir: str) -> list[str]:
        """Paths, relative to ``rel_dir``, of every object below it (at any depth)."""
        base = self.key(rel_dir).rstrip("/") + "/"
        keys = self._call("list the objects", rel_dir, lambda: self.fs.find(base))
        return sorted(k[len(base):] for k in keys if k.startswith(base))

    def write_bytes(self, rel: str, data: bytes, if_match: str | None = None, create: bool = False) -> None:
        """Put ``data`` as the whole object ``rel``. ``if_match``: only if the object's ETag is
        still that one; ``create``: only if there is no such object. A failed condition raises
        :class:`Conflict`."""
        kwargs: dict = {}
        if self.protocol in ("s3", "s3a"):
            if if_match is not None:
                kwargs["IfMatch"] = if_match
            elif create:
                kwargs["mode"] = "create"
        try:
            self._call("write the object", rel, lambda: self.fs.pipe_file(self.key(rel), bytes(data), **kwargs))
        except Exception as exc:
            if _is_conflict(exc):
                raise Conflict(self.where(rel)) from None
            raise

    def put_file(self, rel: str, f: BinaryIO) -> None:
        """Upload the whole content of the open file ``f`` as the object ``rel``."""
        def put():
            f.seek(0)
            self.fs.pipe_file(self.key(rel), f.read())

        self._call("upload the object", rel, put)

    def delete(self, rel: str) -> None:
        self._call("delete the object", rel, lambda: self.fs.rm_file(self.key(rel)), missing_ok=True)

    def update(self, rel: str, change: Callable[[bytes | None], bytes | None], lock_name: str | None = None) -> bytes | None:
        """Read-modify-write of ``rel`` by compare-and-swap (see the module's docstring):
        ``change`` gets the current bytes (None: no such object) and returns the new ones
        (None: leave it); it is called again with the newer bytes whenever another writer
        changed the object in between. Returns what ``rel`` holds afterwards. ``lock_name`` is
        the local root's; a store needs none."""
        delay = 0.05
        for _ in range(200):
            old, etag = self.read_versioned(rel)
            new = change(old)
            if new is None:
                return old
            try:
                self.write_bytes(rel, new, if_match=etag, create=old is None)
                return new
            except Conflict:
                time.sleep(delay)
                delay = min(2 * delay, 1.0)
        raise UserError("gave up updating the object: it kept changing under 200 attempts", self.where(rel))

    def fetch(self, rel: str, dest: Path, sha256: str | None = None) -> str:
        """Download the object ``rel`` into the local file ``dest`` (whole, or in ranged
        requests of :data:`PART_BYTES`, 4 at a time, when larger; each request retried on its
        own); returns the sha256 of its bytes. With ``sha256``, bytes that hash otherwise are a
        ShardError naming the URL (damaged, or replaced after it was listed) and ``dest`` is
        removed. A missing object is FileNotFoundError."""
        from concurrent.futures import ThreadPoolExecutor

        key = self.key(rel)
        size = int(self._call("look for the object", rel, lambda: self.fs.info(key))["size"])

        def part(start: int) -> bytes:
            end = min(start + PART_BYTES, size)
            return self._call("read the object", rel, lambda: self.fs.cat_file(key, start=start, end=end))

        h = hashlib.sha256()
        try:
            with open(dest, "wb") as out:
                if size <= PART_BYTES:
                    blocks: Iterable[bytes] = [self._call("read the object", rel, lambda: self.fs.cat_file(key))]
                else:
                    pool = ThreadPoolExecutor(4)
                    blocks = pool.map(part, range(0, size, PART_BYTES))  # in order, 4 in flight
                try:
                    for block in blocks:
                        h.update(block)
                        out.write(block)
                finally:
                    if size > PART_BYTES:
                        pool.shutdown(cancel_futures=True)
        except BaseException as exc:
            Path(dest).unlink(missing_ok=True)
            name_failed_write(exc, dest)  # a full cache: the file it was writing
            raise
        got = h.hexdigest()
        if sha256 is not None and got != sha256:
            Path(dest).unlink(missing_ok=True)
            raise ShardError(f"object's sha256 {got[:12]}... differs from the manifest's {sha256[:12]}... "
                             "(damaged, or replaced after it was listed)", self.where(rel))
        return got


class Conflict(Exception):
    """A conditional write found the object changed (another writer got there first)."""


Root = Union[LocalRoot, StoreRoot]


def open_root(location, options: dict | None = None) -> Root:
    """The :class:`LocalRoot` or :class:`StoreRoot` of a location (a path, a URL, or a root,
    returned as it is). ``options`` are the storage options of a URL."""
    if isinstance(location, (LocalRoot, StoreRoot)):
        return location
    if isinstance(location, str) and location.lower().startswith("file://"):
        return LocalRoot(location[len("file://"):])
    if is_url(location):
        return StoreRoot(location, options)
    return LocalRoot(location)


def same_location(a, b) -> bool:
    """Whether two locations name the same dataset (URLs compared as text, paths resolved)."""
    ra, rb = open_root(a), open_root(b)
    if ra.is_local != rb.is_local:
        return False
    if ra.is_local:
        return ra.path.resolve() == rb.path.resolve()
    return ra.url == rb.url


# ------------------------------------------------------------------------------ errors


def _budget(reached: bool) -> float:
    name, default = (RETRY_S_ENV, 60.0) if reached else (CONNECT_S_ENV, 5.0)
    try:
        return float(os.environ.get(name, default))
    except ValueError:
        return default


def _response(exc: BaseException) -> dict:
    for e in (exc, exc.__cause__, exc.__context__):
        r = getattr(e, "response", None)
        if isinstance(r, dict):
            return r
    return {}


def _error_code(exc: BaseException) -> str | None:
    return (_response(exc).get("Error") or {}).get("Code")


def _status(exc: BaseException) -> int | None:
    return (_response(exc).get("ResponseMetadata") or {}).get("HTTPStatusCode")


def _no_bucket(exc: BaseException) -> bool:
    return _error_code(exc) == "NoSuchBucket" or "specified bucket does not exist" in str(exc).lower()


def _is_conflict(exc: BaseException) -> bool:
    """A conditional write that lost: 412 Precondition Failed or 409 ConditionalRequestConflict."""
    return isinstance(exc, (Conflict, FileExistsError)) or _error_code(exc) in ("PreconditionFailed", "ConditionalRequestConflict") \
        or _status(exc) == 412


def _transient(exc: BaseException) -> bool:
    """Worth retrying: the connection, a time-out, throttling or a server error (5xx)."""
    if isinstance(exc, (FileNotFoundError, PermissionError, FileExistsError, IsADirectoryError, NotADirectoryError)):
        return False
    status = _status(exc)
    if status is not None:
        return status >= 500 or status in (408, 429)
    for cls in type(exc).__mro__:
        module = cls.__module__ or ""
        if module.startswith("aiohttp") and cls.__name__ != "InvalidURL":
            return True
        if module.startswith("botocore") and cls.__name__ in ("ConnectionError", "HTTPClientError"):
            return True  # EndpointConnectionError, ConnectTimeoutError, ReadTimeoutError, ...
    if isinstance(exc, (ConnectionError, TimeoutError, asyncio.TimeoutError)):
        return True
    return isinstance(exc, OSError) and exc.errno in (errno.EREMOTEIO, errno.EBUSY, errno.ECONNRESET, errno.ETIMEDOUT)


def _detail(exc: BaseException) -> str:
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text if len(text) < 200 else text[:197] + "..."
