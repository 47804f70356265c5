"""pybullet without its build banner ("pybullet build time: ..."), which its C code prints to
the process's stdout on the first connection and which would otherwise interleave with
command output."""

from __future__ import annotations

import contextlib
import os
import sys


@contextlib.contextmanager
def _quiet_stdout():
    try:
        fd = sys.stdout.fileno()
    except (AttributeError, OSError, ValueError):  # no real stdout (captured): nothing to hide
        yield
        return
    sys.stdout.flush()
    saved = os.dup(fd)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, fd)
        yield
        _flush_c_stdout()  # the banner sits in C's stdio buffer until flushed
    finally:
        os.dup2(saved, fd)
        os.close(saved)
        os.close(devnull)


def _flush_c_stdout() -> None:
    try:
        import ctypes

        ctypes.CDLL(None).fflush(None)
    except (OSError, AttributeError):
        pass


def import_pybullet():
    import pybullet

    return pybullet


def connect_direct() -> int:
    """A new pybullet DIRECT client, quietly."""
    p = import_pybullet()
    with _quiet_stdout():
        return p.connect(p.DIRECT)
