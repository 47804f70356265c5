"""Small file operations every stage shares: checksums and writes that are complete or absent."""

from __future__ import annotations

import contextlib
import hashlib
import os
import tempfile
from pathlib import Path
from typing import Iterator


def cache_dir() -> Path:
    """Per-user cache folder of cnsdata (textures, converted meshes, shards read from an object
    store): ``$CNSDATA_CACHE``, else ``$XDG_CACHE_HOME/cnsdata``, else ``~/.cache/cnsdata``."""
    root = os.environ.get("CNSDATA_CACHE")
    if root:
        return Path(root)
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg) if xdg else Path.home() / ".cache") / "cnsdata"


def file_sha256(path: str | Path) -> str:
    """sha256 of a file's bytes, read in 1 MiB blocks."""
    with open(path, "rb") as f:
        return stream_sha256(f)


def stream_sha256(f) -> str:
    """sha256 of everything in the open binary file ``f`` (read from its start in 1 MiB
    blocks; the position is left at the end)."""
    h = hashlib.sha256()
    f.seek(0)
    for block in iter(lambda: f.read(1 << 20), b""):
        h.update(block)
    return h.hexdigest()


def file_cache_key(path: str | Path, *extra) -> str:
    """A key for a cache entry derived from a file: its absolute path, size and modification
    time, and ``extra`` (the derivation's parameters). Changes when the file does."""
    st = os.stat(path)
    text = "|".join([os.path.abspath(path), str(st.st_size), str(st.st_mtime_ns), *map(str, extra)])
    return hashlib.sha256(text.encode()).hexdigest()[:32]


def fsync_dir(path: str | Path) -> None:
    """fsync a directory, so a rename inside it is durable (best effort: a folder that cannot
    be opened or synced, as on some network file systems, is left as it is)."""
    try:
        fsync_file(Path(path))
    except OSError:
        pass


@contextlib.contextmanager
def atomic_output(path: str | Path, durable: bool = True, suffix: str = ".tmp") -> Iterator[Path]:
    """Write ``path`` all at once or not at all: yields a temporary file in the same folder
    (hidden, named ``.NAME.XXXX`` + ``suffix``) for the caller to fill; when the block ends
    normally the file is made world-readable and renamed over ``path``, and when it raises,
    the temporary file is deleted and ``path`` keeps whatever it held before (an OSError that
    names no file, as a failed write does, is given ``path`` as its file name).

    ``durable`` (the default) fsyncs the file before the rename and the folder after it, so a
    crash or power loss leaves the old content or the new, never a truncated file. Pass
    ``durable=False`` only for what can be made again (a cache entry): it skips both fsyncs.
    ``suffix`` ends the temporary name, for writers that choose the format by extension."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix, dir=path.parent)
    os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
        if durable:
            fsync_file(tmp)
        os.chmod(tmp, 0o644)  # mkstemp makes the file private; caches and manifests are not
        os.replace(tmp, path)
    except BaseException as exc:
        tmp.unlink(missing_ok=True)
        name_failed_write(exc, path)
        raise
    if durable:
        fsync_dir(path.parent)


def name_failed_write(exc: BaseException, path: str | Path) -> None:
    """An OSError of a write or flush on an open file (a full disk) names no file: give it
    ``path``, the file the user knows, so that its one line at the command line
    (cnsdata.errors.report_user_errors) says where. Anything else is left as it is."""
    if isinstance(exc, OSError) and exc.filename is None:
        exc.filename = str(path)


def fsync_file(path: str | Path) -> None:
    """fsync the file (or folder) at ``path``: its content is on disk when this returns."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write_bytes(path: str | Path, data: bytes, durable: bool = True) -> Path:
    """Replace ``path`` by ``data`` through :func:`atomic_output` (same contract)."""
    with atomic_output(path, durable) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def atomic_write_text(path: str | Path, text: str, durable: bool = True) -> Path:
    """Replace ``path`` by ``text`` (UTF-8) through :func:`atomic_output` (same contract)."""
    return atomic_write_bytes(path, text.encode("utf-8"), durable)


def save_figure(fig, path: str | Path, **kwargs) -> Path:
    """Write the matplotlib figure ``fig`` to ``path`` through :func:`atomic_output` (same
    contract; the format is ``path``'s extension). ``kwargs`` go to ``savefig``."""
    path = Path(path)
    with atomic_output(path, suffix=path.suffix) as tmp:
        fig.savefig(tmp, format=path.suffix.lstrip(".") or None, **kwargs)
    return path


def save_npz(path: str | Path, **arrays) -> Path:
    """numpy's compressed archive of ``arrays`` at ``path`` through :func:`atomic_output`
    (same contract)."""
    import numpy as np

    with atomic_output(path, suffix=".npz") as tmp:
        np.savez_compressed(tmp, **arrays)
    return Path(path)
