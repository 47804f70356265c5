"""Small helpers of every part: the clock, exception and exit-status text, the CUDA probe."""

from __future__ import annotations

import signal
import socket
import time
import traceback
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "benchmarks" / "gpu_check.py"
"""The entry point: children are this script with --child NAME."""


def now() -> float:
    return time.perf_counter()


def describe_exc(exc: BaseException) -> str:
    tb = traceback.format_exception(type(exc), exc, exc.__traceback__)
    where = [ln.strip() for ln in "".join(tb[-3:-1]).splitlines() if ln.strip().startswith("File")]
    text = f"{type(exc).__name__}: {exc}".strip()
    return text + (f" (at {where[-1]})" if where else "")


def rc_text(rc: int | None) -> str:
    if rc is None:
        return "did not finish"
    if rc < 0:
        try:
            return f"killed by {signal.Signals(-rc).name}"
        except ValueError:
            return f"killed by signal {-rc}"
    return f"exit status {rc}"


def tail(text: str, n: int = 600) -> str:
    text = (text or "").strip()
    return text[-n:]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def fmt(x, digits: int = 1) -> str:
    if x is None:
        return "-"
    if isinstance(x, bool):
        return "yes" if x else "**no**"
    if isinstance(x, float):
        return f"{x:.{digits}f}"
    return str(x)


def cuda_status() -> tuple[bool, str | None]:
    """(usable, why not). Asks torch only: a CPU build has no CUDA whatever the machine has."""
    import torch

    if torch.version.cuda is None:
        return False, f"no CUDA: torch {torch.__version__} is a CPU build"
    try:
        if not torch.cuda.is_available() or torch.cuda.device_count() == 0:
            return False, f"no CUDA device visible to torch {torch.__version__} (driver, CUDA_VISIBLE_DEVICES?)"
    except Exception as e:  # a broken driver raises here
        return False, f"CUDA unusable: {describe_exc(e)}"
    return True, None
