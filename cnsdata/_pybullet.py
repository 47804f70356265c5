"""pybullet without its build banner ("pybullet build time: ..."), which its C++ code buffers
on import and writes to the process's stdout when the process exits, after any output of
ours. Importing pybullet through here registers an exit handler that flushes Python's own
streams and then points file descriptor 1 at /dev/null, so the banner goes nowhere. Nothing of
ours writes after exit handlers have run."""

from __future__ import annotations

import atexit
import os
import sys

_registered = False


def _silence_stdout_at_exit() -> None:
    try:
        sys.stdout.flush()
        sys.stderr.flush()
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, 1)
        os.close(devnull)
    except (OSError, ValueError, AttributeError):
        pass


def import_pybullet():
    global _registered
    import pybullet

    if not _registered:
        atexit.register(_silence_stdout_at_exit)
        _registered = True
    return pybullet


def connect_direct() -> int:
    """A new pybullet DIRECT client."""
    p = import_pybullet()
    return p.connect(p.DIRECT)


def quiet_worker() -> None:
    """Pool initializer: a worker process writes nothing to stdout (results travel back
    through the pool; errors still reach stderr), so pybullet's banner cannot either."""
    _silence_stdout_at_exit()
