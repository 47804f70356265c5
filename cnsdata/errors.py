"""Errors a user can cause, and how the command line reports them.

Anything the user can get wrong (a malformed recipe, a missing file, a broken mesh, a corrupt
shard) raises :class:`UserError` with a message that names the file and the problem. The
command-line entry points catch it, print that one line to stderr and exit non-zero; nothing
else is printed, so a user never sees a traceback for their own mistake.
"""

from __future__ import annotations

import errno
import functools
import sys
from pathlib import Path
from typing import Callable, TypeVar

F = TypeVar("F", bound=Callable[..., int])

EXIT_USER_ERROR = 2


class UserError(Exception):
    """A problem with the user's input; the message is shown as one line."""

    def __init__(self, message: str, path: str | Path | None = None):
        self.path = None if path is None else str(path)
        full = f"{self.path}: {message}" if self.path is not None else message
        super().__init__(full)


class ConfigError(UserError):
    """A recipe or manifest that does not fit its schema (unknown key, wrong type, range)."""


class ShardError(UserError):
    """A shard that cannot be read: truncated, corrupt, or of the wrong format."""


STORAGE_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EFBIG, errno.EACCES, errno.EPERM})
"""The errors of the storage a command writes to (a full disk, a quota, a read-only or
forbidden folder): the user's machine to fix, not a bug, so one line rather than a traceback."""


FULL_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EFBIG})
"""Of those, the ones that more room cures."""


def storage_message(exc: OSError) -> str:
    """The one line of a storage error: the file, what went wrong, what to do. The project's
    writers write through a temporary file renamed into place (cnsdata.fileio) or keep only
    what they finished (shards, checkpoints), so what was written before is whole and the same
    command run again goes on (fit, generate, dagger, eval) or starts over."""
    where = f"{exc.filename}: " if exc.filename else ""
    what = (f"{exc.strerror or exc}; what was written before is kept; free space and run the same command again"
            if exc.errno in FULL_ERRNOS else f"{exc.strerror or exc} (check the path and its permissions)")
    return where + what


def report_user_errors(prog: str) -> Callable[[F], F]:
    """Decorate a CLI entry point: a :class:`UserError`, or an OSError of the storage it writes
    to (:data:`STORAGE_ERRNOS`), becomes one line and exit 2."""

    def wrap(fn: F) -> F:
        @functools.wraps(fn)
        def inner(*args, **kwargs):
            try:
                return fn(*args, **kwargs)
            except UserError as exc:
                print(f"{prog}: error: {exc}", file=sys.stderr)
                return EXIT_USER_ERROR
            except OSError as exc:
                if exc.errno not in STORAGE_ERRNOS:
                    raise
                print(f"{prog}: error: {storage_message(exc)}", file=sys.stderr)
                return EXIT_USER_ERROR
            except KeyboardInterrupt:
                print(f"{prog}: interrupted", file=sys.stderr)
                return 130

        return inner  # type: ignore[return-value]

    return wrap
