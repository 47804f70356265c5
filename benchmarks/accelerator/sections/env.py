"""The machine: CPU, memory, versions, the GPU's properties and CUDA start-up time."""

from __future__ import annotations

import os
import platform
import shutil
from typing import TYPE_CHECKING

from ..children import run_cmd
from ..util import now

if TYPE_CHECKING:
    from ..runner import Runner, Section


def section_env(run: Runner, sec: Section):
    import importlib.metadata as md

    import torch

    r = sec.results
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    try:
        mem = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    except (ValueError, OSError):
        mem = None
    versions = {"python": platform.python_version(), "torch": torch.__version__, "torch_cuda": torch.version.cuda}
    for dist in ("numpy", "pybullet", "opencv-python-headless"):
        try:
            versions[dist] = md.version(dist)
        except md.PackageNotFoundError:
            versions[dist] = None
    r.update(cpu=cpu, cores=os.cpu_count(), memory_gib=round(mem, 1) if mem else None, platform=platform.platform(),
             versions=versions, torch_threads=torch.get_num_threads(), plan=run.plan.name)
    if not run.cuda:
        sec.skip("GPU properties", run.cuda_reason)
        return "ok"
    t0 = now()
    torch.zeros(1, device="cuda")
    torch.cuda.synchronize()
    r["cuda_init_s"] = now() - t0
    props = torch.cuda.get_device_properties(0)
    r["gpu"] = {"name": props.name, "memory_gib": round(props.total_memory / 2**30, 1),
                "capability": f"{props.major}.{props.minor}", "count": torch.cuda.device_count(),
                "cudnn": torch.backends.cudnn.version(), "bf16_supported": torch.cuda.is_bf16_supported(),
                "matmul_allow_tf32": torch.backends.cuda.matmul.allow_tf32,
                "cudnn_allow_tf32": torch.backends.cudnn.allow_tf32}
    if shutil.which("nvidia-smi"):
        res = run_cmd(run.children, ["nvidia-smi", "--query-gpu=name,driver_version,memory.total,power.limit",
                                     "--format=csv,noheader"], timeout=min(15, sec.left()))
        r["nvidia_smi"] = res.stdout.strip() if res.ok else res.problem()
    return "ok"
