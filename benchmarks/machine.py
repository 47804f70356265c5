"""What a benchmark ran on, for its header: the CPU's model name, the widest vector instructions
torch dispatches to on it (AVX2, AVX512, ...), cores and memory. The same code runs about twice
as fast on some hosts of a shared pool as on others; the CPU line says which kind a figure
came from."""

from __future__ import annotations

import os
import platform


def cpu_model() -> str:
    """The ``model name`` of /proc/cpuinfo (the platform's processor or machine elsewhere)."""
    try:
        with open("/proc/cpuinfo") as f:
            return next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        return platform.processor() or platform.machine()


def describe() -> str:
    """One line: CPU model, torch's CPU capability, cores, memory."""
    import torch

    mem = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    return (f"{cpu_model()} ({torch.backends.cpu.get_cpu_capability()}), {os.cpu_count()} cores, {mem:.0f} GiB; "
            f"torch {torch.__version__}")
