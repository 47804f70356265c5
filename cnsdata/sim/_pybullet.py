"""pybullet without its noise. Its build banner ("pybullet build time: ...") is written by
its C code to file descriptor 2 while the module is imported, where Python's ``sys.stderr``
cannot catch it: :func:`import_pybullet` points fd 2 at /dev/null for the import only and
then back, so errors written afterwards still reach the terminal. Some builds buffer the
banner in C stdio and write it to stdout when the process exits, after any output of ours:
importing through here also registers an exit handler that flushes Python's own streams and
then points fd 1 at /dev/null. Nothing of ours writes after exit handlers have run.
:func:`c_output_discarded` is the same redirection for other C chatter (the EGL plugin's).
"""

from __future__ import annotations

import atexit
import contextlib
import os
import sys

_registered = False


def _flush_python_streams() -> None:
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError, AttributeError):
            pass


def _silence_stdout_at_exit() -> None:
    _flush_python_streams()
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, 1)
        os.close(devnull)
    except OSError:
        pass


@contextlib.contextmanager
def c_output_discarded(fd: int):
    """Send what is written to file descriptor ``fd`` (1 or 2) during the block to /dev/null,
    and point ``fd`` back where it was afterwards. Python's streams are flushed first, so
    nothing of ours written before is lost; C stdio buffers are flushed before the restore,
    so what C code printed meanwhile goes to /dev/null too. Where the descriptor cannot be
    duplicated the block runs unchanged."""
    _flush_python_streams()
    try:
        saved, devnull = os.dup(fd), os.open(os.devnull, os.O_WRONLY)
    except OSError:
        yield
        return
    try:
        os.dup2(devnull, fd)
        yield
    finally:
        try:
            import ctypes

            ctypes.CDLL(None).fflush(None)
        except Exception:  # no C library to flush: its buffer is written later, wherever fd is
            pass
        os.dup2(saved, fd)
        os.close(saved)
        os.close(devnull)


def import_pybullet():
    """The pybullet module, imported (the first time) with its banner discarded."""
    global _registered
    if "pybullet" not in sys.modules:
        with c_output_discarded(2):
            import pybullet  # noqa: F401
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
    """Initializer of every worker pool (generate, validate, dagger, eval): the worker writes
    nothing to stdout (results travel back through the pool; errors still reach stderr), so
    pybullet's banner cannot either, and it ignores SIGINT. A Ctrl-C at the terminal reaches
    the whole process group; the parent alone handles it (the pool's exit terminates the
    workers and the command prints one line, exit 130), so no worker prints a traceback."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _silence_stdout_at_exit()
